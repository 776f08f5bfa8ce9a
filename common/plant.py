"""The 2-link planar arm of SPEC §2: dynamics with Δ and d, kinematics, and an RK4 step.

Scalar float code on purpose: the arm is 2x2, and plain Python arithmetic on floats is
several times faster than numpy for matrices this small (numpy's per-call overhead dominates).
Every function is pure: the same arguments give the same result, with no clock or I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from common.config import ArmConfig, DisturbanceConfig

State = tuple[float, float, float, float]  # (q1 [rad], q2 [rad], dq1 [rad/s], dq2 [rad/s])


def sgn(x: float) -> float:
    """Sign with sgn(0) = 0, as in the paper's d = 30·sgn(·)."""
    return float((x > 0.0) - (x < 0.0))


@dataclass(frozen=True, slots=True)
class Arm:
    """Parameters of the arm and its lumped uncertainty; the methods are its pure dynamics."""

    m1_kg: float
    m2_kg: float
    r1_m: float
    r2_m: float
    g0_mps2: float
    # Δ = viscous · q̇ [N·m·s/rad]
    viscous: float
    # d = coulomb · sgn(q̇) (or sgn(q), the paper's literal form) [N·m]
    coulomb: float
    coulomb_of_position: bool
    # constants of M, C and G, derived once from the fields above (see __post_init__)
    _b: float = field(init=False, repr=False, compare=False)  # m2 r1 r2 [kg·m²]
    _m22: float = field(init=False, repr=False, compare=False)  # m2 r2² [kg·m²]
    _m11c: float = field(init=False, repr=False, compare=False)  # (m1+m2) r1² + m2 r2² [kg·m²]
    _g1c: float = field(init=False, repr=False, compare=False)  # g0 (m1+m2) r1 [N·m]
    _g2c: float = field(init=False, repr=False, compare=False)  # g0 m2 r2 [N·m]

    def __post_init__(self) -> None:
        # Products grouped as the formulas are written (left to right), so using them gives
        # bit-for-bit the values the formulas give.
        m1, m2, r1, r2, g0 = self.m1_kg, self.m2_kg, self.r1_m, self.r2_m, self.g0_mps2
        m22 = m2 * r2 * r2
        for name, value in (
            ("_b", m2 * r1 * r2),
            ("_m22", m22),
            ("_m11c", (m1 + m2) * r1 * r1 + m22),
            ("_g1c", g0 * (m1 + m2) * r1),
            ("_g2c", g0 * m2 * r2),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, arm: ArmConfig, disturbance: DisturbanceConfig | None = None) -> Arm:
        """The arm of `arm`, with the uncertainty of `disturbance` (none when omitted)."""
        dist = disturbance or DisturbanceConfig(viscous_Nms_per_rad=0.0, coulomb_Nm=0.0)
        return cls(
            m1_kg=arm.m1_kg,
            m2_kg=arm.m2_kg,
            r1_m=arm.r1_m,
            r2_m=arm.r2_m,
            g0_mps2=arm.g0_mps2,
            viscous=dist.viscous_Nms_per_rad,
            coulomb=dist.coulomb_Nm,
            coulomb_of_position=dist.coulomb_sign_of == "position",
        )

    # -- dynamics (eq. 1 with the SPEC's corrections) --------------------------------------

    def dynamics(
        self, q1: float, q2: float, dq1: float, dq2: float
    ) -> tuple[float, float, float, float, float, float, float, float, float]:
        """M11, M12 (= M21), M22 [kg·m²], C11, C12, C21, C22 [kg·m²/s] and G1, G2 [N·m]
        in one call, for the controller (each trigonometric function evaluated once)."""
        b, m22 = self._b, self._m22
        bc = b * math.cos(q2)
        h = b * math.sin(q2)
        g2 = self._g2c * math.cos(q1 + q2)
        return (
            self._m11c + 2.0 * bc,
            m22 + bc,
            m22,
            -h * dq2,
            -h * (dq1 + dq2),
            h * dq1,
            0.0,
            self._g1c * math.cos(q1) + g2,
            g2,
        )

    def mass(self, q2: float) -> tuple[float, float, float]:
        """M11, M12 (= M21), M22 [kg·m²]."""
        return self.dynamics(0.0, q2, 0.0, 0.0)[:3]

    def coriolis(self, q2: float, dq1: float, dq2: float) -> tuple[float, float, float, float]:
        """C11, C12, C21, C22 [kg·m²/s]; this C makes Ṁ - 2C skew-symmetric."""
        return self.dynamics(0.0, q2, dq1, dq2)[3:7]

    def gravity(self, q1: float, q2: float) -> tuple[float, float]:
        """G [N·m]."""
        return self.dynamics(q1, q2, 0.0, 0.0)[7:]

    def uncertainty(
        self, q1: float, q2: float, dq1: float, dq2: float
    ) -> tuple[float, float, float, float]:
        """Δ1, Δ2 (model uncertainty) and d1, d2 (disturbance) [N·m]; D = Δ + d."""
        if self.coulomb_of_position:
            s1, s2 = sgn(q1), sgn(q2)
        else:
            s1, s2 = sgn(dq1), sgn(dq2)
        return self.viscous * dq1, self.viscous * dq2, self.coulomb * s1, self.coulomb * s2

    def accel(
        self,
        q1: float,
        q2: float,
        dq1: float,
        dq2: float,
        tau1: float,
        tau2: float,
    ) -> tuple[float, float]:
        """q̈ from M q̈ + C q̇ + G + Δ + d = τ, solving the 2x2 system in closed form.

        M, C and G are written out here rather than taken from `dynamics`: this runs four
        times per RK4 step, and the extra call and 9-tuple would add about 15 % to it.
        """
        b = self._b
        bc = b * math.cos(q2)
        h = b * math.sin(q2)
        m22 = self._m22
        m12 = m22 + bc
        m11 = self._m11c + 2.0 * bc
        g2 = self._g2c * math.cos(q1 + q2)
        g1 = self._g1c * math.cos(q1) + g2
        if self.coulomb_of_position:
            s1 = (q1 > 0.0) - (q1 < 0.0)
            s2 = (q2 > 0.0) - (q2 < 0.0)
        else:
            s1 = (dq1 > 0.0) - (dq1 < 0.0)
            s2 = (dq2 > 0.0) - (dq2 < 0.0)
        visc, coul = self.viscous, self.coulomb
        # rhs = τ - C q̇ - G - Δ - d
        rhs1 = tau1 + h * dq2 * dq1 + h * (dq1 + dq2) * dq2 - g1 - visc * dq1 - coul * s1
        rhs2 = tau2 - h * dq1 * dq1 - g2 - visc * dq2 - coul * s2
        det = m11 * m22 - m12 * m12
        return (m22 * rhs1 - m12 * rhs2) / det, (m11 * rhs2 - m12 * rhs1) / det

    def step(self, s: State, tau1: float, tau2: float, dt: float) -> State:
        """One fixed RK4 step of length dt [s] with the torque held constant over it."""
        q1, q2, w1, w2 = s
        accel = self.accel
        a1, b1 = accel(q1, q2, w1, w2, tau1, tau2)
        h = 0.5 * dt
        q1b, q2b, w1b, w2b = q1 + h * w1, q2 + h * w2, w1 + h * a1, w2 + h * b1
        a2, b2 = accel(q1b, q2b, w1b, w2b, tau1, tau2)
        q1c, q2c, w1c, w2c = q1 + h * w1b, q2 + h * w2b, w1 + h * a2, w2 + h * b2
        a3, b3 = accel(q1c, q2c, w1c, w2c, tau1, tau2)
        q1d, q2d, w1d, w2d = q1 + dt * w1c, q2 + dt * w2c, w1 + dt * a3, w2 + dt * b3
        a4, b4 = accel(q1d, q2d, w1d, w2d, tau1, tau2)
        k = dt / 6.0
        return (
            q1 + k * (w1 + 2.0 * w1b + 2.0 * w1c + w1d),
            q2 + k * (w2 + 2.0 * w2b + 2.0 * w2c + w2d),
            w1 + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
            w2 + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
        )

    def energy(self, s: State) -> float:
        """Kinetic plus potential energy [J] (potential zero at q1 = q2 = 0 heights)."""
        q1, q2, w1, w2 = s
        m11, m12, m22 = self.mass(q2)
        kinetic = 0.5 * (m11 * w1 * w1 + 2.0 * m12 * w1 * w2 + m22 * w2 * w2)
        y1 = self.r1_m * math.sin(q1)
        y2 = y1 + self.r2_m * math.sin(q1 + q2)
        return kinetic + self.g0_mps2 * (self.m1_kg * y1 + self.m2_kg * y2)

    # -- kinematics (eq. 3) ----------------------------------------------------------------

    def fk(self, q1: float, q2: float) -> tuple[float, float]:
        """End-effector position x [m]."""
        q12 = q1 + q2
        return (
            self.r1_m * math.cos(q1) + self.r2_m * math.cos(q12),
            self.r1_m * math.sin(q1) + self.r2_m * math.sin(q12),
        )

    def jacobian(self, q1: float, q2: float) -> tuple[float, float, float, float]:
        """J11, J12, J21, J22 of ẋ = J q̇ [m/rad]; det J = r1 r2 sin q2, never inverted here."""
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        r1, r2 = self.r1_m, self.r2_m
        return -r1 * s1 - r2 * s12, -r2 * s12, r1 * c1 + r2 * c12, r2 * c12

    def ee_kinematics(
        self, q1: float, q2: float, dq1: float, dq2: float, ddq1: float, ddq2: float
    ) -> tuple[float, float, float, float, float, float]:
        """x, ẋ and ẍ = J q̈ + J̇ q̇ of the end effector [m, m/s, m/s²]."""
        r1, r2 = self.r1_m, self.r2_m
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        w12 = dq1 + dq2
        dx = -r1 * s1 * dq1 - r2 * s12 * w12
        dy = r1 * c1 * dq1 + r2 * c12 * w12
        a12 = ddq1 + ddq2
        ddx = -r1 * (s1 * ddq1 + c1 * dq1 * dq1) - r2 * (s12 * a12 + c12 * w12 * w12)
        ddy = r1 * (c1 * ddq1 - s1 * dq1 * dq1) + r2 * (c12 * a12 - s12 * w12 * w12)
        return r1 * c1 + r2 * c12, r1 * s1 + r2 * s12, dx, dy, ddx, ddy

    def ik(self, x: float, y: float, elbow: float = 1.0) -> tuple[float, float]:
        """Closed-form inverse kinematics on one elbow branch (sign of q2 = sign of `elbow`).

        Points out of reach are projected onto the workspace boundary (cos q2 clipped), so
        the fully stretched arm of the paper's trajectory (q2 = 0) maps back without NaN.
        """
        r1, r2 = self.r1_m, self.r2_m
        c2 = (x * x + y * y - r1 * r1 - r2 * r2) / (2.0 * r1 * r2)
        c2 = min(1.0, max(-1.0, c2))
        s2 = math.copysign(math.sqrt(1.0 - c2 * c2), elbow)
        q2 = math.atan2(s2, c2)
        q1 = math.atan2(y, x) - math.atan2(r2 * s2, r1 + r2 * c2)
        return q1, q2

    def jacobian_transpose_force(
        self, q1: float, q2: float, fx: float, fy: float
    ) -> tuple[float, float]:
        """Joint torques Jᵀ f [N·m] of an end-effector force f [N]."""
        j11, j12, j21, j22 = self.jacobian(q1, q2)
        return j11 * fx + j21 * fy, j12 * fx + j22 * fy
