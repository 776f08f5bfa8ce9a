"""The viewer bridge's queue of telemetry batches: bounded in memory, overflowing to disk.

A bridge short of CPU (it runs niced, beside 1 kHz control loops) falls behind the sites. A
bridge that saves the recording should still log every batch, in the order they came (the
safety lane and the link's energy are derived from consecutive rows), while its memory stays
bounded: past `memory_items`, batches wait in unlinked temporary files beside the recording,
and are logged once the bridge has caught up or the run is over. A bridge with no file to
spill to (a live viewer, where what it shows should stay current) drops the oldest instead.
Either way nothing is left out without the caller being told, to count it.
"""

from __future__ import annotations

import collections
import logging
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

log = logging.getLogger(__name__)

T = TypeVar("T")

# each spilled item: its payload's length, then the payload
_LENGTH = struct.Struct("<I")
# items read back from the files at a time
UNSPILL_ITEMS = 16
# a spill file takes this many bytes before the next one is started [bytes]; a file read
# whole is closed, which gives its blocks back, so the disk holds the unread items and at
# most one file's read part
SEGMENT_BYTES = 64 << 20


class Put(NamedTuple, Generic[T]):
    """What `SpillQueue.put` did: whether the item went to disk, and the item it left out
    (the oldest in memory, or this one when the disk may take no more), if any."""

    spilled: bool
    left_out: T | None


class _Segment:
    """One unlinked spill file: written at its end, read from its start."""

    def __init__(self, directory: Path) -> None:
        # unlinked at once: nothing is left behind, even by a bridge that is killed
        with tempfile.TemporaryFile(dir=directory, prefix=".telerehab-viz-spill-") as file:
            self.fd = os.dup(file.fileno())
        self.read_at = self.write_at = 0
        self.items = 0

    def append(self, payload: bytes) -> None:
        """Write one item whole (OSError, with the file as it was, when the disk refuses)."""
        data = memoryview(_LENGTH.pack(len(payload)) + payload)
        at = self.write_at
        try:
            while data:
                n = os.pwrite(self.fd, data, at)
                data, at = data[n:], at + n
        except OSError:
            os.ftruncate(self.fd, self.write_at)
            raise
        self.write_at = at
        self.items += 1

    def take(self) -> bytes:
        (n,) = _LENGTH.unpack(os.pread(self.fd, _LENGTH.size, self.read_at))
        payload = os.pread(self.fd, n, self.read_at + _LENGTH.size)
        self.read_at += _LENGTH.size + n
        self.items -= 1
        return payload

    def close(self) -> None:
        os.close(self.fd)


class SpillQueue(Generic[T]):
    """A thread-safe FIFO of (item, payload) pairs, of which `get` returns the items.

    The oldest `memory_items` are held in memory. With `spill_dir`, newer ones are appended
    (as their payloads) to temporary files there while at most `max_spill_bytes` wait on
    disk, and read back with `load` in order once memory has room; what the limit (or the
    disk) refuses is not queued. Without `spill_dir`, the oldest item in memory makes room
    for the newest. `put` says what it did (the caller counts it).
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
        # the files, oldest first: read from the first, written to the last
        self._segments: collections.deque[_Segment] = collections.deque()
        # items and bytes waiting on disk
        self.on_disk = 0
        self._disk_bytes = 0
        # items that ever waited on disk, and the most bytes that waited there at once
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
            elif not self._spill(payload):
                return Put(False, item)
            else:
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
        """Let go of the files (what they still hold is lost)."""
        with self._ready:
            for segment in self._segments:
                segment.close()
            self._segments.clear()
            self._memory.clear()
            self.on_disk = self._disk_bytes = 0

    # -- the files (under the lock) ---------------------------------------------------------

    def _spill(self, payload: bytes) -> bool:
        """Append one payload to the newest file; False when the limit or the disk refuses."""
        size = _LENGTH.size + len(payload)
        if self._disk_bytes + size > self._max_bytes:
            return False
        assert self._dir is not None
        try:
            if not self._segments or self._segments[-1].write_at >= SEGMENT_BYTES:
                self._segments.append(_Segment(self._dir))
            self._segments[-1].append(payload)
        except OSError as exc:
            # a full disk, say: the traces beside it matter more; the caller counts the loss
            log.warning("viewer bridge: could not spill a batch to %s: %s", self._dir, exc)
            return False
        self.on_disk += 1
        self._disk_bytes += size
        self.spilled += 1
        self.max_spill_bytes_used = max(self.max_spill_bytes_used, self._disk_bytes)
        return True

    def _unspill(self) -> None:
        """Move the oldest spilled items back into memory, a few at a time (decoded under
        the lock, which `put` waits for)."""
        for _ in range(min(UNSPILL_ITEMS, self._limit)):
            if not self.on_disk:
                break
            segment = self._segments[0]
            payload = segment.take()
            self.on_disk -= 1
            self._disk_bytes -= _LENGTH.size + len(payload)
            self._memory.append(self._load(payload))
            if segment.items == 0:
                # read whole: closed (an unlinked file's blocks go back with its last fd)
                segment.close()
                self._segments.popleft()
