"""The 2-link arm: inertia, skew symmetry, energy, kinematics (SPEC §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import ArmConfig, DisturbanceConfig
from common.plant import Arm

ARM = Arm.from_config(ArmConfig(), DisturbanceConfig())
FREE = Arm.from_config(ArmConfig())  # no Δ, no d
RNG = np.random.default_rng(1234)
STATES = RNG.uniform(-math.pi, math.pi, size=(200, 4)) * [1, 1, 2, 2]


def mass_matrix(arm: Arm, q2: float) -> np.ndarray:
    m11, m12, m22 = arm.mass(q2)
    return np.array([[m11, m12], [m12, m22]])


def coriolis_matrix(arm: Arm, q2: float, dq1: float, dq2: float) -> np.ndarray:
    c11, c12, c21, c22 = arm.coriolis(q2, dq1, dq2)
    return np.array([[c11, c12], [c21, c22]])


def test_mass_matrix_matches_spec_formulas() -> None:
    q2 = 0.7
    m1, m2, r1, r2 = 1.5, 1.5, 1.0, 0.8
    m11 = (m1 + m2) * r1**2 + m2 * r2**2 + 2 * m2 * r1 * r2 * math.cos(q2)
    m12 = m2 * r2**2 + m2 * r1 * r2 * math.cos(q2)
    assert ARM.mass(q2) == pytest.approx((m11, m12, m2 * r2**2), rel=1e-15)


@pytest.mark.parametrize("state", STATES[:50].tolist())
def test_mass_matrix_symmetric_positive_definite(state: list[float]) -> None:
    M = mass_matrix(ARM, state[1])
    assert np.array_equal(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0.1)


def test_mdot_minus_2c_is_skew_symmetric() -> None:
    h = 1e-6
    worst = 0.0
    for _q1, q2, dq1, dq2 in STATES:
        # Ṁ = ∂M/∂q2 · q̇2 by central differences along the motion
        Mdot = (mass_matrix(ARM, q2 + h * dq2) - mass_matrix(ARM, q2 - h * dq2)) / (2 * h)
        N = Mdot - 2 * coriolis_matrix(ARM, q2, dq1, dq2)
        worst = max(worst, float(np.max(np.abs(N + N.T))))
    assert worst < 1e-6


def test_paper_literal_coriolis_is_not_skew_symmetric() -> None:
    """The paper's C21 = m2 r1 r2 sin q2 · q̇2 breaks the property: our check would notice."""
    q2, dq1, dq2 = 0.9, 1.3, -0.4
    h = 1e-6
    Mdot = (mass_matrix(ARM, q2 + h * dq2) - mass_matrix(ARM, q2 - h * dq2)) / (2 * h)
    C = coriolis_matrix(ARM, q2, dq1, dq2)
    C[1, 0] = 1.5 * 1.0 * 0.8 * math.sin(q2) * dq2
    N = Mdot - 2 * C
    assert np.max(np.abs(N + N.T)) > 0.1


@pytest.mark.parametrize("state", STATES[:20].tolist())
def test_accel_solves_equation_of_motion(state: list[float]) -> None:
    q1, q2, dq1, dq2 = state
    tau = (3.0, -2.0)
    ddq = np.array(ARM.accel(q1, q2, dq1, dq2, *tau))
    D = np.array(ARM.uncertainty(q1, q2, dq1, dq2))
    lhs = (
        mass_matrix(ARM, q2) @ ddq
        + coriolis_matrix(ARM, q2, dq1, dq2) @ [dq1, dq2]
        + ARM.gravity(q1, q2)
        + D[:2]
        + D[2:]
    )
    assert lhs == pytest.approx(tau, abs=1e-9)


def test_uncertainty_defaults_and_paper_option() -> None:
    assert ARM.uncertainty(0.3, -0.2, 0.5, -1.0) == (5.0, -10.0, 30.0, -30.0)
    literal = Arm.from_config(ArmConfig(), DisturbanceConfig(coulomb_sign_of="position"))
    assert literal.uncertainty(0.3, -0.2, -0.5, 1.0)[2:] == (30.0, -30.0)
    assert ARM.uncertainty(0.3, 0.2, 0.0, 0.0)[2:] == (0.0, 0.0)


def test_rk4_energy_drift_of_unforced_undamped_arm_is_bounded() -> None:
    """With τ = 0 and no Δ, d, gravity is the only force: energy must be conserved."""
    s = (0.4, 0.9, 1.5, -2.0)
    e0 = FREE.energy(s)
    worst = 0.0
    for _ in range(10_000):  # 10 s at 1 ms
        s = FREE.step(s, 0.0, 0.0, 1e-3)
        worst = max(worst, abs(FREE.energy(s) - e0))
    assert worst < 1e-6 * max(1.0, abs(e0))


def test_rk4_is_fourth_order() -> None:
    """Halving dt shrinks the error by about 16x against a fine reference."""

    def run(dt: float) -> tuple[float, ...]:
        s = (0.4, 0.9, 1.5, -2.0)
        for _ in range(round(0.5 / dt)):
            s = FREE.step(s, 1.0, 0.5, dt)
        return s

    ref = np.array(run(1e-4))
    e1 = np.max(np.abs(np.array(run(4e-3)) - ref))
    e2 = np.max(np.abs(np.array(run(2e-3)) - ref))
    assert 10 < e1 / e2 < 22


@pytest.mark.parametrize("state", STATES[:30].tolist())
def test_ik_inverts_fk_on_each_branch(state: list[float]) -> None:
    q1, q2 = state[0], abs(state[1]) + 0.05
    for elbow, q2b in ((1.0, q2), (-1.0, -q2)):
        x, y = ARM.fk(q1, q2b)
        r1, r2 = ARM.ik(x, y, elbow)
        assert ARM.fk(r1, r2) == pytest.approx((x, y), abs=1e-12)
        assert math.copysign(1.0, r2) == elbow


def test_ik_at_and_beyond_full_extension_gives_no_nan() -> None:
    assert ARM.ik(1.8, 0.0) == pytest.approx((0.0, 0.0), abs=1e-12)
    q = ARM.ik(2.5, 0.0)
    assert all(math.isfinite(v) for v in q)


def test_jacobian_and_ee_kinematics_match_finite_differences() -> None:
    q1, q2, dq1, dq2, ddq1, ddq2 = 0.3, 1.1, 0.7, -0.4, 2.0, -1.0
    h = 1e-6

    def pos(t: float) -> np.ndarray:
        return np.array(
            ARM.fk(q1 + dq1 * t + 0.5 * ddq1 * t * t, q2 + dq2 * t + 0.5 * ddq2 * t * t)
        )

    _, _, dx, dy, ddx, ddy = ARM.ee_kinematics(q1, q2, dq1, dq2, ddq1, ddq2)
    assert (dx, dy) == pytest.approx((pos(h) - pos(-h)) / (2 * h), abs=1e-8)
    assert (ddx, ddy) == pytest.approx((pos(1e-4) - 2 * pos(0) + pos(-1e-4)) / 1e-8, abs=1e-5)
    J = np.array(ARM.jacobian(q1, q2)).reshape(2, 2)
    assert J @ [dq1, dq2] == pytest.approx([dx, dy], abs=1e-12)
    assert ARM.jacobian_transpose_force(q1, q2, 2.0, -1.0) == pytest.approx(J.T @ [2.0, -1.0])
