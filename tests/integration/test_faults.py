"""Faults in realtime runs: kill -9 of the master, the relay or the slave, a relay or a master
frozen (SIGSTOP) for less or more than the watchdog, a master restarted mid-run. The slave
rides through a stall shorter than the watchdog, holds within one tick of it otherwise,
resumes within 300 ms of the link being fresh again, never exceeds the force limit, and does
not crash; the master keeps running without feedback; a killed site's trace survives.

Every hold is measured against the slave's trace on its own terms: the last tick at which
`master_seq` advanced (a fresh master sample), not the slave's gap counter. A hold is the
fault's unless the slave's or the master's own loop stalled for most of a watchdog just
before it (a busy host: the slave then catches up faster than samples arrive, or the master
falls silent, and the slave holds, as it should); such holds are reported, never taken for
the fault's. A relay stalled by the host for longer than the watchdog is the fault itself,
unannounced: on a saturated host these tests can fail for that reason alone."""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from common.config import SafetyConfig
from common.protocol import SAFETY_STATES, Keys
from telerehab.replay import describe, replay_run
from telerehab_runtime.tracefile import read_trace
from telerehab_runtime.transport import ZenohOptions, open_session
from tests.host_probe import host_assert
from tests.support import Process, Processes, common_args, free_port, timing_a_fault

# multiprocess runs of a few seconds each
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.host_timing]

HOLD, RUN = SAFETY_STATES.index("HOLD"), SAFETY_STATES.index("RUN")
DURATION = "6"
WATCHDOG_TICKS = round(SafetyConfig().watchdog_s / 1e-3)
# after a hold the link caused, RUN again within this long of the link being fresh [ticks]
RESUME_WITHIN = 300
# after SIGCONT of a frozen relay or master, its samples fresh again at the slave within
# this long [ms] (measured 24-75 ms on a slow VM, 156 ms once on one running this code 3x
# slower: the relay works off 400 queued samples each way, ~0.14 ms each there, and the
# master catches up 400 ticks; a link that waited for a reconnection would take seconds)
LINK_BACK_WITHIN = 400
# a fault injected once a site reported tick k: its last fresh sample is after k - this
FAULT_MARGIN = 100
# ticks after the reported tick within which a fault sent then has surely happened
FAULT_WINDOW_TICKS = 1500


class StatusWatch:
    """The sites' status messages, to act at a given tick of the run or on a reported state."""

    def __init__(self, endpoint: str, session: str) -> None:
        self.last: dict[str, dict[str, Any]] = {}
        self._cond = threading.Condition()
        self._session = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
        self._session.declare_subscriber(Keys(session).status("*"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        status = msgpack.unpackb(sample.payload.to_bytes())
        with self._cond:
            role = status["role"]
            self.last[role] = status
            self._cond.notify_all()

    def wait_for(self, role: str, what: str, ok: Any, timeout_s: float = 30.0) -> None:
        with self._cond:
            done = self._cond.wait_for(lambda: role in self.last and ok(self.last[role]), timeout_s)
        assert done, f"{role} never reported {what}: {self.last.get(role)}"

    def wait_tick(self, role: str, tick: int, timeout_s: float = 30.0) -> None:
        self.wait_for(role, f"tick {tick}", lambda s: s["tick"] >= tick, timeout_s)

    def close(self) -> None:
        self._session.close()


def start_realtime(procs: Processes, tmp: Path, session: str) -> tuple[str, dict[str, Process]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = {}
    p["netem"] = procs.start("netem", "netem", "-l", endpoint,
                             *common_args(session, tmp, "netem", "realtime"))  # fmt: skip
    p["netem"].wait_ready()
    for role in ("slave", "master"):
        p[role] = procs.start(role, f"{role}_site", "-e", endpoint, "--duration", DURATION,
                              *common_args(session, tmp, role, "realtime"))  # fmt: skip
    for role in ("slave", "master"):
        p[role].wait_ready()
    return endpoint, p


def slave_trace(tmp: Path) -> dict[str, np.ndarray]:
    table = read_trace(tmp / "slave" / "slave")
    return {c: table.column(c).to_numpy() for c in table.column_names}


def own_stalls(tmp: Path) -> list[tuple[int, float]]:
    """The sites' own loop stalls: (tick that started late, how late [ms]), slave and master
    (a stalled master sends nothing, then a burst; the relay keeps no such record)."""
    stalls = []
    for role in ("slave", "master"):
        path = tmp / role / f"{role}.json"
        if path.exists():
            timing = json.loads(path.read_text())["timing"]
            stalls += [(int(st["tick"]), float(st["late_ms"])) for st in timing.get("stalls", [])]
    return sorted(stalls)


def hold_onsets(s: dict[str, np.ndarray], stalls: list[tuple[int, float]] = ()) -> list[int]:
    """Ticks at which a hold began, but those that the sites' own loop stalls explain."""
    state = s["safety"]
    onsets = np.flatnonzero((state[1:] == HOLD) & (state[:-1] != HOLD)) + 1
    if state[0] == HOLD:
        onsets = np.concatenate([[0], onsets])
    return [
        int(h)
        for h in onsets
        if not any(
            late >= 0.7 * WATCHDOG_TICKS and h - WATCHDOG_TICKS - late - 10 <= tick <= h
            for tick, late in stalls
        )
    ]


def assert_safe(tmp: Path) -> dict[str, np.ndarray]:
    s = slave_trace(tmp)
    force = np.hypot(s["fe_x_N"], s["fe_y_N"])
    site = json.loads((tmp / "slave" / "slave.json").read_text())
    assert site["completed"], site["error"]
    assert force.max() <= site["config"]["safety"]["force_limit_N"]
    assert np.all(np.isfinite(s["xs_x_m"]))
    return s


def fresh_ticks(s: dict[str, np.ndarray]) -> np.ndarray:
    """Ticks at which a fresh master sample arrived: `master_seq` changed (a restarted
    master counts again from 0)."""
    seq = s["master_seq"]
    return np.flatnonzero((np.diff(seq) != 0) & (seq[1:] >= 0)) + 1


def first_hold(tmp: Path, s: dict[str, np.ndarray], after: int) -> tuple[int, int]:
    """(last tick with a fresh master sample before the fault's hold, that hold's tick):
    the first hold after the fault, which began once a site reported tick `after`; none
    before it but those the sites' own loop stalls explain (a frozen master's stall is the
    fault itself: its hold counts)."""
    after -= FAULT_MARGIN
    stalls = own_stalls(tmp)
    fresh = fresh_ticks(s)
    last_fresh = {h: int(fresh[fresh < h].max()) for h in hold_onsets(s)}
    before = [h for h in hold_onsets(s, stalls) if last_fresh[h] < after]
    host_assert(not before, f"held at ticks {before}, before the fault; site loop stalls {stalls}")
    holds = [h for h, last in last_fresh.items() if last >= after]
    assert holds, f"the slave never held; site loop stalls {stalls}"
    return last_fresh[holds[0]], holds[0]


def resume_after(s: dict[str, np.ndarray], hold: int) -> tuple[int, int]:
    """(first tick with a fresh master sample after the hold, first RUN tick after it)."""
    fresh = fresh_ticks(s)
    back = fresh[fresh > hold]
    host_assert(back.size, "the link never came back")
    after = np.flatnonzero(s["safety"][hold:] == RUN)
    host_assert(after.size, "the slave never resumed")
    return int(back[0]), hold + int(after[0])


def longest_gap(s: dict[str, np.ndarray], after: int, until: int | None = None) -> int:
    """The longest run of ticks without a fresh master sample between ticks `after` and
    `until` [ticks]."""
    fresh = fresh_ticks(s)
    fresh = fresh[(fresh >= after) & (fresh <= (until if until is not None else fresh.max()))]
    return int(np.max(np.diff(fresh)))


def assert_replays(tmp: Path, *cut: str) -> None:
    """Whatever the fault did, the sites were their pure cores fed the samples their traces
    say they held: replayed in process, both traces come back bit for bit (`telerehab
    replay`). `cut`: a site's replay may stop early for one of these reasons (its peer's
    trace ends before the samples it held: a killed peer; or they go back: a restarted one)."""
    report = replay_run(tmp, ideal=False)
    assert all(d is None for d in report.differences.values()), describe(report)
    for reason in report.cut.values():
        assert reason is None or any(c in reason for c in cut), describe(report)
    if not cut:
        assert report.identical, describe(report)


@pytest.fixture
def watch_factory():
    made: list[StatusWatch] = []

    def make(endpoint: str, session: str) -> StatusWatch:
        made.append(StatusWatch(endpoint, session))
        return made[-1]

    yield make
    for w in made:
        w.close()


def test_kill_9_of_the_master(procs: Processes, tmp_path: Path, watch_factory) -> None:
    endpoint, p = start_realtime(procs, tmp_path, "kill-master")
    watch = watch_factory(endpoint, "kill-master")
    watch.wait_tick("master", 2500)
    p["master"].signal(signal.SIGKILL)
    assert p["slave"].wait(60) == 0, p["slave"].output
    s = assert_safe(tmp_path)
    fresh, hold = first_hold(tmp_path, s, after=2500)
    assert hold - fresh == WATCHDOG_TICKS + 1  # held the tick after the watchdog expired
    assert s["safety"][-1] == HOLD  # no master: it never resumed
    # the killed master lost at most its last second of trace
    master = read_trace(tmp_path / "master" / "master")
    killed_at = int(s["master_seq"][fresh])
    assert master.num_rows >= killed_at - 1000
    assert master.num_rows > 1500
    assert_replays(tmp_path, "past the master's trace")


def test_kill_9_of_the_relay(procs: Processes, tmp_path: Path, watch_factory) -> None:
    endpoint, p = start_realtime(procs, tmp_path, "kill-relay")
    watch = watch_factory(endpoint, "kill-relay")
    watch.wait_tick("slave", 2500)
    p["netem"].signal(signal.SIGKILL)
    assert p["slave"].wait(60) == 0, p["slave"].output
    assert p["master"].wait(60) == 0, p["master"].output
    s = assert_safe(tmp_path)
    fresh, hold = first_hold(tmp_path, s, after=2500)
    assert hold - fresh == WATCHDOG_TICKS + 1
    master = json.loads((tmp_path / "master" / "master.json").read_text())
    assert master["completed"] and master["feedback"]["lost_ticks"] > 1000  # it kept running
    assert_replays(tmp_path)


def test_kill_9_of_the_slave(procs: Processes, tmp_path: Path, watch_factory) -> None:
    """The master reports the lost feedback, keeps running to the end and ends cleanly."""
    endpoint, p = start_realtime(procs, tmp_path, "kill-slave")
    watch = watch_factory(endpoint, "kill-slave")
    watch.wait_tick("slave", 2500)
    p["slave"].signal(signal.SIGKILL)
    watch.wait_for("master", "lost feedback", lambda st: st.get("feedback") == "lost")
    lost_at = watch.last["master"]["tick"]
    watch.wait_tick("master", lost_at + 1000)  # still running without it
    assert p["master"].wait(60) == 0, p["master"].output
    master = json.loads((tmp_path / "master" / "master.json").read_text())
    assert master["completed"], master["error"]
    assert master["ticks"] == int(float(DURATION) * 1000)
    assert master["feedback"]["lost_ticks"] > 2000
    assert master["feedback"]["events"][-1]["feedback"] == "lost"
    assert read_trace(tmp_path / "master" / "master").num_rows == master["ticks"]
    assert_replays(tmp_path, "past the slave's trace")


def test_relay_frozen_for_50_ms_rides_through(
    procs: Processes, tmp_path: Path, watch_factory
) -> None:
    """A stall shorter than the watchdog: the slave carries on, never holds."""
    endpoint, p = start_realtime(procs, tmp_path, "stall")
    watch = watch_factory(endpoint, "stall")
    watch.wait_tick("slave", 2000)
    with timing_a_fault():
        p["netem"].signal(signal.SIGSTOP)
        time.sleep(0.05)  # the fault itself: the relay is frozen for 50 ms
        p["netem"].signal(signal.SIGCONT)
    assert p["slave"].wait(60) == 0, p["slave"].output
    assert p["master"].wait(60) == 0, p["master"].output
    s = assert_safe(tmp_path)
    stalls = own_stalls(tmp_path)
    # around the fault (sent once the slave reported tick 2000): a later freeze of the whole
    # machine, both sites' loops at once (seen: 87 ms), is not the relay's
    gap = longest_gap(s, 2000, 2000 + FAULT_WINDOW_TICKS)
    # the stall was there: without it the longest gap is a few ms on a quiet VM. What the
    # slave sees is shorter than the 50 ms freeze by what it, or the relay, had queued but
    # not yet taken when the relay froze: 31 ms seen on a VM whose bare 1 kHz loop missed 6 %
    # of its ticks (the freeze itself is timed in SCHED_FIFO: 50 ms)
    assert gap >= 20, f"longest link gap {gap} ms: the stall was not seen"
    host_assert(gap < WATCHDOG_TICKS, f"longest link gap {gap} ms; site loop stalls {stalls}")
    host_assert(not hold_onsets(s, stalls), f"held; site loop stalls {stalls}")
    assert_replays(tmp_path)


@pytest.mark.parametrize("role", ["netem", "master"])
def test_frozen_past_the_watchdog_holds_then_resumes_within_300_ms(
    procs: Processes, tmp_path: Path, watch_factory, role: str
) -> None:
    """The relay or the master frozen for 400 ms: HOLD the tick after the watchdog, RUN again
    within 300 ms of the link being fresh again (and of SIGCONT)."""
    session = f"freeze-{role}"
    endpoint, p = start_realtime(procs, tmp_path, session)
    watch = watch_factory(endpoint, session)
    watch.wait_tick("slave", 2000)
    with timing_a_fault():
        p[role].signal(signal.SIGSTOP)
        time.sleep(0.4)  # the fault itself
        p[role].signal(signal.SIGCONT)
        cont_ns = time.monotonic_ns()  # CLOCK_MONOTONIC: the clock of the sites' tick times
    assert p["slave"].wait(60) == 0, p["slave"].output
    assert p["master"].wait(60) == 0, p["master"].output
    s = assert_safe(tmp_path)
    fresh, hold = first_hold(tmp_path, s, after=2000)
    assert hold - fresh == WATCHDOG_TICKS + 1
    back, resumed = resume_after(s, hold)
    host_assert(resumed - back <= RESUME_WITHIN, f"RUN {resumed - back} ms after the link was back")
    # and the link itself fresh again soon after SIGCONT: the relay (or the master) first
    # works off what queued up in its sockets during the freeze, 24-75 ms on a slow VM; when
    # the slave's tick `back` began, on its own clock (a tick estimated from its statuses
    # was off by up to 170 ms on a slow VM)
    began = read_trace(tmp_path / "slave" / "slave_timing").column("start_ns").to_numpy()
    back_ms = (int(began[back]) - cont_ns) / 1e6
    host_assert(back_ms <= LINK_BACK_WITHIN, f"link fresh {back_ms:.0f} ms after SIGCONT")
    assert_replays(tmp_path)


def test_relay_frozen_for_2_s_then_a_burst(procs: Processes, tmp_path: Path, watch_factory) -> None:
    endpoint, p = start_realtime(procs, tmp_path, "freeze")
    watch = watch_factory(endpoint, "freeze")
    watch.wait_tick("slave", 1500)
    with timing_a_fault():
        p["netem"].signal(signal.SIGSTOP)
        time.sleep(2.0)  # the fault itself: the relay is frozen for 2 s
        p["netem"].signal(signal.SIGCONT)
    assert p["slave"].wait(60) == 0, p["slave"].output
    assert p["master"].wait(60) == 0, p["master"].output
    s = assert_safe(tmp_path)
    fresh, hold = first_hold(tmp_path, s, after=1500)
    assert hold - fresh == WATCHDOG_TICKS + 1
    back, resumed = resume_after(s, hold)
    assert resumed - hold > 1500  # held through the freeze
    host_assert(resumed - back <= RESUME_WITHIN, f"RUN {resumed - back} ms after the link was back")
    # the stale burst after SIGCONT was never applied backwards in time
    applied = s["master_seq"][s["master_seq"] >= 0]
    assert np.all(np.diff(applied) >= 0)
    assert_replays(tmp_path)


def test_master_restarted_mid_run(procs: Processes, tmp_path: Path, watch_factory) -> None:
    endpoint, p = start_realtime(procs, tmp_path, "restart")
    watch = watch_factory(endpoint, "restart")
    watch.wait_tick("master", 1500)
    p["master"].signal(signal.SIGKILL)
    p["master"].popen.wait(10)
    again_args = common_args("restart", tmp_path / "again", "master", "realtime")
    again = procs.start("master2", "master_site", "-e", endpoint, "--duration", "3", *again_args)
    again.wait_ready()
    assert again.wait(60) == 0, again.output
    assert p["slave"].wait(60) == 0, p["slave"].output
    s = assert_safe(tmp_path)
    fresh, hold = first_hold(tmp_path, s, after=1500)
    assert hold - fresh == WATCHDOG_TICKS + 1
    back, resumed = resume_after(s, hold)
    host_assert(resumed - back <= RESUME_WITHIN, "the pair did not resume with the new master")
    # after the restart the slave applies the new master's ticks, which start again at 0
    assert s["master_seq"][resumed] < 1500
    site = json.loads((tmp_path / "slave" / "slave.json").read_text())
    reasons = [e["reason"] for e in site["safety"]["events"]]
    assert "watchdog" in reasons and "resume" in reasons
    # the first master's part: the slave's replay stops where that master's trace ends (it
    # was killed) or, if the trace holds every sample it sent, where the new master's begin
    assert_replays(tmp_path, "past the master's trace", "after")
