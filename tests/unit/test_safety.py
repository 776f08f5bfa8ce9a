"""The slave's safety supervisor (pure): watchdog, limits, protective hold, smooth resume,
and the ride-through of link gaps shorter than the watchdog."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from common.config import Config, SafetyConfig
from common.protocol import SAFETY_STATES
from master_site.core import MasterCore
from slave_site.core import SlaveCore
from slave_site.safety import DEGRADED, HOLD, RUN, STOPPED, Supervisor, blend
from telerehab_runtime.files import load_config, load_trajectory

HOLD_I, RUN_I = SAFETY_STATES.index("HOLD"), SAFETY_STATES.index("RUN")
DT = 1e-3
# ticks of the default watchdog
WATCHDOG_TICKS = round(SafetyConfig().watchdog_s / DT)


def run_pair(
    cfg: Config, drop: Callable[[int], bool] = lambda k: False, stop_at: int | None = None
) -> tuple[MasterCore, SlaveCore]:
    """Master and slave cores on a perfect link, except m2s samples where drop(k)."""
    traj = load_trajectory(cfg)
    m, s = MasterCore(cfg, traj), SlaveCore(cfg, traj)
    dt_ns = cfg.run.dt_ns
    for k in range(cfg.run.n_ticks):
        if k == stop_at:
            s.request_stop()
        now = k * dt_ns
        pm, ps = m.outgoing(now), s.outgoing(now)
        if not drop(k):
            s.receive(pm, now)
        m.receive(ps, now)
        m.step()
        s.step()
    return m, s


def test_blend_is_minimum_jerk() -> None:
    assert blend(0.0) == (0.0, 0.0, 0.0) and blend(1.0) == (1.0, 0.0, 0.0)
    b, db, ddb = blend(0.5)
    assert b == pytest.approx(0.5) and db == pytest.approx(1.875) and ddb == pytest.approx(0.0)
    h = 1e-6
    assert blend(0.3)[1] == pytest.approx((blend(0.3 + h)[0] - blend(0.3 - h)[0]) / (2 * h))


@pytest.mark.parametrize("watchdog_s", [0.02, 0.1, 0.25])
def test_link_gap_degrades_then_holds_at_the_watchdog(watchdog_s: float) -> None:
    sup = Supervisor(SafetyConfig(watchdog_s=watchdog_s), DT)
    n = round(watchdog_s / DT)
    states = [sup.update(k * DT, k * DT, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0) for k in range(n + 5)]
    assert states[5] == RUN and states[6] == DEGRADED
    assert states[n] == DEGRADED and states[n + 1] == HOLD  # held one tick after the watchdog
    assert [t.reason for t in sup.transitions] == ["link late", "watchdog"]


def test_default_watchdog_is_100_ms() -> None:
    """The README's rationale is written for this value ("Safety")."""
    assert SafetyConfig().watchdog_s == 0.1


@pytest.mark.parametrize(
    ("state", "reason"),
    [
        ((1.0, 0.5, 0.0, 0.0, 35.0, 0.0), "force"),
        ((1.0, 0.5, 6.0, 0.0, 0.0, 0.0), "speed"),
        ((1.95, 0.0, 0.0, 0.0, 0.0, 0.0), "workspace"),
        ((0.05, 0.0, 0.0, 0.0, 0.0, 0.0), "workspace"),
        ((float("nan"), 0.5, 0.0, 0.0, 0.0, 0.0), "not_finite"),
    ],
    ids=["force", "speed", "outside", "inside", "nan"],
)
def test_limits_hold_at_once(state: tuple[float, ...], reason: str) -> None:
    sup = Supervisor(SafetyConfig(), 1e-3)
    assert sup.update(0.0, 0.0, *state) == HOLD
    assert sup.transitions[-1].reason == reason


def test_resume_needs_a_fresh_link_and_low_force_for_a_while() -> None:
    cfg = SafetyConfig()
    sup = Supervisor(cfg, 1e-3)
    sup.update(0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 35.0, 0.0)  # force: hold
    # the force falls below 70 % of the limit, the link is fresh: 50 ms later it resumes
    states = [sup.update(k * 1e-3, 0.0, 1.0, 0.5, 0.0, 0.0, 20.0, 0.0) for k in range(1, 60)]
    assert states.index(RUN) == 49
    # a hold that sees a force above 70 % of the limit stays held
    sup2 = Supervisor(cfg, 1e-3)
    sup2.update(0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 35.0, 0.0)
    assert all(sup2.update(k * 1e-3, 0.0, 1, 0.5, 0, 0, 29.0, 0) == HOLD for k in range(1, 200))


def test_a_link_hold_resumes_whatever_the_arm_does_a_limit_hold_only_once_settled() -> None:
    """Link back, force low, the patient moving the arm at 0.2 m/s: a watchdog hold resumes
    after resume_after_s of fresh link, a force hold waits for the arm to settle."""
    cfg = SafetyConfig()
    moving = (1.0, 0.5, 0.2, 0.0, 10.0, 0.0)  # x, y, ẋ, ẏ, f_x, f_y
    link = Supervisor(cfg, DT)
    link.update(0.0, 0.0, *moving)
    assert link.update(DT, cfg.watchdog_s + DT, *moving) == HOLD
    states = [link.update(k * DT, 0.0, *moving) for k in range(2, 200)]
    assert states.index(RUN) == round(cfg.resume_after_s / DT) - 1
    # a jittery link is back enough (a sample every 30 ms), a single sample is not
    jitter = Supervisor(cfg, DT)
    jitter.update(0.0, cfg.watchdog_s + DT, *moving)
    gaps = [(k % 30) * DT for k in range(200)]
    states = [jitter.update(k * DT, gaps[k], *moving) for k in range(1, 200)]
    assert states.index(RUN) == round(cfg.resume_after_s / DT) - 1
    once = Supervisor(cfg, DT)
    once.update(0.0, cfg.watchdog_s + DT, *moving)
    assert all(once.update(k * DT, (k - 1) * DT, *moving) == HOLD for k in range(1, 200))
    force = Supervisor(cfg, DT)
    force.update(0.0, 0.0, 1.0, 0.5, 0.2, 0.0, 35.0, 0.0)
    assert force.hold_reason == "force"
    assert all(force.update(k * DT, 0.0, *moving) == HOLD for k in range(1, 500))
    # nor does a link hold resume into a force near the limit, or a limit being approached
    for state in ((1.0, 0.5, 0.2, 0.0, 29.0, 0.0), (1.0, 0.5, 6.0, 0.0, 10.0, 0.0)):
        held = Supervisor(cfg, DT)
        held.update(0.0, cfg.watchdog_s + DT, *moving)
        assert held.hold_reason == "watchdog"
        assert all(held.update(k * DT, 0.0, *state) == HOLD for k in range(1, 500))


def test_supervisor_off_never_holds() -> None:
    sup = Supervisor(SafetyConfig(enabled=False), 1e-3)
    assert sup.update(0.0, 1.0, 1.0, 0.5, 9.0, 0.0, 99.0, 0.0) == RUN


def test_default_reproduction_never_leaves_run() -> None:
    _, s = run_pair(load_config(None, ["run.duration_s=6"]))
    assert np.all(s.trace.columns_dict()["safety"] == RUN_I)


def test_link_outage_holds_within_watchdog_plus_one_tick_and_resumes_smoothly() -> None:
    cfg = load_config(None, ["run.duration_s=5"])
    outage = range(2500, 2800)
    _, s = run_pair(cfg, drop=lambda k: k in outage)
    tr = s.trace.columns_dict()
    state = tr["safety"]
    first_hold = int(np.argmax(state == HOLD_I))
    last_fresh = outage.start - 1
    assert first_hold - last_fresh == WATCHDOG_TICKS + 1  # held one tick after the watchdog
    resumed = first_hold + int(np.argmax(state[first_hold:] == RUN_I))
    # a link hold resumes once the link has been fresh for resume_after_s (50 ms)
    assert resumed - outage.stop == round(cfg.safety.resume_after_s / DT) - 1
    # no jump: the command moves by small steps around the resume, and the reference glides
    # from where the arm is, at the arm's velocity
    around = slice(resumed - 5, resumed + 600)
    assert np.max(np.abs(np.diff(tr["U_x_N"][around]))) < 2.0
    assert np.max(np.abs(np.diff(tr["U_y_N"][around]))) < 2.0
    glide = slice(resumed, resumed + 600)
    assert np.max(np.abs(np.diff(tr["xref_x_m"][glide]))) < 5e-3
    assert np.max(np.abs(np.diff(tr["xref_y_m"][glide]))) < 5e-3
    for ax in "xy":
        assert abs(tr[f"xref_{ax}_m"][resumed] - tr[f"xs_{ax}_m"][resumed]) < 1e-3  # x̃ = 0
        assert abs(tr[f"dxref_{ax}_mps"][resumed] - tr[f"dxs_{ax}_mps"][resumed]) < 1e-3
    # and after the glide it follows the master again
    assert np.max(np.abs(tr["xs_x_m"][-500:] - tr["xref_x_m"][-500:])) < 0.02


def test_hold_yields_to_the_patient_and_ramps_the_force_down() -> None:
    cfg = load_config(None, ["run.duration_s=4"])
    _, s = run_pair(cfg, drop=lambda k: k >= 1500)  # the master goes silent for good
    tr = s.trace.columns_dict()
    assert tr["safety"][-1] == HOLD_I
    force = np.hypot(tr["fe_x_N"], tr["fe_y_N"])
    hold = int(np.argmax(tr["safety"] == HOLD_I))
    assert force[-1] < 0.5 * force[hold]  # the arm yielded towards the patient's rest
    assert np.max(np.abs(np.diff(tr["U_x_N"][hold:]))) < 5.0  # blended in, no kick


@pytest.mark.slow
def test_stiff_patient_never_sees_more_than_the_force_limit() -> None:
    cfg = load_config(None, ["run.duration_s=10", "patient.K_e_N_per_m=200"])
    _, s = run_pair(cfg)
    tr = s.trace.columns_dict()
    force = np.hypot(tr["fe_x_N"], tr["fe_y_N"])
    assert np.any(tr["safety"] == HOLD_I)
    assert force.max() <= cfg.safety.force_limit_N
    # without the supervisor the same patient is pushed far beyond it
    off = load_config(
        None, ["run.duration_s=10", "patient.K_e_N_per_m=200", "safety.enabled=false"]
    )
    _, s_off = run_pair(off)
    tr_off = s_off.trace.columns_dict()
    assert np.hypot(tr_off["fe_x_N"], tr_off["fe_y_N"]).max() > 1.2 * cfg.safety.force_limit_N


def test_stop_request_holds_then_stops_and_brakes() -> None:
    cfg = load_config(None, ["run.duration_s=2"])
    _, s = run_pair(cfg, stop_at=1000)
    tr = s.trace.columns_dict()
    states = [SAFETY_STATES[int(v)] for v in tr["safety"]]
    assert states[999] == RUN and states[1000] == HOLD
    stopped = states.index(STOPPED)
    assert stopped == 1000 + round(cfg.safety.hold_ramp_s / cfg.run.dt_s)
    assert np.all(tr["dxs_x_mps"][stopped + 1 :] == 0.0)
    assert np.all(tr["xs_x_m"][stopped + 1 :] == tr["xs_x_m"][stopped + 1])


def test_before_the_first_sample_the_slave_waits_instead_of_holding() -> None:
    """A delayed link: no sample yet is not a lost link. The slave waits at its start pose
    (DEGRADED), then follows at once when the first sample arrives: no hold, no glide."""
    cfg = load_config(None, ["run.duration_s=1", "network.m2s=delay 80ms"])
    from telerehab.engine import run_inproc

    s = run_inproc(cfg).slave
    tr = s.trace.columns_dict()
    states = [SAFETY_STATES[int(v)] for v in tr["safety"]]
    assert set(states[:80]) == {"DEGRADED"} and set(states[81:]) == {"RUN"}
    assert np.all(tr["xs_x_m"][:80] == tr["xs_x_m"][0])
    reasons = [t.reason for t in s.supervisor.transitions]
    assert reasons == ["waiting for the master", "link fresh", "end of run"]


# ------------------------------------------------------------------ riding through link gaps

RIDE_CFG = ["run.duration_s=3.6"]


def _steps(tr: dict[str, np.ndarray], window: slice) -> dict[str, float]:
    """How the commanded reference (before δ) and the command move tick to tick: position
    steps beyond what its velocity explains [m], acceleration [m/s²], jerk [m/s³], and the
    largest change of the command [N]."""
    out = {"step": 0.0, "acc": 0.0, "jerk": 0.0, "dU": 0.0}
    for ax in "xy":
        x, v = tr[f"xcmd_{ax}_m"][window], tr[f"dxcmd_{ax}_mps"][window]
        mid = 0.5 * (v[1:] + v[:-1]) * DT
        out["step"] = max(out["step"], float(np.max(np.abs(np.diff(x) - mid))))
        out["acc"] = max(out["acc"], float(np.max(np.abs(np.diff(v)))) / DT)
        out["jerk"] = max(out["jerk"], float(np.max(np.abs(np.diff(v, 2)))) / DT**2)
        out["dU"] = max(out["dU"], float(np.max(np.abs(np.diff(tr[f"U_{ax}_N"][window])))))
    return out


@pytest.fixture(scope="module")
def clean_ride() -> dict[str, np.ndarray]:
    _, s = run_pair(load_config(None, RIDE_CFG))
    return s.trace.columns_dict()


@pytest.mark.parametrize(("start", "gap"), [(2500, 40), (3000, 5), (3000, 60), (3000, 95)])
def test_a_gap_shorter_than_the_watchdog_rides_through_without_a_step(
    clean_ride: dict[str, np.ndarray], start: int, gap: int
) -> None:
    """No hold, and neither the gap nor the first fresh sample makes the reference freeze
    or jump: it moves as its velocity says, with no more acceleration than the master's own
    reference and a bounded jerk; the command moves by small steps."""
    _, s = run_pair(load_config(None, RIDE_CFG), drop=lambda k: start <= k < start + gap)
    tr = s.trace.columns_dict()
    assert not np.any(tr["safety"] == HOLD_I)
    assert np.any(tr["link_gap_ms"] >= gap)  # the gap happened
    window = slice(start - 5, start + gap + 400)
    ride, clean = _steps(tr, window), _steps(clean_ride, window)
    assert ride["step"] < 1e-4  # a freeze-and-jump steps by ẋ·gap (5-100 mm here)
    assert ride["acc"] < 1.5 * _steps(clean_ride, slice(500, None))["acc"]
    assert ride["jerk"] < max(2000.0, 2 * clean["jerk"])
    assert ride["dU"] < 5.0
    # and right at the first fresh sample
    arrival = slice(start + gap - 2, start + gap + 3)
    at = _steps(tr, arrival)
    assert at["step"] < 1e-5 and at["acc"] < 15.0


@pytest.mark.parametrize(("watchdog_s", "extra_ms"), [(0.05, 400), (0.1, 1), (0.1, 40), (0.2, 1)])
def test_a_gap_past_the_watchdog_always_holds_within_one_tick(
    watchdog_s: float, extra_ms: int
) -> None:
    cfg = load_config(None, ["run.duration_s=2.2", f"safety.watchdog_s={watchdog_s}"])
    n = round(watchdog_s / DT)
    gap = range(1500, 1500 + n + extra_ms)
    _, s = run_pair(cfg, drop=lambda k: k in gap)
    state = s.trace.columns_dict()["safety"]
    assert not np.any(state[: gap.start + n] == HOLD_I)
    assert state[gap.start + n] == HOLD_I  # the tick after the watchdog expired
    assert s.supervisor.transitions[-2].reason in ("watchdog", "resume")


@pytest.mark.parametrize(("start", "length"), [(1200, 500), (1800, 500), (2500, 300), (3100, 500)])
def test_after_a_link_hold_run_resumes_within_300_ms_with_the_patient_pushing(
    start: int, length: int
) -> None:
    """The patient pushes the arm against the soft hold spring: it is still moving when the
    link comes back, and the slave resumes anyway, within 300 ms, gliding from the arm's
    position and velocity: no step in the reference, the command or the force."""
    cfg = load_config(None, ["run.duration_s=4"])
    outage = range(start, start + length)
    _, s = run_pair(cfg, drop=lambda k: k in outage)
    tr = s.trace.columns_dict()
    state = tr["safety"]
    hold = int(np.argmax(state == HOLD_I))
    assert hold == outage.start + WATCHDOG_TICKS
    resumed = hold + int(np.argmax(state[hold:] == RUN_I))
    assert outage.stop <= resumed <= outage.stop + 300
    speed = np.hypot(tr["dxs_x_mps"], tr["dxs_y_mps"])
    assert speed[resumed] > 4 * cfg.safety.resume_speed_mps  # the patient moves the arm
    for ax in "xy":
        assert abs(tr[f"xref_{ax}_m"][resumed] - tr[f"xs_{ax}_m"][resumed]) < 1e-3
        assert abs(tr[f"dxref_{ax}_mps"][resumed] - tr[f"dxs_{ax}_mps"][resumed]) < 1e-3
    around = slice(resumed - 3, resumed + 300)
    for col, most in (("U_x_N", 1.0), ("U_y_N", 1.0), ("fe_x_N", 0.2), ("fe_y_N", 0.2)):
        assert np.max(np.abs(np.diff(tr[col][around]))) < most, col
    force = np.hypot(tr["fe_x_N"], tr["fe_y_N"])
    assert force.max() <= cfg.safety.force_limit_N
    assert not np.any(state[resumed:] == HOLD_I)  # and it stays in the exercise


def test_without_gaps_the_ride_through_changes_nothing() -> None:
    """A sample every tick: the reference is each sample as it is, bit for bit the same as
    with the supervisor (and its ride-through) off."""
    on = run_pair(load_config(None, ["run.duration_s=2"]))[1].trace.array()
    off = run_pair(load_config(None, ["run.duration_s=2", "safety.enabled=false"]))[1]
    assert on.tobytes() == off.trace.array().tobytes()


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bursty_loss_leaves_H_hat_within_5_percent(seed: int) -> None:
    """5 % of the master's samples lost in bursts (Gilbert-Elliott, mean burst 20 ms): no
    hold, and Ĥ ends within 5 % of H. (A reference that freezes and jumps ends 2-9 % off,
    or far off after holds.)"""
    from telerehab.engine import run_inproc

    cfg = load_config(None, ["network.m2s=loss gemodel 0.263% 5%", f"run.seed={seed}"])
    run = run_inproc(cfg)
    tr = run.slave.trace.columns_dict()
    m2s = run.network_metrics()["m2s"]
    assert 0.03 < m2s["dropped"] / m2s["sent"] < 0.07
    assert np.nanmax(tr["link_gap_ms"]) >= 30  # bursts, not single losses
    assert not np.any(tr["safety"] == HOLD_I)
    H, H_true = run.slave.impedance.H_hat, cfg.slave.H_true_kg
    for h, true in zip(H, H_true, strict=True):
        assert abs(h - true) < 0.05 * true


def test_the_master_drops_feedback_older_than_the_age_limit_and_reports_it_lost() -> None:
    # a link that delivers every slave sample 1.5 s after it was sent (a rate-limited s2m
    # queue): none is applied, all are counted too_old, and the feedback is lost
    cfg = load_config(None, ["run.duration_s=0.5"])
    traj = load_trajectory(cfg)
    m, s = MasterCore(cfg, traj), SlaveCore(cfg, traj)
    late_ns = 1_500_000_000
    for k in range(cfg.run.n_ticks):
        now = k * cfg.run.dt_ns
        s.receive(m.outgoing(now + late_ns), now + late_ns)
        m.receive(s.outgoing(now), now + late_ns)
        m.step()
        s.step()
    assert m.inbox.accepted == 0 and m.inbox.drops["too_old"] == cfg.run.n_ticks
    assert m.feedback_lost and m.feedback_lost_ticks > 0
