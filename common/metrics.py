"""The results contract (SPEC §7): metrics.json computed from the two sites' traces."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.config import Config, config_to_dict

Columns = dict[str, np.ndarray]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else math.nan


def _maxabs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else math.nan


def _spread(x: np.ndarray) -> dict[str, float] | None:
    """p50, p99 and max of the finite values (None when there are none)."""
    x = x[np.isfinite(x)]
    if not x.size:
        return None
    p50, p99 = np.percentile(x, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(x.max())}


def _pair(f, a: np.ndarray, b: np.ndarray) -> list[float]:
    return [f(a), f(b)]


def percentiles_ms(samples: Any) -> dict[str, float | None]:
    """p50 and p99 (and mean, max) of latency samples in ms; None when there are none."""
    arr = np.asarray(samples, dtype=np.float64)
    spread = _spread(arr)
    if spread is None:
        return {"p50": None, "p99": None, "mean": None, "max": None}
    return {**spread, "mean": float(arr.mean())}


def master_metrics(m: Columns, duration_s: float) -> dict[str, Any]:
    """Tracking, torque and RBF figures of the master trace."""
    t = m["t_s"]
    e1, e2 = m["q1_rad"] - m["qd1_rad"], m["q2_rad"] - m["qd2_rad"]
    de1, de2 = m["dq1_radps"] - m["dqd1_radps"], m["dq2_radps"] - m["dqd2_radps"]
    tail = t >= duration_s / 2.0
    after5 = t >= 5.0
    after1 = t >= 1.0
    has5 = bool(after5.any())
    return {
        "tracking_rms_rad": _pair(_rms, e1, e2),
        "tracking_rms_tail_rad": _pair(_rms, e1[tail], e2[tail]),
        "max_abs_error_after_5s_rad": _pair(_maxabs, e1[after5], e2[after5]) if has5 else None,
        "speed_error_rms_tail_radps": _pair(_rms, de1[tail], de2[tail]),
        "peak_torque_Nm": _pair(_maxabs, m["tau1_Nm"], m["tau2_Nm"]),
        "peak_torque_after_1s_Nm": (
            _pair(_maxabs, m["tau1_Nm"][after1], m["tau2_Nm"][after1]) if after1.any() else None
        ),
        "rbf_estimate_rms_error_tail_Nm": _pair(
            _rms,
            (m["What_sigma1_Nm"] - m["Delta1_Nm"] - m["d1_Nm"])[tail],
            (m["What_sigma2_Nm"] - m["Delta2_Nm"] - m["d2_Nm"])[tail],
        ),
        "W_norm_final": float(m["W_norm"][-1]) if t.size else None,
        "finite": bool(np.all(np.isfinite(m["q1_rad"])) and np.all(np.isfinite(m["q2_rad"]))),
    }


def slave_metrics(s: Columns, m: Columns, H_true: tuple[float, float]) -> dict[str, Any]:
    """Impedance, estimate and contact-force figures; master-slave error against the master's
    own trace at the same tick (so delay shows up as lag)."""
    t = s["t_s"]
    n = min(len(t), len(m["t_s"]))
    at10 = int(np.searchsorted(t, 10.0)) if t.size and t[-1] >= 10.0 else None
    H_hat = [s["Hhat_x_kg"], s["Hhat_y_kg"]]
    fe_norm = np.hypot(s["fe_x_N"], s["fe_y_N"])
    return {
        "H_hat_final": [float(h[-1]) for h in H_hat] if t.size else None,
        "H_true": list(H_true),
        "H_hat_rel_error_at_10s": (
            [abs(float(h[at10]) - ht) / ht for h, ht in zip(H_hat, H_true, strict=True)]
            if at10 is not None
            else None
        ),
        "peak_contact_force_N": _pair(_maxabs, s["fe_x_N"], s["fe_y_N"]),
        "peak_contact_force_norm_N": _maxabs(fe_norm),
        "master_slave_rms_m": _pair(
            _rms, s["xs_x_m"][:n] - m["x_m"][:n], s["xs_y_m"][:n] - m["y_m"][:n]
        ),
        "impedance_tracking_rms_m": _pair(
            _rms, s["xs_x_m"] - s["xref_x_m"], s["xs_y_m"] - s["xref_y_m"]
        ),
        # how old the master's state the slave follows is (its time minus the sample's): the
        # delay a researcher set, as the slave met it (ticks before the first sample: none)
        "master_age_ms": _spread(s["master_age_ms"]),
        "finite": bool(np.all(np.isfinite(s["xs_x_m"])) and np.all(np.isfinite(s["xs_y_m"]))),
        "safety": safety_metrics(s),
        **joint_metrics(s),
    }


def joint_metrics(s: Columns) -> dict[str, Any]:
    """The joint-space slave's own tracking of q_r = IK(x_m) and its torques (slave.mode =
    "joint" only: a task-space slave's trace has no joint reference, and no keys here)."""
    if "qr1_rad" not in s or not s["t_s"].size or not np.isfinite(s["qr1_rad"][0]):
        return {}
    t = s["t_s"]
    e1, e2 = s["qs1_rad"] - s["qr1_rad"], s["qs2_rad"] - s["qr2_rad"]
    tail, after5, after1 = t >= t[-1] / 2.0, t >= 5.0, t >= 1.0
    return {
        "mode": "joint",
        "joint_tracking_rms_rad": _pair(_rms, e1, e2),
        "joint_tracking_rms_tail_rad": _pair(_rms, e1[tail], e2[tail]),
        "joint_max_abs_error_after_5s_rad": (
            _pair(_maxabs, e1[after5], e2[after5]) if after5.any() else None
        ),
        "joint_peak_torque_Nm": _pair(_maxabs, s["taus1_Nm"], s["taus2_Nm"]),
        "joint_peak_torque_after_1s_Nm": (
            _pair(_maxabs, s["taus1_Nm"][after1], s["taus2_Nm"][after1]) if after1.any() else None
        ),
        # the smallest elbow angle on the arm's own branch (the sign it started with): > 0
        # means the elbow never reached the singularity q2 = 0 nor flipped
        "joint_elbow_margin_rad": float(np.min(np.copysign(1.0, s["qs2_rad"][0]) * s["qs2_rad"])),
    }


# a run counts as unstable from the first tick where the contact force passes this, a state
# goes non-finite, or the slave leaves any place an arm of this size can reach
UNSTABLE_FORCE_N = 100.0
UNSTABLE_REACH_M = 3.0


def channel_energy(m: Columns, s: Columns, dt: float) -> np.ndarray:
    """E(t) = ∫ (-f_r·ẋ_M + f_e·ẋ_cmd) dt [J], the energy the network link holds, per tick."""
    n = min(len(m["t_s"]), len(s["t_s"]))
    power = (
        -(m["fr_x_N"][:n] * m["dx_mps"][:n] + m["fr_y_N"][:n] * m["dy_mps"][:n])
        + s["fe_x_N"][:n] * s["dxcmd_x_mps"][:n]
        + s["fe_y_N"][:n] * s["dxcmd_y_mps"][:n]
    )
    with np.errstate(all="ignore"):
        return np.cumsum(power) * dt


def coupling_metrics(m: Columns, s: Columns, dt: float, mode: str) -> dict[str, Any]:
    """Energy the network link creates, force-reflection error, and stability.

    The channel is everything between the master port (velocity ẋ_M in, reflected force f_r
    out) and the slave port (commanded velocity ẋ_cmd out, contact force f_e in). The energy
    it holds is E(t) = ∫ (-f_r·ẋ_M + f_e·ẋ_cmd) dt: a passive channel keeps E(t) >= 0, and
    -min E(t) is the energy it injected.
    """
    n = min(len(m["t_s"]), len(s["t_s"]))
    fr_x, fr_y = m["fr_x_N"][:n], m["fr_y_N"][:n]
    fe_x, fe_y = s["fe_x_N"][:n], s["fe_y_N"][:n]
    energy = channel_energy(m, s, dt)
    with np.errstate(all="ignore"):
        force = np.hypot(s["fe_x_N"], s["fe_y_N"])
        reach = np.hypot(s["xs_x_m"], s["xs_y_m"])
        bad = ~np.isfinite(force) | ~np.isfinite(reach) | (force > UNSTABLE_FORCE_N)
        bad |= reach > UNSTABLE_REACH_M
    first_bad = np.flatnonzero(bad)
    finite_energy = energy[np.isfinite(energy)]
    injected = float(max(0.0, -finite_energy.min())) if finite_energy.size else None
    if injected is not None and injected < 1e-9:
        injected = 0.0  # round-off of a passive channel, not energy
    if mode == "off":
        # one-way: nothing is reflected, the link is not a two-port; its "energy" means nothing
        injected = None
    extra: dict[str, Any] = {}
    if mode == "tdpa" and "pc_dissipated_J" in m and "pc_dissipated_J" in s:
        # what the passivity controllers dissipated at each port (running totals at the end)
        extra["tdpa_dissipated_J"] = {
            "master": float(m["pc_dissipated_J"][n - 1]) if n else 0.0,
            "slave": float(s["pc_dissipated_J"][n - 1]) if n else 0.0,
        }
        extra["tdpa_active_fraction"] = {
            "master": float(np.mean(m["pc_alpha_Nspm"][:n] > 0)) if n else 0.0,
            "slave": float(np.mean(s["pc_beta_mpsN"][:n] > 0)) if n else 0.0,
        }
        extra["tdpa_offset_max_m"] = (
            float(np.max(np.hypot(s["pc_offset_x_m"][:n], s["pc_offset_y_m"][:n]))) if n else 0.0
        )
    return {
        **extra,
        "mode": mode,
        "channel_energy_final_J": (
            float(energy[-1]) if n and np.isfinite(energy[-1]) and mode != "off" else None
        ),
        "channel_energy_injected_J": injected,
        "force_tracking_rms_N": ([_rms(fr_x - fe_x), _rms(fr_y - fe_y)] if mode != "off" else None),
        "stable": not bool(first_bad.size),
        "unstable_from_s": float(s["t_s"][first_bad[0]]) if first_bad.size else None,
    }


def safety_metrics(s: Columns) -> dict[str, Any]:
    """Ticks spent in each safety state, the number of state changes within the run, and
    the state of its last tick (from the trace)."""
    from common.protocol import SAFETY_STATES

    state = s["safety"].astype(int) if s["safety"].size else np.zeros(0, dtype=int)
    ticks = {name: int(np.sum(state == i)) for i, name in enumerate(SAFETY_STATES)}
    changes = np.flatnonzero(np.diff(state) != 0) + 1
    hold = SAFETY_STATES.index("HOLD")
    first_hold = np.flatnonzero(state == hold)
    return {
        "ticks": ticks,
        "transitions": int(changes.size),
        "first_hold_s": float(s["t_s"][first_hold[0]]) if first_hold.size else None,
        # the state of the run's last tick (after it the supervisor goes STOPPED, always: that
        # "end of run" event is in the site's events, not in the trace)
        "last_tick_state": SAFETY_STATES[state[-1]] if state.size else None,
    }


def link_metrics(
    sent: int,
    receiver: dict[str, Any],
    latency_ms: dict[str, float | None],
    channel: dict[str, Any] | None,
) -> dict[str, Any]:
    """One direction of the link: sent by the sender, delivered to (and rejected by) the
    receiver, dropped and duplicated by the channel, latency (a `percentiles_ms` summary)
    at the receiver."""
    out: dict[str, Any] = {
        "sent": sent,
        "delivered": receiver["arrived"],
        "accepted": receiver["accepted"],
        # everything sent that the receiver never saw: netem losses, samples still in
        # flight at the end, and (realtime) what arrived after the receiver had stopped
        "not_received": sent - receiver["arrived"],
        "dropped": None,
        "latency_ms": latency_ms,
        "rejected": receiver["rejected"],
    }
    if channel is not None:
        out["dropped"] = channel.get("dropped")
        for key in ("duplicated", "reordered", "corrupted", "in_flight"):
            if key in channel:
                out[key] = channel[key]
    else:
        out["dropped"] = max(0, sent - receiver["arrived"])
    return out


def compute_metrics(
    cfg: Config,
    master: Columns,
    slave: Columns,
    network: dict[str, Any],
    timing: dict[str, Any],
    run_info: dict[str, Any] | None = None,
    safety_events: list[dict[str, Any]] | None = None,
    feedback: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The whole metrics.json document."""
    slave_part = slave_metrics(slave, master, cfg.slave.H_true_kg)
    slave_part["safety"]["force_limit_N"] = cfg.safety.force_limit_N
    slave_part["safety"]["events"] = safety_events if safety_events is not None else []
    return {
        "schema": "telerehab.metrics/1",
        "run": run_info or {},
        "master": {**master_metrics(master, cfg.run.duration_s), "feedback": feedback},
        "slave": slave_part,
        "coupling": coupling_metrics(master, slave, cfg.run.dt_s, cfg.bilateral.mode),
        "network": network,
        "timing": timing,
        "config": config_to_dict(cfg),
    }


def json_safe(value: Any) -> Any:
    """Plain data with NaN and inf as None (JSON has neither)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


def _joint_checks(s: dict[str, Any], fmt: Any) -> list[tuple[str, str, bool | None]]:
    """The joint-space slave's own checks: the master's SPEC §5 magnitudes, for its tracking
    of q_r = IK(x_m) (Ĥ is not adapted in joint mode: there is no Ĥ check)."""
    tail = s["joint_tracking_rms_tail_rad"]
    after5 = s["joint_max_abs_error_after_5s_rad"]
    later = s["joint_peak_torque_after_1s_Nm"]
    return [
        (
            "joint slave: tracking RMS of IK(x_m), t >= T/2 < 1e-3 rad",
            fmt(tail),
            max(tail) < 1e-3,
        ),
        (
            "joint slave: max |q_s - q_r| after 5 s < 1e-2 rad",
            fmt(after5) if after5 else "n/a (run < 5 s)",
            None if after5 is None else max(after5) < 1e-2,
        ),
        (
            "joint slave: torque after 1 s below about 150 N·m",
            fmt(later, ".0f") if later else "n/a (run < 1 s)",
            None if later is None else max(later) < 150,
        ),
        (
            "joint slave: elbow stays on its branch, off the singularity",
            f"min |q2| = {s['joint_elbow_margin_rad']:.3f} rad",
            s["joint_elbow_margin_rad"] > 0.0,
        ),
    ]


def spec_checks(metrics: dict[str, Any]) -> list[tuple[str, str, bool | None]]:
    """The SPEC §5 magnitudes as (what, measured, passed) rows, for the reproduce summary;
    passed is None where the run is too short to tell."""
    rows: list[tuple[str, str, bool | None]] = []
    m, s = metrics["master"], metrics["slave"]

    def fmt(values: list[float] | None, spec: str = ".2e") -> str:
        return "n/a" if values is None else ", ".join(format(v, spec) for v in values)

    tail = m["tracking_rms_tail_rad"]
    rows.append(("tracking RMS, t >= T/2, per joint < 1e-3 rad", fmt(tail), max(tail) < 1e-3))
    after5 = m["max_abs_error_after_5s_rad"]
    rows.append(
        (
            "max |e| after 5 s < 1e-2 rad",
            fmt(after5) if after5 else "n/a (run < 5 s)",
            None if after5 is None else max(after5) < 1e-2,
        )
    )
    peak = m["peak_torque_Nm"]
    rows.append(
        ("initial torque spike: a few hundred N·m", fmt(peak, ".0f"), 100 <= max(peak) <= 1000)
    )
    later = m["peak_torque_after_1s_Nm"]
    rows.append(
        (
            "torque after 1 s below about 100 N·m",
            fmt(later, ".0f") if later else "n/a (run < 1 s)",
            None if later is None else max(later) < 120,
        )
    )
    if s.get("mode") == "joint":
        rows += _joint_checks(s, fmt)
    else:
        err10 = s["H_hat_rel_error_at_10s"]
        rows.append(
            (
                "Ĥ within 5 % of H at t = 10 s",
                fmt([100 * e for e in err10], ".2f") + " %" if err10 else "n/a (run < 10 s)",
                None if err10 is None else max(err10) < 0.05,
            )
        )
    force = s["peak_contact_force_N"]
    rows.append(("peak contact force: a few tens of N", fmt(force, ".1f"), 5 <= max(force) <= 100))
    ablation = metrics.get("ablation", {}).get("rbf_off")
    if ablation is not None:
        ratio = ablation["tail_rms_ratio"]
        rows.append(
            (
                "RBF off: steady error an order of magnitude larger (>= 5x)",
                fmt(ratio, ".1f") + " x",
                min(ratio) >= 5,
            )
        )
    return rows
