"""`telerehab check`: can this host keep a live session's 1 kHz loops?

A live session is only as dependable as the host under its loops: on the same 2-vCPU VM the
defaults held RUN in every run when the VM ran this code at full speed, and missed 19-54 %
of their deadlines when it ran it 4.5x slower (docs/BENCHMARKS.md). This measures, in ~12 s
and before a session, what decides it: the CPUs, whether the loops may run in
SCHED_FIFO and keep the CPUs awake, how fast this host runs the control code, and how a
bare 1 kHz loop paced as a site paces keeps its deadlines here.

The measurements are this module's shell (clocks, threads, the kernel's files); `judge_*`
turn them into findings and are pure.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

OK, MARGINAL, NO = "ok", "marginal", "no"
_RANK = {OK: 0, MARGINAL: 1, NO: 2}

# the in-process engine's wall time per tick (master + link + slave) [µs] up to which a live
# session's targets held, and beyond which they failed, on a 2-vCPU VM (docs/BENCHMARKS.md):
# at 42 µs every run stayed in RUN with work p99 < 200 µs and misses < 0.1 %; at 78-83 µs
# no run held unplanned and misses stayed < 0.1 %, but work p99 was 226-252 µs and tick 0
# came ~1 s after the start; at 107-154 µs the loops missed ~1 % of their deadlines (work
# p99 200-330 µs); at 181-193 µs they missed 19-54 %, and the slave was DEGRADED 16-45 % of
# the run. OK is set between the 42 and the 78 µs rounds.
ENGINE_OK_US = 60.0
ENGINE_MARGINAL_US = 160.0
# a bare loop's share of ticks that end after the next one is due: up to OK, a session's own
# loops can keep 1 kHz; past MARGINAL the host alone makes them miss
LOOP_OK_MISS = 0.001
LOOP_MARGINAL_MISS = 0.01


@dataclass(frozen=True, slots=True)
class Finding:
    """One thing checked: what was measured, the verdict, and what to do about it."""

    name: str
    measured: str
    verdict: str  # OK, MARGINAL or NO
    advice: str = ""


def overall(findings: list[Finding]) -> str:
    """The worst verdict of them all."""
    return max((f.verdict for f in findings), key=_RANK.__getitem__, default=OK)


def judge_cpus(usable: int, total: int) -> Finding:
    """`telerehab run` puts two realtime loops, the relay and the viewer bridge on one host."""
    measured = f"{usable} usable" + (f" of {total}" if total != usable else "")
    if usable >= 2:
        return Finding("CPUs", measured, OK)
    return Finding(
        "CPUs", measured, MARGINAL,
        "one CPU runs every loop in turn: run the master and the slave on two hosts "
        "(README, two hosts), or give this one a second CPU",
    )  # fmt: skip


def judge_fifo(priority: int, error: str | None) -> Finding:
    """Whether the control threads may run in SCHED_FIFO (`--rt-priority`)."""
    name = "realtime scheduling"
    if priority <= 0:
        return Finding(
            name, "not asked (--rt-priority 0)", MARGINAL,
            "under the normal scheduler any busy process preempts the loops: keep the "
            "default --rt-priority",
        )  # fmt: skip
    if error is None:
        return Finding(name, f"SCHED_FIFO {priority} permitted", OK)
    return Finding(
        name, f"SCHED_FIFO {priority} refused ({error})", MARGINAL,
        f"run the sites as root, or allow SCHED_FIFO for their user: `rtprio {priority}` in "
        f"/etc/security/limits.conf (LimitRTPRIO={priority} in a systemd unit), or "
        "CAP_SYS_NICE on the real interpreter (setcap cap_sys_nice+ep \"$(readlink -f "
        "\"$(which python)\")\"; every user of that interpreter gets it); without it the loops "
        "miss more under load",
    )  # fmt: skip


def judge_wakeup(held: bool | None) -> Finding:
    """Whether the loops can keep idle CPUs from halting (/dev/cpu_dma_latency)."""
    name = "CPU wake-up latency"
    if held is None:
        return Finding(name, "not asked (--rt-priority 0)", OK)
    if held:
        return Finding(name, "/dev/cpu_dma_latency held at 0 µs", OK)
    return Finding(
        name, "/dev/cpu_dma_latency not writable", MARGINAL,
        "only root may write it by default (a udev rule such as KERNEL==\"cpu_dma_latency\", "
        "GROUP=\"realtime\", MODE=\"0660\" lets a group); without it an idle CPU wakes the "
        "loop late",
    )  # fmt: skip


def judge_engine(us_per_tick: float) -> Finding:
    """How fast this host runs the control code now, against what the live targets needed."""
    measured = (
        f"the control code, run in one process: {us_per_tick:.0f} µs per tick (both sites "
        "and the link)"
    )
    name = "CPU speed"
    if us_per_tick <= ENGINE_OK_US:
        return Finding(name, measured, OK)
    if us_per_tick <= ENGINE_MARGINAL_US:
        return Finding(
            name, measured, MARGINAL,
            "a live site's tick costs 2-3x its share of this, with four processes on the "
            f"CPUs: above {ENGINE_OK_US:.0f} µs its work p99 passes 200 µs (226-252 µs were "
            "measured at 78-83 µs, where misses stayed < 0.1 %); at 107-154 µs expect ~1 % "
            "of deadlines missed and some DEGRADED ticks (no unplanned hold in the 10 s runs "
            "of either; at 119-122 µs two 10-minute runs held once each; docs/BENCHMARKS.md)",
        )  # fmt: skip
    return Finding(
        name, measured, NO,
        f"above {ENGINE_MARGINAL_US:.0f} µs the loops cannot keep 1 kHz (19-54 % of "
        "deadlines missed were measured at 181-193 µs): use a faster or less shared host",
    )  # fmt: skip


def judge_loop(summary: dict[str, Any], fifo: bool) -> Finding:
    """A bare 1 kHz loop's timing here (`TickTiming.summary`)."""
    ticks, misses = summary["ticks"], summary["deadline_misses"]
    miss = misses / ticks
    late = summary["wake_lateness_us"]
    measured = (
        f"{ticks} ticks{' in SCHED_FIFO' if fifo else ''}: {misses} missed ({100 * miss:.2f} "
        f"%), wake-up late by {_us(late['p99'])} at p99, {_us(late['max'])} at worst"
    )
    name = "1 kHz loop"
    if miss <= LOOP_OK_MISS:
        return Finding(name, measured, OK)
    advice = (
        "this host stalls a loop that does nothing: other processes, or (on a VM) its host, "
        "take the CPUs" + ("" if fifo else " (this loop ran without SCHED_FIFO: see above)")
    )
    if miss <= LOOP_MARGINAL_MISS:
        return Finding(name, measured, MARGINAL, advice)
    return Finding(name, measured, NO, advice + "; a live session here will degrade")


def _us(value: float) -> str:
    """A duration in µs, in ms from 10 ms on."""
    return f"{value / 1e3:.1f} ms" if value >= 10_000 else f"{value:.0f} µs"


# -- measurements (the shell) ---------------------------------------------------------------


def usable_cpus() -> tuple[int, int]:
    """CPUs this process may run on, and the host's."""
    total = os.cpu_count() or 1
    try:
        return len(os.sched_getaffinity(0)), total
    except AttributeError:  # not Linux
        return total, total


def fifo_error(priority: int) -> str | None:
    """None if a thread may enter SCHED_FIFO at `priority`, else why not; tried on a thread
    of its own, which then ends."""
    if priority <= 0:
        return None
    result: list[str | None] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (PermissionError, OSError, AttributeError) as exc:
            result.append(str(exc) or type(exc).__name__)
        else:
            result.append(None)

    t = threading.Thread(target=attempt, name="check-fifo")
    t.start()
    t.join()
    return result[0]


def engine_us_per_tick(seconds: float = 1.0, repeats: int = 2) -> float:
    """The in-process engine's wall time per tick over `seconds` of the default run, best of
    `repeats` [µs] (the figure docs/BENCHMARKS.md's live results are set against)."""
    from telerehab.engine import run_inproc
    from telerehab_runtime.files import load_config, load_trajectory

    cfg = load_config(None, [f"run.duration_s={seconds}"])
    trajectory = load_trajectory(cfg)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        run_inproc(cfg, trajectory)
        best = min(best, time.perf_counter() - t)
    return 1e6 * best / cfg.run.n_ticks


def bare_loop(seconds: float, rt_priority: int) -> tuple[dict[str, Any], bool, bool | None]:
    """A 1 kHz loop doing nothing, paced as a site paces its control thread (SCHED_FIFO at
    `rt_priority` where permitted, the CPUs kept awake, the same spin): its timing summary,
    whether it ran in SCHED_FIFO, and whether the CPUs were kept awake (None: not asked)."""
    from telerehab_runtime.clock import Pacer, TickTiming
    from telerehab_runtime.realtime import FIFO_SPIN_NS, SPIN_NS, cpus_awake, make_realtime

    out: dict[str, Any] = {}

    def loop() -> None:
        fifo = make_realtime(rt_priority) if rt_priority > 0 else False
        with cpus_awake(rt_priority > 0, warn=False) as awake:
            clock = time.monotonic_ns
            pacer = Pacer(
                1_000_000, clock() + 20_000_000, spin_ns=FIFO_SPIN_NS if fifo else SPIN_NS
            )
            timing = TickTiming(pacer)
            for k in range(max(1, round(seconds * 1000))):
                timing.record(pacer.wait(k), clock())
        out.update(summary=timing.summary(), fifo=fifo, awake=awake if rt_priority > 0 else None)

    # a thread of its own: SCHED_FIFO ends with it, not with this command
    t = threading.Thread(target=loop, name="check-loop")
    t.start()
    t.join()
    return out["summary"], out["fifo"], out["awake"]


def run_checks(seconds: float, rt_priority: int) -> tuple[list[Finding], dict[str, Any]]:
    """Every check, in order; the findings and the raw measurements."""
    import logging

    usable, total = usable_cpus()
    error = fifo_error(rt_priority)
    engine = engine_us_per_tick()
    # make_realtime warns when refused: said once, in the table
    with _quiet(logging.getLogger("telerehab_runtime.realtime")):
        loop, fifo, awake = bare_loop(seconds, rt_priority)
    findings = [
        judge_cpus(usable, total),
        judge_fifo(rt_priority, error),
        judge_wakeup(awake),
        judge_engine(engine),
        judge_loop(loop, fifo),
    ]
    raw = {
        "host": socket.gethostname(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "seconds": seconds,
        "thresholds": {
            "engine_ok_us": ENGINE_OK_US,
            "engine_marginal_us": ENGINE_MARGINAL_US,
            "loop_ok_miss": LOOP_OK_MISS,
            "loop_marginal_miss": LOOP_MARGINAL_MISS,
        },
        "cpus": {"usable": usable, "total": total},
        "load_average": list(os.getloadavg()),
        "rt_priority": rt_priority,
        "sched_fifo_error": error,
        "cpus_awake": awake,
        "engine_us_per_tick": engine,
        "loop": {
            k: loop[k]
            for k in (
                "ticks",
                "deadline_misses",
                "deadline_miss_rate",
                "period_jitter_us",
                "wake_lateness_us",
            )
        },
    }
    return findings, raw


@contextlib.contextmanager
def _quiet(logger: Any) -> Any:
    before = logger.disabled
    logger.disabled = True
    try:
        yield
    finally:
        logger.disabled = before


def findings_json(findings: list[Finding], raw: dict[str, Any]) -> dict[str, Any]:
    return {"verdict": overall(findings), "findings": [asdict(f) for f in findings], **raw}
