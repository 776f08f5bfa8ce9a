"""The viewer bridge's queue (telerehab/viz/spill.py): bounded in memory, in order through its
file, dropping only what it says it drops."""

from __future__ import annotations

import errno
import os
import queue
import threading
from pathlib import Path

import pytest

from telerehab.viz import spill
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


def test_its_files_are_unlinked_and_closed_once_read_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(spill, "SEGMENT_BYTES", 50)  # a new file every ~9 items
    q = _spill_queue(tmp_path, memory=1)
    for i in range(100):
        q.put(i, str(i).encode())
    assert list(tmp_path.iterdir()) == []  # no name beside the recording
    segments = list(q._segments)
    assert len(segments) == 11  # items 1-10 (51 bytes), then 9 of 6 bytes a file
    assert sum(os.fstat(s.fd).st_size for s in segments) == q.max_spill_bytes_used
    assert [q.get_nowait() for _ in range(50)] == list(range(50))
    # the files read whole are closed, the rest still open
    closed = [s for s in segments if s not in q._segments]
    assert len(closed) == 5
    for s in closed:
        with pytest.raises(OSError):
            os.fstat(s.fd)
    assert _items(q) == list(range(50, 100))
    assert not q._segments
    assert q.max_spill_bytes_used == sum(4 + len(str(i)) for i in range(1, 100))
    q.close()


def test_its_limit_is_what_waits_on_disk_not_what_ever_went_there(tmp_path: Path) -> None:
    """A bridge that stays a few batches behind for a long run never drops one: the limit,
    room for 10 items, counts only what waits unread."""
    q = _spill_queue(tmp_path, memory=2, max_bytes=10 * (4 + 4))
    out = []
    for i in range(10_000):
        assert q.put(i, b"%04d" % (i % 10_000)).left_out is None
        if i % 2 == 0:  # five behind, then caught up every tenth item
            out.append(q.get_nowait())
        if i % 10 == 9:
            out.extend(_items(q))
    assert out == list(range(10_000))
    q.close()


def test_a_disk_that_refuses_a_write_leaves_that_item_out_and_the_queue_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    q = _spill_queue(tmp_path, memory=1)
    q.put(0, b"0")
    q.put(1, b"1")  # on disk
    real_pwrite = os.pwrite

    def full(fd: int, data: bytes, offset: int) -> int:
        real_pwrite(fd, bytes(data)[:2], offset)  # part of it, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(spill.os, "pwrite", full)
    assert q.put(2, b"2") == Put(False, 2)
    monkeypatch.setattr(
        spill.os, "pwrite", lambda fd, data, offset: real_pwrite(fd, bytes(data)[:3], offset)
    )
    assert q.put(3, b"3") == Put(True, None)  # written three bytes at a time (of five)
    assert _items(q) == [0, 1, 3]
    q.close()


def test_several_threads_putting_at_once_lose_nothing_and_keep_each_ones_order(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(spill, "SEGMENT_BYTES", 4096)
    q = _spill_queue(tmp_path, memory=50)
    n, threads = 5_000, 4

    def putter(t: int) -> None:
        for i in range(n):
            value = t * n + i
            assert q.put(value, str(value).encode()).left_out is None

    workers = [threading.Thread(target=putter, args=(t,)) for t in range(threads)]
    for w in workers:
        w.start()
    got = []
    while len(got) < n * threads:
        got.append(q.get(timeout=10))
    for w in workers:
        w.join()
    assert sorted(got) == list(range(n * threads))
    for t in range(threads):
        mine = [v for v in got if v // n == t]
        assert mine == sorted(mine)
    assert q.spilled > 0  # the file was in the way too
    q.close()


def test_a_full_disk_limit_leaves_the_newest_out_and_says_so(tmp_path: Path) -> None:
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
