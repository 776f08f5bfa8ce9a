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

from common.quantiles import Quantiles

# stalls listed in a timing summary (all are counted)
MAX_LISTED_STALLS = 50
# tick times queued before they are digested (`TimingStats`)
FOLD_TICKS = 1000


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
        """Block until tick k is due; return the clock reading at wake-up.

        A late tick k > 0 runs at once, and the next ones back to back until the loop is on
        time again. A tick 0 a period or more late instead starts the grid where it woke: a
        site that caught up from its very first tick would run those ticks on the one peer
        sample that had arrived meanwhile, and at the paper's violent start (the master at
        120-200 m/s²) a slave that did so 2.4 ms late held on the force check at 16 ms
        (seen in CI, 2026-12-24; README "Not done yet")."""
        deadline = self.start_ns + k * self.period_ns
        clock = self._clock
        now = clock()
        remaining = deadline - now - self.spin_ns
        if remaining > 0:
            self._sleep(remaining * 1e-9)
        now = clock()
        while now < deadline:
            now = clock()
        if k == 0 and now - deadline >= self.period_ns:
            self.start_ns = now
        return now


class TickTiming:
    """Per-tick wake-up and end times; summarised as miss rate, jitter, work and stalls.

    A tick misses its deadline when its work ends after the next tick is due (the loop then
    runs late ticks back to back to catch up, so simulated time stays locked to wall time).
    Period jitter is |start(k) - start(k-1) - period|. A long run `drain`s the times (to
    disk) as it goes; each drained block is folded into `stats`, so that memory stays flat
    however long the run, and `summary` covers every tick recorded.
    """

    __slots__ = ("_end", "_start", "drained", "pacer", "period_ns", "stats")

    def __init__(self, pacer: Pacer) -> None:
        self.pacer = pacer
        self.period_ns = pacer.period_ns
        self._start = array("q")
        self._end = array("q")
        # ticks already taken out by `drain`, and what they came to
        self.drained = 0
        self.stats = TimingStats(pacer.period_ns)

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
        """`arrays()`, folded into `stats` and forgotten. Safe while the loop thread records:
        only the ticks taken are removed (each array operation is atomic under the GIL)."""
        out = self.arrays()
        n = len(out["end_ns"])
        del self._start[:n]
        del self._end[:n]
        self.drained += n
        self.stats.add(out)
        return out

    def summary(self) -> dict[str, Any]:
        """`TimingStats.summary` of every tick recorded, drained or not."""
        stats = self.stats.copy()
        stats.add(self.arrays())
        return stats.summary()


class TimingStats:
    """What blocks of tick times (`TickTiming.arrays`, in order) come to, in fixed memory:
    exact counts, stalls and maxima; percentiles to ~0.1 % (`common.quantiles`). Blocks are
    queued and digested FOLD_TICKS at a time (a 10-tick block cost ~250 µs of a helper
    thread, GIL held, every 10 ms)."""

    def __init__(self, period_ns: int, stall_ms: float = 5.0) -> None:
        self.period_ns = period_ns
        self.stall_ms = stall_ms
        self.ticks = 0
        self.misses = 0
        self.jitter = Quantiles()
        self.late = Quantiles()
        self.work = Quantiles()
        self._last_start: int | None = None
        # the stalls listed, how many there were, and the one still going at a block's end
        self.stalls: list[dict[str, Any]] = []
        self.stall_count = 0
        self._open: dict[str, Any] | None = None
        self._queue: list[dict[str, np.ndarray]] = []
        self._queued = 0

    def copy(self) -> TimingStats:
        self._fold()
        out = TimingStats(self.period_ns, self.stall_ms)
        out.ticks, out.misses, out._last_start = self.ticks, self.misses, self._last_start
        out.jitter, out.late, out.work = self.jitter.copy(), self.late.copy(), self.work.copy()
        out.stalls = [dict(s) for s in self.stalls]
        out.stall_count = self.stall_count
        out._open = None if self._open is None else dict(self._open)
        return out

    def add(self, a: dict[str, np.ndarray]) -> None:
        """Queue the next block of ticks: start, end and deadline times [ns]."""
        if len(a["start_ns"]):
            self._queue.append(a)
            self._queued += len(a["start_ns"])
            if self._queued >= FOLD_TICKS:
                self._fold()

    def _fold(self) -> None:
        if not self._queue:
            return
        start, end, deadline = (
            np.concatenate([b[name] for b in self._queue])
            for name in ("start_ns", "end_ns", "deadline_ns")
        )
        self._queue, self._queued = [], 0
        n = len(start)
        late = start - deadline
        self.late.add(late)
        self.work.add(end - start)
        self.misses += int(np.count_nonzero(end > deadline + self.period_ns))
        starts = start if self._last_start is None else np.concatenate(([self._last_start], start))
        self.jitter.add(np.abs(np.diff(starts) - self.period_ns))
        self._last_start = int(start[-1])
        # a stall is a run of late ticks: where each run starts and its worst lateness
        for k in np.flatnonzero(late > self.stall_ms * 1e6):
            tick, late_ms = self.ticks + int(k), float(late[k] / 1e6)
            run = self._open
            if run is not None and run["last"] == tick - 1:
                run["last"], run["late_ms"] = tick, max(run["late_ms"], late_ms)
            else:
                self._close()
                self._open = {"tick": tick, "late_ms": late_ms, "last": tick}
        self.ticks += n

    def _close(self) -> None:
        if self._open is not None:
            self.stall_count += 1
            if len(self.stalls) < MAX_LISTED_STALLS:
                self.stalls.append({"tick": self._open["tick"], "late_ms": self._open["late_ms"]})
            self._open = None

    def summary(self) -> dict[str, Any]:
        """Miss rate, jitter, lateness and work percentiles, and the stalls longer than
        stall_ms (a stall still going at the last tick counts)."""
        self._fold()
        n = self.ticks
        if n == 0:
            return {"ticks": 0, "deadline_misses": 0, "deadline_miss_rate": None}
        stalls, count = [dict(s) for s in self.stalls], self.stall_count
        if self._open is not None:
            count += 1
            if len(stalls) < MAX_LISTED_STALLS:
                stalls.append({"tick": self._open["tick"], "late_ms": self._open["late_ms"]})
        jitter = self.jitter if self.jitter.count else _zero()
        return {
            "ticks": n,
            "deadline_misses": self.misses,
            "deadline_miss_rate": self.misses / n,
            "period_jitter_us": _us(jitter),
            "wake_lateness_us": _us(self.late),
            # the control thread's work per tick: wake-up to the end of its step
            "work_us": _us(self.work),
            "stalls": stalls,
            "stall_count": count,
        }


def _zero() -> Quantiles:
    q = Quantiles()
    q.add([0])
    return q


def _us(q: Quantiles) -> dict[str, float | None]:
    s = q.summary(1e3)
    return {"p50": s["p50"], "p99": s["p99"], "max": s["max"]}


def timing_summary(
    a: dict[str, np.ndarray], period_ns: int, stall_ms: float = 5.0
) -> dict[str, Any]:
    """`TimingStats.summary` of one block of start, end and deadline times [ns]."""
    stats = TimingStats(period_ns, stall_ms)
    stats.add(a)
    return stats.summary()
