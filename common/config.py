"""Run configuration: TOML sections mapped onto frozen dataclasses whose defaults are the SPEC's.

Pure: text and plain data in, a validated `Config` out. Files are read by the shell
(`telerehab_runtime.files.load_config`), which hands in a `read_file` for what a config names
(a netem `trace FILE`).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
import os
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, Literal, get_args, get_origin, get_type_hints

from common.errors import ConfigError
from common.netem_spec import NetemSpec, parse_netem

Pair = tuple[float, float]
# resolves a file a config names (a netem `trace FILE`) to its text; given by the shell
ReadFile = Callable[[str], str]


def _positive(section: str, name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{section}.{name} must be a finite number > 0, got {value!r}")


def _non_negative(section: str, name: str, value: float) -> None:
    if not (value >= 0 and math.isfinite(value)):
        raise ConfigError(f"{section}.{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class RunConfig:
    """How long and how finely a run is simulated."""

    # simulated duration [s]
    duration_s: float = 20.0
    # control period and integration step of both sites [s]; the controllers run at 1/dt_s
    dt_s: float = 0.001
    # seed of every random choice in a run (channel impairments)
    seed: int = 0

    def __post_init__(self) -> None:
        _positive("run", "duration_s", self.duration_s)
        _positive("run", "dt_s", self.dt_s)
        if self.dt_s > 0.05:
            raise ConfigError(f"run.dt_s must be at most 0.05 s, got {self.dt_s!r}")
        if self.duration_s < self.dt_s:
            raise ConfigError(
                f"run.duration_s must be at least one tick (dt_s = {self.dt_s}), "
                f"got {self.duration_s!r}"
            )
        if self.seed < 0:
            raise ConfigError(f"run.seed must be >= 0, got {self.seed!r}")

    @property
    def n_ticks(self) -> int:
        """Number of control ticks in the run."""
        return round(self.duration_s / self.dt_s)

    @property
    def dt_ns(self) -> int:
        """The tick in integer nanoseconds, the unit of every channel and lockstep time."""
        return round(self.dt_s * 1e9)


@dataclass(frozen=True, slots=True, kw_only=True)
class ArmConfig:
    """The 2-link planar arm with point masses at the link ends (SPEC §2); both sites use it."""

    # mass at the end of the upper-arm link [kg]
    m1_kg: float = 1.5
    # mass at the end of the forearm link [kg]
    m2_kg: float = 1.5
    # upper-arm link length [m]
    r1_m: float = 1.0
    # forearm link length [m]
    r2_m: float = 0.8
    # gravity [m/s^2]; 1.0 reproduces the paper's literal torque scale
    g0_mps2: float = 9.81
    # initial joint angles [rad]
    q0_rad: Pair = (0.0, 0.0)
    # initial joint velocities [rad/s]
    dq0_radps: Pair = (0.0, 0.0)
    # start on the trajectory (q0, dq0 = q_d(0), dq_d(0)) instead of q0_rad / dq0_radps
    start_on_trajectory: bool = False
    # elbow branch of the closed-form inverse kinematics: +1 gives q2 >= 0, -1 gives q2 <= 0
    elbow: int = 1

    def __post_init__(self) -> None:
        for name in ("m1_kg", "m2_kg", "r1_m", "r2_m"):
            _positive("arm", name, getattr(self, name))
        _non_negative("arm", "g0_mps2", self.g0_mps2)
        if self.elbow not in (1, -1):
            raise ConfigError(f"arm.elbow must be 1 or -1, got {self.elbow!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class DisturbanceConfig:
    """Model uncertainty Δ = viscous·q̇ and disturbance d = coulomb·sgn(·) per joint (SPEC §2)."""

    # Δ = viscous_Nms_per_rad · q̇ [N·m·s/rad]
    viscous_Nms_per_rad: float = 10.0
    # d = coulomb_Nm · sgn(...) [N·m]
    coulomb_Nm: float = 30.0
    # what the sign is taken of: "velocity" (SPEC default, friction) or "position" (paper literal)
    coulomb_sign_of: Literal["velocity", "position"] = "velocity"

    def __post_init__(self) -> None:
        _non_negative("disturbance", "viscous_Nms_per_rad", self.viscous_Nms_per_rad)
        _non_negative("disturbance", "coulomb_Nm", self.coulomb_Nm)


@dataclass(frozen=True, slots=True, kw_only=True)
class TrajectoryConfig:
    """The therapist's training trajectory q_d(t) (SPEC §3)."""

    # "sinusoid" (joint space), "min_jerk" (task-space reach, back and forth) or "csv" (samples)
    kind: Literal["sinusoid", "min_jerk", "csv"] = "sinusoid"
    # sinusoid: q_d = offset + amplitude · sin(frequency · t + phase), per joint [rad]
    amplitude_rad: Pair = (1.0, 1.0)
    # sinusoid angular frequency per joint [rad/s]
    frequency_radps: Pair = (1.0, 1.0)
    # sinusoid phase per joint [rad]
    phase_rad: Pair = (0.0, 0.0)
    # sinusoid offset per joint [rad]
    offset_rad: Pair = (0.0, 0.0)
    # min_jerk: start and goal of the reach in task space [m]
    start_m: Pair = (1.2, 0.4)
    # min_jerk goal [m]
    goal_m: Pair = (0.6, 1.1)
    # min_jerk: time of one reach [s]
    move_s: float = 2.0
    # min_jerk: rest at each end before the next reach [s]
    dwell_s: float = 0.5
    # csv: file with columns t_s, q1_rad, q2_rad (relative paths resolve against the config file)
    csv_path: str = ""

    def __post_init__(self) -> None:
        for name in ("frequency_radps",):
            for v in getattr(self, name):
                _non_negative("trajectory", name, v)
        _positive("trajectory", "move_s", self.move_s)
        _non_negative("trajectory", "dwell_s", self.dwell_s)
        if self.kind == "csv" and not self.csv_path:
            raise ConfigError("trajectory.csv_path must name a file when trajectory.kind = 'csv'")


@dataclass(frozen=True, slots=True, kw_only=True)
class MasterConfig:
    """HJI (L2-gain) controller with an online RBF network (SPEC §3, paper eq. 7-14)."""

    # L2-gain bound γ of the HJI design (eq. 14)
    gamma: float = 0.05
    # error filter α in x2 = ė + α e (eq. 10) [1/s]
    alpha: float = 20.0
    # RBF adaptation gain η (eq. 13)
    eta: float = 1500.0
    # RBF centres: node j sits at c_j·[1, 1, 1, 1] in ξ = [e1, e2, ė1, ė2]
    rbf_centres: tuple[float, ...] = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)
    # RBF width b in σ_j = exp(-|ξ - c_j|² / (2 b²))
    rbf_width: float = 10.0
    # switch the RBF term Ŵσ off (ablation: the steady error grows by an order of magnitude)
    rbf_enabled: bool = True
    # how the end-effector acceleration sent to the slave is formed: "differenced" (from the
    # velocity of the last two ticks) or "desired" (J q̈_d + J̇ q̇); never the sampled q̈,
    # which chatters with the sgn friction
    xddot_source: Literal["differenced", "desired"] = "differenced"

    def __post_init__(self) -> None:
        for name in ("gamma", "alpha", "rbf_width"):
            _positive("master", name, getattr(self, name))
        _non_negative("master", "eta", self.eta)
        if not self.rbf_centres:
            raise ConfigError("master.rbf_centres must list at least one centre, got ()")


@dataclass(frozen=True, slots=True, kw_only=True)
class SlaveConfig:
    """Adaptive impedance control of the slave end effector, per task-space axis (SPEC §4)."""

    # "task": end-effector dynamics H ẍ = U + f_e per axis; "joint": a full 2-link slave arm
    # tracking IK(x_m) with the master's HJI-RBF law (slave_site/joint.py)
    mode: Literal["task", "joint"] = "task"
    # reference model damping λ1 in δ̈ + λ1 δ̇ + λ2 δ = k_f f_e [1/s]
    lambda1: float = 10.0
    # reference model stiffness λ2 [1/s²]; the paper's literal λ² = 36 is an option
    lambda2: float = 25.0
    # reference model force gain k_f [m/(s²·N)]
    k_f: float = 1.0
    # tracking bandwidth λ in v = ẍ_m - 2λ x̃̇ - λ² x̃ and s = x̃̇ + λ x̃ [1/s]
    lambda_: float = 6.0
    # adaptation gain γ_H of Ĥ̇ = -γ_H v s (its own gain, not the HJI γ)
    gamma_H: float = 5.0
    # true end-effector inertia per axis, unknown to the controller [kg]
    H_true_kg: Pair = (2.0, 2.0)
    # initial inertia estimate Ĥ(0) per axis [kg]
    H_hat0_kg: Pair = (0.0, 0.0)
    # projection bounds of Ĥ [kg]: robust adaptation; wide enough never to bind nominally
    H_hat_bounds_kg: Pair = (0.0, 20.0)
    # joint mode: damping μ0 of the damped least squares that maps ẋ_m, ẍ_m to joint rates [m]
    joint_dls_damping_m: float = 0.1
    # joint mode: |det J| below which the damping sets in (0.08 m²: |q2| < 5.7°) [m²]
    joint_dls_threshold_m2: float = 0.08
    # joint mode: the reference is kept (smoothly) at least this far from the stretched arm,
    # as an elbow angle [rad]: 0.25 rad is 1.4 cm short of full reach for the default arm
    joint_min_elbow_rad: float = 0.25
    # joint mode: how far inside that limit the smooth pull-in starts [m]
    joint_reach_knee_m: float = 0.1

    def __post_init__(self) -> None:
        for name in (
            "lambda1",
            "lambda2",
            "lambda_",
            "joint_dls_damping_m",
            "joint_dls_threshold_m2",
        ):
            _positive("slave", name, getattr(self, name))
        _non_negative("slave", "gamma_H", self.gamma_H)
        for v in self.H_true_kg:
            _positive("slave", "H_true_kg", v)
        lo, hi = self.H_hat_bounds_kg
        if not 0 <= lo < hi:
            raise ConfigError(
                f"slave.H_hat_bounds_kg must be [min, max] with 0 <= min < max, got {[lo, hi]}"
            )
        for v in (*self.H_true_kg, *self.H_hat0_kg):
            if not lo <= v <= hi:
                raise ConfigError(
                    f"slave.H_true_kg and H_hat0_kg must lie within slave.H_hat_bounds_kg "
                    f"{[lo, hi]}, got {v!r}"
                )


@dataclass(frozen=True, slots=True, kw_only=True)
class PatientConfig:
    """The patient's arm as the slave feels it (SPEC §4); every kind includes the spring-damper."""

    # "spring_damper" (passive), "spastic" (resistance grows with speed), "resisting"
    # (pushes back over the outer part of the range), "fatigue" (resistance that fades),
    # "none" (no contact)
    kind: Literal["spring_damper", "spastic", "resisting", "fatigue", "none"] = "spring_damper"
    # passive stiffness K_e about the rest point [N/m]
    K_e_N_per_m: float = 30.0
    # passive damping B_e [N·s/m]
    B_e_Ns_per_m: float = 3.0
    # rest point x_p0 [m]; None means the master's start pose x_M(0)
    rest_m: Pair | None = None
    # spastic: extra damping per m/s of speed above the threshold [N·s/m]
    spastic_gain_Ns_per_m: float = 40.0
    # spastic: speed at which the stretch reflex sets in [m/s]
    spastic_threshold_mps: float = 0.3
    # resisting / fatigue: largest active force the patient pushes back with [N]
    resist_force_N: float = 15.0
    # resisting / fatigue: displacement from rest beyond which the patient resists [m]
    resist_from_m: float = 0.5
    # resisting / fatigue: displacement over which the active force builds up [m]
    resist_ramp_m: float = 0.1
    # fatigue: time constant with which the active force fades [s]
    fatigue_tau_s: float = 8.0

    def __post_init__(self) -> None:
        for name in (
            "K_e_N_per_m",
            "B_e_Ns_per_m",
            "spastic_gain_Ns_per_m",
            "spastic_threshold_mps",
            "resist_force_N",
            "resist_from_m",
        ):
            _non_negative("patient", name, getattr(self, name))
        _positive("patient", "resist_ramp_m", self.resist_ramp_m)
        _positive("patient", "fatigue_tau_s", self.fatigue_tau_s)


@dataclass(frozen=True, slots=True, kw_only=True)
class BilateralConfig:
    """Force reflection to the therapist, and how it crosses the network (SPEC §6)."""

    # "off": the paper's one-way scheme; "direct": the contact force is sent back and
    # applied to the therapist as is; "wave": wave-variable coupling (Niemeyer & Slotine);
    # "tdpa": direct, with time-domain passivity observers and controllers at both ports
    # (Hannaford & Ryu; energy reference for delayed links, Artigas, Ryu et al.)
    mode: Literal["off", "direct", "wave", "tdpa"] = "off"
    # therapist admittance per joint, M q̈_a + B q̇_a + K q_a = Jᵀ f_r, added to q_d
    # stiffness [N·m/rad]
    therapist_K_Nm_per_rad: float = 40.0
    # damping [N·m·s/rad]
    therapist_B_Nms_per_rad: float = 4.0
    # inertia [kg·m²]
    therapist_M_kgm2: float = 0.5
    # scale of the force reflected to the therapist
    reflect_gain: float = 1.0
    # wave impedance b [N·s/m]
    wave_impedance_Ns_per_m: float = 20.0
    # cut-off of the low-pass each side applies to the waves it receives [Hz]
    wave_filter_hz: float = 10.0
    # wave mode: slow correction of the slave's integrated position towards the master's
    # (the position drift of pure velocity waves) [1/s]; 0 switches it off
    drift_gain_per_s: float = 0.0
    # tdpa mode: rate at which the slave's reference offset left by its passivity
    # controller is led back to the master's position (through the controller) [1/s]
    tdpa_drift_gain_per_s: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "therapist_K_Nm_per_rad",
            "therapist_M_kgm2",
            "wave_impedance_Ns_per_m",
            "wave_filter_hz",
        ):
            _positive("bilateral", name, getattr(self, name))
        for name in (
            "therapist_B_Nms_per_rad",
            "reflect_gain",
            "drift_gain_per_s",
            "tdpa_drift_gain_per_s",
        ):
            _non_negative("bilateral", name, getattr(self, name))


@dataclass(frozen=True, slots=True, kw_only=True)
class SafetyConfig:
    """The slave's safety supervisor: force, speed and workspace limits, link watchdog."""

    # largest contact force allowed on the patient [N]; the slave holds before reaching it
    force_limit_N: float = 40.0
    # fraction of the force limit at which the slave enters its protective hold
    force_hold_fraction: float = 0.85
    # the force is judged this far ahead, from its rate of change (time to stop the arm) [s]
    force_lookahead_s: float = 0.03
    # largest end-effector speed [m/s]
    speed_limit_mps: float = 5.0
    # workspace: allowed distance of the end effector from the shoulder [m]
    workspace_m: Pair = (0.15, 1.9)
    # arrival gap after which the link counts as degraded [s]
    degraded_gap_s: float = 0.005
    # link watchdog: arrival gap after which the slave holds [s] (README, "Safety": why 0.1)
    watchdog_s: float = 0.1
    # in a link gap the reference carries on from the newest sample and comes to rest over
    # this time [s] (0.3: 79 % of the speed is left when the watchdog holds at 0.1 s; a
    # stop within the watchdog brakes so hard that Ĥ drifts, README "Safety")
    coast_rest_s: float = 0.3
    # when samples arrive again after a gap, the reference fades back onto them over this
    # time [s]
    catchup_s: float = 0.2
    # how long the link must be fresh (and forces low) before the slave resumes [s]
    resume_after_s: float = 0.05
    # after a hold the link caused, the link counts as back while its arrival gap stays
    # within this (and the watchdog) [s]: a jittery link that RUN rides through need not be
    # perfect to resume (the other holds want it within degraded_gap_s); below
    # resume_after_s, so one stale burst is not enough
    resume_link_gap_s: float = 0.04
    # fraction of the force limit below which the slave may resume
    resume_force_fraction: float = 0.7
    # the arm must have settled in its hold before it resumes [m/s]
    resume_speed_mps: float = 0.05
    # time over which a hold takes over from the impedance law [s]
    hold_blend_s: float = 0.005
    # time over which the hold stops compensating the patient's force [s]
    hold_ramp_s: float = 0.2
    # shortest time over which the reference glides back onto the master's trajectory [s]
    resume_ramp_s: float = 0.5
    # peak speed of that glide: longer distances take longer [m/s] (0.25: at 0.5, glides that
    # begin early in the paper's run add enough speed to trip the force hold, README "Safety")
    resume_glide_speed_mps: float = 0.25
    # stiffness and damping of the compliant hold [N/m, N·s/m]
    hold_stiffness_N_per_m: float = 10.0
    hold_damping_Ns_per_m: float = 20.0
    # samples older than this (receiver clock - send time) are dropped, by the slave and by
    # the master (its feedback) [s]
    max_sample_age_s: float = 1.0
    # supervisor off: the paper's bare law, for comparisons only
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in (
            "force_limit_N",
            "speed_limit_mps",
            "watchdog_s",
            "coast_rest_s",
            "catchup_s",
            "hold_blend_s",
            "hold_ramp_s",
            "resume_ramp_s",
            "resume_glide_speed_mps",
            "max_sample_age_s",
        ):
            _positive("safety", name, getattr(self, name))
        for name in (
            "degraded_gap_s",
            "resume_after_s",
            "resume_link_gap_s",
            "hold_stiffness_N_per_m",
            "hold_damping_Ns_per_m",
            "force_lookahead_s",
            "resume_speed_mps",
        ):
            _non_negative("safety", name, getattr(self, name))
        for name in ("force_hold_fraction", "resume_force_fraction"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ConfigError(f"safety.{name} must be in (0, 1], got {v!r}")
        if self.resume_force_fraction > self.force_hold_fraction:
            raise ConfigError(
                "safety.resume_force_fraction must not exceed safety.force_hold_fraction, got "
                f"{self.resume_force_fraction!r} > {self.force_hold_fraction!r}"
            )
        lo, hi = self.workspace_m
        if not 0 <= lo < hi:
            raise ConfigError(
                f"safety.workspace_m must be [min, max] with 0 <= min < max, got {[lo, hi]}"
            )
        if self.degraded_gap_s > self.watchdog_s:
            raise ConfigError(
                f"safety.degraded_gap_s ({self.degraded_gap_s!r}) must not exceed "
                f"safety.watchdog_s ({self.watchdog_s!r})"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class NetworkConfig:
    """Impairment of each direction, parsed from tc netem's vocabulary (default: a perfect link).

    In TOML and `--set` each direction is text, e.g. "delay 50ms 5ms distribution normal
    loss 2%"; it is parsed once, where the text enters, into the `NetemSpec` that travels.
    """

    # master -> slave
    m2s: NetemSpec = field(default_factory=NetemSpec)
    # slave -> master
    s2m: NetemSpec = field(default_factory=NetemSpec)

    def __post_init__(self) -> None:
        for name in ("m2s", "s2m"):
            value = getattr(self, name)
            if not isinstance(value, NetemSpec):
                raise ConfigError(f"network.{name} must be a NetemSpec, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class Config:
    """The fully resolved configuration of a run: one section per TOML table."""

    run: RunConfig = field(default_factory=RunConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    master: MasterConfig = field(default_factory=MasterConfig)
    slave: SlaveConfig = field(default_factory=SlaveConfig)
    patient: PatientConfig = field(default_factory=PatientConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    bilateral: BilateralConfig = field(default_factory=BilateralConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)


# --- loading -------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}s"
        return f"a list of {len(args)} {_type_name(args[0])}s"
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if tp is type(None):
        return "absent"
    return {float: "number", int: "integer", bool: "boolean", str: "string"}.get(tp, str(tp))


def _coerce(tp: Any, value: Any, key: str, read_file: ReadFile | None = None) -> Any:
    """Check `value` against the annotation `tp`; return it in the dataclass's own form."""
    if tp is NetemSpec:
        if isinstance(value, NetemSpec):
            return value
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected tc netem words (a string), got {value!r}")
        try:
            return parse_netem(value, read_file=read_file)
        except ConfigError as exc:
            raise ConfigError(f"{key}: {exc}") from None
    origin = get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        errors = []
        for arg in get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(arg, value, key)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, key) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
        return tuple(_coerce(a, v, key) for a, v in zip(args, value, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected a boolean (true/false), got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config annotation {tp!r} for {key}")


def _unknown_key(key: str, valid: list[str]) -> ConfigError:
    close = difflib.get_close_matches(key.rsplit(".", 1)[-1], valid, n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ConfigError(f"unknown config key '{key}'{hint}; valid keys here: {', '.join(valid)}")


def _build(cls: type, data: dict[str, Any], prefix: str, read_file: ReadFile | None) -> Any:
    hints = get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in names:
            raise _unknown_key(f"{prefix}{key}", names)
        tp = hints[key]
        full = f"{prefix}{key}"
        if dataclasses.is_dataclass(tp) and tp is not NetemSpec:
            if not isinstance(value, dict):
                raise ConfigError(f"{full}: expected a table of settings, got {value!r}")
            kwargs[key] = _build(tp, value, f"{full}.", read_file)
        else:
            kwargs[key] = _coerce(tp, value, full, read_file)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {exc}") from exc


def parse_value(text: str) -> Any:
    """Parse the value of a `--set key=value` override as TOML; a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_dotted(data: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    if any(not p for p in parts):
        raise ConfigError(f"--set: '{dotted}' is not a dotted key like master.gamma")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set: '{dotted}': '{part}' is a value, not a section")
        node = child
    node[parts[-1]] = value


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Turn ["master.gamma=0.1", ...] into a nested dict to merge over the file's contents."""
    data: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set expects key=value (e.g. master.gamma=0.1), got '{item}'")
        _set_dotted(data, key.strip(), parse_value(value.strip()))
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def config_from_dict(data: dict[str, Any], read_file: ReadFile | None = None) -> Config:
    """Build and validate a Config from nested plain data (as read from TOML); `read_file`
    resolves the files the data names (without it, a netem `trace FILE` is refused)."""
    return _build(Config, data, "", read_file)


def config_from_toml(
    text: str,
    source: str = "<config>",
    overrides: list[str] | tuple[str, ...] = (),
    read_file: ReadFile | None = None,
    base_dir: str | None = None,
) -> Config:
    """A Config from TOML text (empty: the defaults) with `--set` overrides applied; a
    relative `trajectory.csv_path` in the text is taken relative to `base_dir`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file '{source}' is not valid TOML: {exc}") from exc
    traj = data.get("trajectory")
    if base_dir is not None and isinstance(traj, dict):
        csv_path = traj.get("csv_path")
        if isinstance(csv_path, str) and csv_path and not PurePath(csv_path).is_absolute():
            traj["csv_path"] = os.path.normpath(os.path.join(base_dir, csv_path))
    try:
        return config_from_dict(_merge(data, parse_overrides(overrides)), read_file)
    except ConfigError as exc:
        if not text or source == "<config>":
            raise
        # the file's own mistake, or one of the overrides'? Name the file when it is its
        try:
            config_from_dict(copy.deepcopy(data), read_file)
        except ConfigError as own:
            if str(own) == str(exc):
                raise ConfigError(f"config file '{source}': {exc}") from None
        raise


def replace_network(
    cfg: Config, m2s: NetemSpec | None = None, s2m: NetemSpec | None = None
) -> Config:
    """The config with either direction's impairment replaced (None keeps it)."""
    net = cfg.network
    return dataclasses.replace(
        cfg,
        network=dataclasses.replace(
            net, m2s=net.m2s if m2s is None else m2s, s2m=net.s2m if s2m is None else s2m
        ),
    )


# --- dumping -------------------------------------------------------------------------------


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested data of a Config (tuples as lists), for metrics.json and `config show`."""

    def plain(value: Any) -> Any:
        if isinstance(value, NetemSpec):
            return value.to_text()
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value

    return plain(cfg)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def config_to_toml(cfg: Config) -> str:
    """The resolved config as TOML that `load_config` reads back to an equal Config."""
    lines: list[str] = []
    for section, values in config_to_dict(cfg).items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            if value is None:
                lines.append(f"# {key} = (unset)")
            else:
                lines.append(f"{key} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)
