"""The viewer bridge's queue (telerehab/viz/spill.py): bounded in memory, in order through its
file, dropping only what it says it drops."""

from __future__ import annotations

import os
import queue
import threading
from pathlib import Path

import pytest

from telerehab.viz.spill import Put, SpillQueue


def _items(q: SpillQueue[int]) -> list[int]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _spill_queue(tmp_path: Path, memory: int = 3, max_bytes: int = 1 << 20) -> SpillQueue[int]:
    return SpillQueue(
        memory, load=lambda b: int(b.decode()), spill_dir=tmp_path, max_spill_bytes=max_bytes
    )


def test_past_its_memory_the_queue_spills_to_its_file_and_gives_everything_back_in_order(
    tmp_path: Path,
) -> None:
    q = _spill_queue(tmp_path)
    puts = [q.put(i, str(i).encode()) for i in range(10)]
    assert puts[:3] == [Put(False, None)] * 3
    assert puts[3:] == [Put(True, None)] * 7
    assert (q.qsize(), q.on_disk, q.spilled, q.empty()) == (10, 7, 7, False)
    assert [q.get_nowait() for _ in range(5)] == [0, 1, 2, 3, 4]
    # what comes while some still wait on disk goes behind them, on disk too
    assert q.put(10, b"10") == Put(True, None)
    assert _items(q) == list(range(5, 11))
    # read back whole, the file starts over: memory again
    assert q.put(11, b"11") == Put(False, None)
    assert q.on_disk == 0
    assert _items(q) == [11]
    assert q.empty()
    q.close()


def test_its_file_is_unlinked_and_given_back_once_read_whole(tmp_path: Path) -> None:
    q = _spill_queue(tmp_path, memory=1)
    for i in range(100):
        q.put(i, str(i).encode())
    assert list(tmp_path.iterdir()) == []  # no name beside the recording
    assert q._fd is not None
    assert os.fstat(q._fd).st_size > 0
    assert _items(q) == list(range(100))
    assert os.fstat(q._fd).st_size == 0
    assert q.max_spill_bytes_used == sum(4 + len(str(i)) for i in range(1, 100))
    q.close()


def test_a_full_file_leaves_the_newest_out_and_says_so(tmp_path: Path) -> None:
    q = _spill_queue(tmp_path, memory=2, max_bytes=4 * (4 + 1))  # four 1-byte payloads
    results = [q.put(i, str(i).encode()) for i in range(9)]
    assert [r.spilled for r in results] == [False] * 2 + [True] * 4 + [False] * 3
    assert [r.left_out for r in results] == [None] * 6 + [6, 7, 8]
    assert _items(q) == [0, 1, 2, 3, 4, 5]
    q.close()


def test_without_a_file_the_oldest_makes_room_for_the_newest() -> None:
    q: SpillQueue[int] = SpillQueue(3, load=int)
    left = [q.put(i, b"").left_out for i in range(7)]
    assert left == [None, None, None, 0, 1, 2, 3]
    assert (q.qsize(), q.spilled) == (3, 0)
    assert _items(q) == [4, 5, 6]


def test_get_waits_for_a_put_from_another_thread_and_times_out_when_none_comes(
    tmp_path: Path,
) -> None:
    q = _spill_queue(tmp_path, memory=1)
    with pytest.raises(queue.Empty):
        q.get(timeout=0.01)
    q.put(0, b"0")
    q.put(1, b"1")  # on disk
    assert q.get(timeout=0.0) == 0
    got: list[int] = []
    taker = threading.Thread(target=lambda: got.extend([q.get(), q.get()]))
    taker.start()
    q.put(2, b"2")
    taker.join(timeout=10)
    assert got == [1, 2]
    q.close()


def test_a_queue_needs_room_for_one_item() -> None:
    with pytest.raises(ValueError, match="memory_items"):
        SpillQueue(0, load=int)
