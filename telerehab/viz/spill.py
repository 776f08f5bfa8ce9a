"""The viewer bridge's queue of telemetry batches: bounded in memory, overflowing to disk.

A bridge short of CPU (it runs niced, beside 1 kHz control loops) falls behind the sites. A
bridge that saves the recording should still log every batch, in the order they came (the
safety lane and the link's energy are derived from consecutive rows), while its memory stays
bounded: past `memory_items`, batches wait in an unlinked temporary file beside the
recording, and are logged once the bridge has caught up or the run is over. A bridge with
no file to spill to (a live viewer, where what it shows should stay current) drops the
oldest instead. Either way nothing is dropped without being returned to the caller to count.
"""

from __future__ import annotations

import collections
import os
import queue
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Generic, NamedTuple, TypeVar

__all__ = ["Put", "SpillQueue"]

T = TypeVar("T")

# each spilled item: its payload's length, then the payload
_LENGTH = struct.Struct("<I")
# items read back from the file at a time
UNSPILL_ITEMS = 16


class Put(NamedTuple, Generic[T]):
    """What `SpillQueue.put` did: whether the item went to the file, and the item it left
    out (the oldest in memory, or this one when the file is full), if any."""

    spilled: bool
    left_out: T | None


class SpillQueue(Generic[T]):
    """A thread-safe FIFO of (item, payload) pairs, of which `get` returns the items.

    The oldest `memory_items` are held in memory. With `spill_dir`, newer ones are appended
    (as their payloads) to a temporary file there, up to `max_spill_bytes`, and read back
    with `load` in order once memory has room; whatever would go past the file's limit is
    not queued. Without `spill_dir`, the oldest item in memory makes room for the newest.
    `put` says what it did (the caller counts it).
    """

    def __init__(
        self,
        memory_items: int,
        *,
        load: Callable[[bytes], T],
        spill_dir: Path | None = None,
        max_spill_bytes: int = 0,
    ) -> None:
        if memory_items < 1:
            raise ValueError(f"memory_items must be at least 1, got {memory_items}")
        self._memory: collections.deque[T] = collections.deque()
        self._limit = memory_items
        self._load = load
        self._dir = spill_dir
        self._max_bytes = max_spill_bytes
        self._fd: int | None = None
        # the file's unread part: [read_at, write_at), holding `on_disk` items; the file is
        # write_at bytes long (its read part is given back once it is read whole)
        self._read_at = self._write_at = 0
        self.on_disk = 0
        # items that ever waited in the file, and its largest size [bytes]
        self.spilled = 0
        self.max_spill_bytes_used = 0
        self._ready = threading.Condition(threading.Lock())

    def qsize(self) -> int:
        """Items waiting, in memory and on disk."""
        with self._ready:
            return len(self._memory) + self.on_disk

    def empty(self) -> bool:
        return self.qsize() == 0

    def put(self, item: T, payload: bytes) -> Put[T]:
        """Queue `item` (spilled as `payload`)."""
        with self._ready:
            result: Put[T] = Put(False, None)
            if self.on_disk == 0 and len(self._memory) < self._limit:
                self._memory.append(item)
            elif self._dir is None:
                result = Put(False, self._memory.popleft())
                self._memory.append(item)
            elif self._write_at + _LENGTH.size + len(payload) > self._max_bytes:
                return Put(False, item)  # the file is full (it starts over once read whole)
            else:
                self._spill(payload)
                result = Put(True, None)
            self._ready.notify()
            return result

    def get(self, timeout: float | None = None) -> T:
        """The oldest item, waiting up to `timeout` [s] (None: for ever, 0: not at all);
        queue.Empty when there is none."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._ready:
            while not self._memory and self.on_disk == 0:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise queue.Empty
                self._ready.wait(remaining)
            if not self._memory:
                self._unspill()
            return self._memory.popleft()

    def get_nowait(self) -> T:
        return self.get(0.0)

    def close(self) -> None:
        """Let go of the file (what it still holds is lost)."""
        with self._ready:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
            self._memory.clear()
            self.on_disk = 0
            self._read_at = self._write_at = 0

    # -- the file (under the lock) ----------------------------------------------------------

    def _spill(self, payload: bytes) -> None:
        if self._fd is None:
            # unlinked at once: nothing is left behind, even by a bridge that is killed
            with tempfile.TemporaryFile(dir=self._dir, prefix=".telerehab-viz-spill-") as file:
                self._fd = os.dup(file.fileno())
        os.pwrite(self._fd, _LENGTH.pack(len(payload)) + payload, self._write_at)
        self._write_at += _LENGTH.size + len(payload)
        self.on_disk += 1
        self.spilled += 1
        self.max_spill_bytes_used = max(self.max_spill_bytes_used, self._write_at)

    def _unspill(self) -> None:
        """Move the oldest spilled items back into memory, a few at a time (decoded under
        the lock, which `put` waits for)."""
        assert self._fd is not None
        for _ in range(min(UNSPILL_ITEMS, self._limit)):
            if not self.on_disk:
                break
            (n,) = _LENGTH.unpack(os.pread(self._fd, _LENGTH.size, self._read_at))
            payload = os.pread(self._fd, n, self._read_at + _LENGTH.size)
            self._read_at += _LENGTH.size + n
            self.on_disk -= 1
            self._memory.append(self._load(payload))
        if self.on_disk == 0:
            # all read back: the file starts over (and gives its blocks back)
            os.ftruncate(self._fd, 0)
            self._read_at = self._write_at = 0
