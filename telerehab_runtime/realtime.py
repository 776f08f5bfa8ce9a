"""Real-time scheduling of the loops and of the threads beside them.

Kept apart from `clock` (numpy) so that what every process imports stays light.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import threading
from collections.abc import Iterator

log = logging.getLogger(__name__)

# the pacer spins this long before each deadline [ns]: in SCHED_FIFO the sleep wakes on time
# (wake-up p99 ~90 µs with 100 µs of spin, measured on this VM) and every 100 µs less spin is
# 10 % of a CPU more for the other processes; the normal scheduler wakes later
FIFO_SPIN_NS = 100_000
SPIN_NS = 300_000
# glibc's malloc arenas per process. By default a thread that finds the arenas busy makes
# another, up to 8 per CPU; Zenoh's ~60 threads (in the relay) allocate without the GIL, and
# on a VM that stalled the loops a relay grew +107 MB over 10 minutes, its arenas
# fragmented; with 2, +27 MB, and the slave +4 instead of +13 MB (docs/BENCHMARKS.md,
# eleventh session)
MALLOC_ARENAS = 2
# mallopt's parameter for it (glibc's malloc.h)
_M_ARENA_MAX = -8


# numpy's OpenBLAS starts a thread per CPU when numpy is imported, and on a 2-CPU VM that
# thread spun ~0.1 s of CPU during the import (0.35 → 0.25 s of CPU to `import numpy`): the
# five processes of `telerehab run`, starting at once, spend it on the CPUs that bring tick 0
# (0.85-1.09 → 0.74-0.88 s after the start, 6 alternated pairs; docs/BENCHMARKS.md). The
# programs only multiply 2x2 matrices, which OpenBLAS never splits between threads, so one
# thread changes no result.
BLAS_THREADS_VAR = "OPENBLAS_NUM_THREADS"


def one_blas_thread() -> bool:
    """Ask numpy's OpenBLAS for one thread (call it before numpy is imported); False where
    $OPENBLAS_NUM_THREADS is set already (the user's choice stands, and this process's
    children inherit either)."""
    if os.environ.get(BLAS_THREADS_VAR):
        return False
    os.environ[BLAS_THREADS_VAR] = "1"
    return True


def limit_malloc_arenas(arenas: int = MALLOC_ARENAS) -> bool:
    """Cap this process's glibc malloc arenas (call it before its threads start); False
    where $MALLOC_ARENA_MAX is set (the user's choice stands) or this is not glibc."""
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(_M_ARENA_MAX, arenas))


def make_realtime(priority: int) -> bool:
    """Put the calling thread in SCHED_FIFO at `priority` (1-99; 0 does nothing).

    A 1 kHz loop sharing two CPUs with its peers misses deadlines mostly by being preempted
    (docs/BENCHMARKS.md); a real-time class for the loop thread alone fixes most of it. It
    needs root or CAP_SYS_NICE: without, it says so and carries on. The kernel's RT
    throttling still leaves 5 % of each CPU to everything else, and the loop sleeps most of
    each tick."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError) as exc:
        log.warning(
            "cannot run the loop in SCHED_FIFO %d (%s): timing will be looser", priority, exc
        )
        return False
    return True


_helper = threading.local()
# the SCHED_FIFO priority of this process's helper threads (0: none), set by its realtime loop
_helpers_priority = 0


def set_helpers_priority(priority: int) -> None:
    """From now on, every thread of this process that calls `make_helper_realtime` runs in
    SCHED_FIFO at `priority` (0: none)."""
    global _helpers_priority
    _helpers_priority = priority


def make_helper_realtime() -> None:
    """Put the calling thread in SCHED_FIFO at the process's helper priority, once per
    thread (nothing while none is set); quiet when not permitted (`make_realtime` of the
    loop has said so already).

    For every thread that runs Python beside a realtime loop: the Zenoh threads running the
    subscribers' callbacks (samples, liveliness), the chores and the sender. Under the
    normal scheduler such a thread can be preempted while it holds the GIL, and the loop
    then waits until it runs again: 10-40 ms stalls were measured that way, when another
    process started up. In SCHED_FIFO it runs until it lets go (each holds the GIL for tens
    of µs at a time)."""
    priority = _helpers_priority
    if priority <= 0 or getattr(_helper, "priority", 0) == priority:
        return
    _helper.priority = priority
    with contextlib.suppress(PermissionError, OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def helper_priority(loop_priority: int) -> int:
    """The SCHED_FIFO priority of a loop's helper threads: just below the loop's (0: none)."""
    return max(1, loop_priority - 1) if loop_priority > 0 else 0


# the kernel's PM QoS interface for the CPUs' wake-up latency (held while its file is open)
CPU_DMA_LATENCY = "/dev/cpu_dma_latency"


@contextlib.contextmanager
def cpus_awake(enabled: bool, path: str = CPU_DMA_LATENCY, *, warn: bool = True) -> Iterator[bool]:
    """While in the block, ask the kernel for a CPU wake-up latency of 0 µs (PM QoS), so that
    idle CPUs poll instead of halting; yields whether the request holds.

    A 1 kHz loop sleeps ~90 % of each tick. On a VM an idle vCPU halts, and its wake-up
    then waits for the host: a bare loop alone woke more than 1 ms late in 0.24-0.71 % of
    ticks with a p99 of 290-670 µs, and 0.13 % with a p99 of ~80 µs under this request
    (docs/BENCHMARKS.md). It is what cyclictest does; it costs idle CPU time (polling) and
    power, and needs root (otherwise a warning, unless `warn` is false, and nothing
    changes)."""
    fd = None
    if enabled:
        try:
            fd = os.open(path, os.O_WRONLY)
            os.write(fd, struct.pack("i", 0))
        except OSError as exc:
            if warn:
                log.warning(
                    "cannot keep the CPUs out of idle via %s (%s): wake-ups may be late", path, exc
                )
            if fd is not None:
                os.close(fd)
            fd = None
    try:
        yield fd is not None
    finally:
        if fd is not None:
            os.close(fd)


def promote_threads() -> int:
    """Every thread of this process still under the normal scheduler into SCHED_FIFO at the
    helper priority (nothing while none is set); the number promoted.

    Zenoh's runtime threads (rx-N, tx-N, app-N, net-N) run no Python of ours, but they take
    the GIL to drop Python objects: one preempted while it held it stalled both loops for
    15-35 ms when another process joined the session. The runtime starts threads lazily, so
    a loop calls this again from time to time."""
    priority = _helpers_priority
    if priority <= 0:
        return 0
    promoted = 0
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        with contextlib.suppress(PermissionError, OSError):
            if os.sched_getscheduler(tid) == os.SCHED_OTHER:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                promoted += 1
    return promoted


# a realtime run whose loops missed more of their deadlines than this says so at its end: the
# host, not the link, then makes the DEGRADED ticks (a quiet 2-vCPU VM missed < 0.1 %)
MISS_WARN_RATE = 0.01


def missed_deadlines_warning(
    miss_rate: float | None, work_p99_us: dict[str, float], loop: str = "the worse control loop"
) -> str:
    """One line for the end of a realtime run whose loop missed more than MISS_WARN_RATE
    of its deadlines ("" otherwise): how many (a merged run's rate is its worse site's),
    the work per tick at p99 by process, and what to run to see why."""
    if miss_rate is None or miss_rate <= MISS_WARN_RATE:
        return ""
    work = ", ".join(f"{role} {us:.0f} µs" for role, us in work_p99_us.items())
    return (
        f"warning: {loop} missed {100 * miss_rate:.2f} % of its deadlines"
        + (f" (work per tick p99: {work})" if work else "")
        + ": this host did not keep the tick rate, so DEGRADED or HOLD ticks may be its "
        "doing, not the link's; run `telerehab check` to see whether it can"
    )
