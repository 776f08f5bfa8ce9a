"""Real-time pacing at 1 kHz: absolute deadlines, sleep then spin, and what the loop missed.

Sleeping `period` each tick drifts (815-887 Hz measured on this kind of VM); sleeping to an
absolute deadline holds the rate, and spinning the last ~300 µs tightens the wake-up. The
clock and sleep functions are injected so tests can drive the pacer with a fake clock.
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Callable
from typing import Any

import numpy as np

# stalls listed in a timing summary (all are counted)
MAX_LISTED_STALLS = 50


class Pacer:
    """Wakes the caller at start + k·period on a monotonic clock."""

    __slots__ = ("_clock", "_sleep", "period_ns", "spin_ns", "start_ns")

    def __init__(
        self,
        period_ns: int,
        start_ns: int,
        *,
        spin_ns: int = 300_000,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.period_ns = period_ns
        self.start_ns = start_ns
        self.spin_ns = spin_ns
        self._clock = clock
        self._sleep = sleep

    def wait(self, k: int) -> int:
        """Block until tick k is due; return the clock reading at wake-up."""
        deadline = self.start_ns + k * self.period_ns
        clock = self._clock
        now = clock()
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            self._sleep(remaining * 1e-9)
        now = clock()
        while now < deadline:
            now = clock()
        return now


class TickTiming:
    """Per-tick wake-up and end times; summarised as miss rate, jitter, work and stalls.

    A tick misses its deadline when its work ends after the next tick is due (the loop then
    runs late ticks back to back to catch up, so simulated time stays locked to wall time).
    Period jitter is |start(k) - start(k-1) - period|. A long run `drain`s the times to disk
    as it goes and summarises what it wrote (`timing_summary`), keeping nothing in memory.
    """

    __slots__ = ("_end", "_start", "drained", "pacer", "period_ns")

    def __init__(self, pacer: Pacer) -> None:
        self.pacer = pacer
        self.period_ns = pacer.period_ns
        self._start = array("q")
        self._end = array("q")
        # ticks already taken out by `drain`
        self.drained = 0

    def record(self, start_ns: int, end_ns: int) -> None:
        self._start.append(start_ns)
        self._end.append(end_ns)

    def __len__(self) -> int:
        """Ticks recorded so far (drained or not)."""
        return self.drained + len(self._start)

    def arrays(self) -> dict[str, np.ndarray]:
        """start, end and deadline of every tick not drained [ns, monotonic]."""
        # copies by slicing: a numpy view would export the arrays' buffers, and an append by
        # the loop thread while one is exported raises BufferError
        n = len(self._end)  # a tick's end is recorded after its start
        start = np.array(self._start[:n], dtype=np.int64)
        end = np.array(self._end[:n], dtype=np.int64)
        ticks = np.arange(self.drained, self.drained + n, dtype=np.int64)
        deadline = self.pacer.start_ns + ticks * self.period_ns
        return {"start_ns": start, "end_ns": end, "deadline_ns": deadline}

    def drain(self) -> dict[str, np.ndarray]:
        """`arrays()`, and forget them. Safe while the loop thread records: only the ticks
        taken are removed (each array operation is atomic under the GIL)."""
        out = self.arrays()
        n = len(out["end_ns"])
        del self._start[:n]
        del self._end[:n]
        self.drained += n
        return out

    def summary(self, stall_ms: float = 5.0) -> dict[str, Any]:
        """`timing_summary` of the ticks not drained."""
        return timing_summary(self.arrays(), self.period_ns, stall_ms)


def timing_summary(
    a: dict[str, np.ndarray], period_ns: int, stall_ms: float = 5.0
) -> dict[str, Any]:
    """Miss rate, jitter, lateness and work percentiles, and the stalls longer than stall_ms,
    of start, end and deadline times [ns] (`TickTiming.arrays`, or read back from disk)."""
    n = len(a["start_ns"])
    if n == 0:
        return {"ticks": 0, "deadline_misses": 0, "deadline_miss_rate": None}
    late = (a["start_ns"] - a["deadline_ns"]) / 1e3  # µs
    work = (a["end_ns"] - a["start_ns"]) / 1e3
    missed = a["end_ns"] > a["deadline_ns"] + period_ns
    jitter = np.abs(np.diff(a["start_ns"]) - period_ns) / 1e3 if n > 1 else np.zeros(1)
    stall_idx = np.flatnonzero(late > stall_ms * 1e3)
    # a stall is a run of late ticks: report where each run starts and its worst lateness
    runs = []
    if stall_idx.size:
        runs = np.split(stall_idx, np.flatnonzero(np.diff(stall_idx) > 1) + 1)
    stalls = [
        {"tick": int(r[0]), "late_ms": float(late[r].max() / 1e3)} for r in runs[:MAX_LISTED_STALLS]
    ]
    return {
        "ticks": n,
        "deadline_misses": int(missed.sum()),
        "deadline_miss_rate": float(missed.mean()),
        "period_jitter_us": {
            "p50": float(np.percentile(jitter, 50)),
            "p99": float(np.percentile(jitter, 99)),
            "max": float(jitter.max()),
        },
        "wake_lateness_us": {
            "p50": float(np.percentile(late, 50)),
            "p99": float(np.percentile(late, 99)),
            "max": float(late.max()),
        },
        # the control thread's work per tick: wake-up to the end of its step
        "work_us": {
            "p50": float(np.percentile(work, 50)),
            "p99": float(np.percentile(work, 99)),
            "max": float(work.max()),
        },
        "stalls": stalls,
        "stall_count": len(runs),
    }
