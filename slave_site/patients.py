"""Patient models: the contact force f_e [N] the patient's arm puts on the slave end effector.

Every model is a pure function of time and the end-effector state, so the slave's RK4 can
evaluate it inside each stage. All include the SPEC's passive spring-damper about the rest
point x_p0; the others add what a therapist meets in practice:

- `spastic`: a velocity-dependent stretch reflex — extra resistance against the motion that
  sets in above a speed threshold and grows with speed (the clinical signature of spasticity);
- `resisting`: the patient actively pushes back towards rest over the outer part of the range
  (beyond `resist_from_m` of displacement, ramping up to `resist_force_N`);
- `fatigue`: the same active resistance, fading with time constant `fatigue_tau_s`;
- `none`: no contact at all (f_e = 0), for the disturbance-free checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from common.config import PatientConfig


class Patient(Protocol):
    """A contact-force model."""

    def force(self, t: float, x: float, y: float, dx: float, dy: float) -> tuple[float, float]:
        """f_e [N] at time t [s] for end-effector position [m] and velocity [m/s]."""
        ...


@dataclass(frozen=True, slots=True)
class NoContact:
    """The slave moves in free space."""

    def force(self, t: float, x: float, y: float, dx: float, dy: float) -> tuple[float, float]:
        return 0.0, 0.0


@dataclass(frozen=True, slots=True)
class SpringDamper:
    """f_e = -K_e (x - x_p0) - B_e ẋ: the passive arm of SPEC §4."""

    rest_x_m: float
    rest_y_m: float
    K_e: float
    B_e: float

    def force(self, t: float, x: float, y: float, dx: float, dy: float) -> tuple[float, float]:
        return (
            -self.K_e * (x - self.rest_x_m) - self.B_e * dx,
            -self.K_e * (y - self.rest_y_m) - self.B_e * dy,
        )


@dataclass(frozen=True, slots=True)
class Spastic:
    """Spring-damper plus a stretch reflex: -gain·(|ẋ| - threshold)₊ along -ẋ/|ẋ|."""

    passive: SpringDamper
    gain_Ns_per_m: float
    threshold_mps: float

    def force(self, t: float, x: float, y: float, dx: float, dy: float) -> tuple[float, float]:
        fx, fy = self.passive.force(t, x, y, dx, dy)
        speed = math.hypot(dx, dy)
        excess = speed - self.threshold_mps
        if excess <= 0.0:
            return fx, fy
        k = self.gain_Ns_per_m * excess / speed
        return fx - k * dx, fy - k * dy


def _ramp(u: float) -> float:
    """Smoothstep 0 → 1 on u ∈ [0, 1]: continuous with a continuous slope, kind to RK4."""
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


@dataclass(frozen=True, slots=True)
class Resisting:
    """Spring-damper plus an active push back towards rest beyond part of the range.

    With `fatigue_tau_s` set, the active force fades as exp(-t / tau).
    """

    passive: SpringDamper
    force_N: float
    from_m: float
    ramp_m: float
    fatigue_tau_s: float | None = None

    def force(self, t: float, x: float, y: float, dx: float, dy: float) -> tuple[float, float]:
        fx, fy = self.passive.force(t, x, y, dx, dy)
        ox, oy = x - self.passive.rest_x_m, y - self.passive.rest_y_m
        dist = math.hypot(ox, oy)
        if dist <= self.from_m:
            return fx, fy
        active = self.force_N * _ramp((dist - self.from_m) / self.ramp_m)
        if self.fatigue_tau_s is not None:
            active *= math.exp(-t / self.fatigue_tau_s)
        return fx - active * ox / dist, fy - active * oy / dist


def make_patient(cfg: PatientConfig, rest_m: tuple[float, float]) -> Patient:
    """The patient a config names, resting at `rest_m` unless the config sets its own rest."""
    rx, ry = cfg.rest_m if cfg.rest_m is not None else rest_m
    passive = SpringDamper(rx, ry, cfg.K_e_N_per_m, cfg.B_e_Ns_per_m)
    if cfg.kind == "none":
        return NoContact()
    if cfg.kind == "spring_damper":
        return passive
    if cfg.kind == "spastic":
        return Spastic(passive, cfg.spastic_gain_Ns_per_m, cfg.spastic_threshold_mps)
    if cfg.kind == "resisting":
        return Resisting(passive, cfg.resist_force_N, cfg.resist_from_m, cfg.resist_ramp_m)
    return Resisting(
        passive, cfg.resist_force_N, cfg.resist_from_m, cfg.resist_ramp_m, cfg.fatigue_tau_s
    )
