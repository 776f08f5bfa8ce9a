"""A bare 1 kHz loop that watches the host around a realtime test (stdlib only).

It sleeps to absolute 1 ms deadlines in SCHED_FIFO above every process the tests start
(where permitted) and does nothing else. `tests/conftest.py` runs it around each test marked
`host_timing`: first alone for BASELINE_S (SIGUSR1 then prints that window's report and
starts the next), then beside the test (SIGTERM prints the second report and ends it). A
report is one JSON line: the ticks, how many woke more than 1 ms late (each tick of a stall
counts, as the sites count their misses), the stalls longer than STALL_MS, the worst.

Beside the test, the probe can be delayed by the test's own processes too: the kernel's RT
throttling stops every SCHED_FIFO thread of a CPU once they took 95 % of it, which loops
burning CPU would bring about on any host. Alone, before the test, only the host can delay
it (a VM's vCPU taken away). So a timing failure (`host_assert`) is the host's only when
the probe stalled alone *and* beside the test (`host_excuse`).

It paces itself rather than use `telerehab_runtime.clock.Pacer`: what judges the host must
not share the code under test (nor import numpy, ~0.4 s at each test's start on a slow VM).

Usage: python tests/host_probe.py   (prints "probe-ready" once running)
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from typing import Any

PERIOD_NS = 1_000_000
# above the sites' loops (10) and the tests' fault timers (20)
PRIORITY = 30
# a wake-up this late is a stall [ms]
STALL_MS = 5.0
MAX_LISTED = 20
# how long the probe runs alone before the test [s]
BASELINE_S = 1.0

# what the probe must have seen, in each window, for a timing test's failure to be the
# host's: this share of its ticks late by more than a period, or one stall this long [ms].
# A quiet 2-vCPU VM's bare loop was late in 0.13-0.7 % of its ticks, under the normal
# scheduler (docs/BENCHMARKS.md); a starved one's in SCHED_FIFO, alone, in 5-11 %.
EXCUSE_LATE_SHARE = 0.01
EXCUSE_STALL_MS = 20.0


class HostTimingError(AssertionError):
    """A failed timing assertion of a `host_timing` test (`host_assert`): the one kind of
    failure a stalled host can excuse. A safety, count or exit-code assertion in the same
    test stays a plain `assert`, and its failure always stands."""


def host_assert(ok: Any, message: str) -> None:
    """Assert something a host that takes the CPUs can break by itself: a wall-clock bound,
    a hold the sites' own stalls do not explain, a link that did not come back in time."""
    if not ok:
        raise HostTimingError(message)


def stalled(report: dict[str, Any] | None) -> bool:
    """Whether a window's report shows the probe stalled (in SCHED_FIFO: under the normal
    scheduler anything delays it, which says nothing of the host)."""
    if not report or not report.get("ticks") or not report.get("fifo"):
        return False
    share = report["late_ticks"] / report["ticks"]
    return share >= EXCUSE_LATE_SHARE or report["max_late_ms"] >= EXCUSE_STALL_MS


def describe(report: dict[str, Any]) -> str:
    share = report["late_ticks"] / report["ticks"]
    return (
        f"{100 * share:.1f} % of {report['ticks']} ticks late, {report['stall_count']} stalls "
        f"over {STALL_MS:g} ms, the worst {report['max_late_ms']:.1f} ms"
    )


def host_excuse(alone: dict[str, Any] | None, beside: dict[str, Any] | None) -> str | None:
    """Why a realtime timing test's failure is the host's, from the probe's reports alone
    before the test and beside it, or None (the failure stands): only when it stalled in
    both windows."""
    if not (stalled(alone) and stalled(beside)):
        return None
    assert alone is not None and beside is not None
    return (
        "the host stalls a bare 1 kHz loop in SCHED_FIFO: alone before the test "
        f"{describe(alone)}; beside it {describe(beside)}; this test's timing cannot be "
        "judged on this host now"
    )


class Window:
    """What one window of ticks came to."""

    def __init__(self, fifo: bool) -> None:
        self.fifo = fifo
        self.ticks = self.late_ticks = self.stall_count = 0
        self.max_late_ns = 0
        self.stalls_ms: list[float] = []
        self._in_stall = False

    def tick(self, late_ns: int) -> None:
        self.ticks += 1
        if late_ns > PERIOD_NS:
            self.late_ticks += 1
        self.max_late_ns = max(self.max_late_ns, late_ns)
        # one stall: the first tick of a run of late ones (the rest catch up behind it)
        stalled = late_ns > STALL_MS * 1e6
        if stalled and not self._in_stall:
            self.stall_count += 1
            if len(self.stalls_ms) < MAX_LISTED:
                self.stalls_ms.append(round(late_ns / 1e6, 1))
        self._in_stall = stalled

    def report(self) -> str:
        return json.dumps(
            {
                "fifo": self.fifo,
                "ticks": self.ticks,
                "late_ticks": self.late_ticks,
                "stall_count": self.stall_count,
                "stalls_ms": self.stalls_ms,
                "max_late_ms": round(self.max_late_ns / 1e6, 2),
            }
        )


def main() -> int:
    fifo = True
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
    except (PermissionError, OSError):
        fifo = False
    flags: list[int] = []
    for sig in (signal.SIGUSR1, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: flags.append(signum))
    clock = time.monotonic_ns
    window = Window(fifo)
    start = clock() + PERIOD_NS
    print("probe-ready", flush=True)
    k = 0
    while True:
        while flags:
            signum = flags.pop(0)
            print(window.report(), flush=True)
            if signum == signal.SIGTERM:
                return 0
            window = Window(fifo)
        deadline = start + k * PERIOD_NS
        now = clock()
        if deadline > now:
            time.sleep((deadline - now) * 1e-9)
            now = clock()
        window.tick(now - deadline)
        k += 1


if __name__ == "__main__":
    sys.exit(main())
