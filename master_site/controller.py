"""HJI (L2-gain) trajectory controller with an online RBF network (paper §3.1-3.2, SPEC §3).

    e = q - q_d,  x2 = ė + α e,  ω = α M ė + α C e                         (eq. 10-11)
    τ = u + M q̈_d + C q̇_d + G                                            (eq. 7)
    u = -ω - x2 / (2γ²) - x2 / 2 + Ŵ σ(ξ),   ξ = [e1, e2, ė1, ė2]            (eq. 14)
    Ŵ̇ = -η x2 σᵀ                                                          (eq. 13)

The closed loop is M ẋ2 = -C x2 - (1/(2γ²) + ½) x2 - (D - Ŵσ), so Ŵσ estimates +D = Δ + d.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from common.config import MasterConfig
from common.plant import Arm


class ControlOutput(NamedTuple):
    """What one controller tick gives [N·m], and the weight norm after it."""

    tau1: float
    tau2: float
    u1: float
    u2: float
    w_sigma1: float  # Ŵσ, the network's estimate of D
    w_sigma2: float
    W_norm: float  # ‖Ŵ‖ (Frobenius) after the tick's update


class HjiRbfController:
    """The control law and its RBF weights Ŵ (2 x n), the only state it keeps."""

    __slots__ = (
        "W",
        "_alpha",
        "_arm",
        "_centres",
        "_cfg",
        "_eta",
        "_gain",
        "_inv_2b2",
        "_rbf",
    )

    def __init__(self, cfg: MasterConfig, arm: Arm) -> None:
        self._cfg = cfg
        self._arm = arm
        self._centres = tuple(float(c) for c in cfg.rbf_centres)
        self._inv_2b2 = 1.0 / (2.0 * cfg.rbf_width * cfg.rbf_width)
        # 1/(2γ²) + 1/2: the HJI damping on x2 (eq. 14)
        self._gain = 1.0 / (2.0 * cfg.gamma * cfg.gamma) + 0.5
        self._rbf = cfg.rbf_enabled
        self._alpha = cfg.alpha
        self._eta = cfg.eta
        n = len(self._centres)
        self.W: list[list[float]] = [[0.0] * n, [0.0] * n]

    def sigma(self, e1: float, e2: float, de1: float, de2: float) -> list[float]:
        """Gaussian activations σ_j(ξ) of the RBF nodes."""
        k = self._inv_2b2
        exp = math.exp
        return [
            exp(-((e1 - c) ** 2 + (e2 - c) ** 2 + (de1 - c) ** 2 + (de2 - c) ** 2) * k)
            for c in self._centres
        ]

    def law(
        self,
        q: tuple[float, float, float, float],
        qd: tuple[float, float, float, float, float, float],
        W: list[list[float]],
    ) -> tuple[float, float, float, float, float, float, list[float], float, float]:
        """τ1, τ2, u1, u2, Ŵσ1, Ŵσ2, σ, x2_1, x2_2 for a state, a desired sample and weights."""
        q1, q2, dq1, dq2 = q
        qd1, qd2, dqd1, dqd2, ddqd1, ddqd2 = qd
        e1, e2 = q1 - qd1, q2 - qd2
        de1, de2 = dq1 - dqd1, dq2 - dqd2
        alpha = self._alpha
        x21, x22 = de1 + alpha * e1, de2 + alpha * e2
        m11, m12, m22, c11, c12, c21, c22, g1, g2 = self._arm.dynamics(q1, q2, dq1, dq2)
        # ω = α M ė + α C e
        w1 = alpha * (m11 * de1 + m12 * de2 + c11 * e1 + c12 * e2)
        w2 = alpha * (m12 * de1 + m22 * de2 + c21 * e1 + c22 * e2)
        if self._rbf:
            sig = self.sigma(e1, e2, de1, de2)
            ws1 = ws2 = 0.0
            for w_1j, w_2j, sj in zip(W[0], W[1], sig, strict=True):
                ws1 += w_1j * sj
                ws2 += w_2j * sj
        else:
            sig, ws1, ws2 = [], 0.0, 0.0
        k = self._gain
        u1 = -w1 - k * x21 + ws1
        u2 = -w2 - k * x22 + ws2
        tau1 = u1 + m11 * ddqd1 + m12 * ddqd2 + c11 * dqd1 + c12 * dqd2 + g1
        tau2 = u2 + m12 * ddqd1 + m22 * ddqd2 + c21 * dqd1 + c22 * dqd2 + g2
        return tau1, tau2, u1, u2, ws1, ws2, sig, x21, x22

    def weight_rate(
        self, sig: list[float], x21: float, x22: float
    ) -> tuple[list[float], list[float]]:
        """Ŵ̇ = -η x2 σᵀ, row by row."""
        eta = self._eta
        a, b = -eta * x21, -eta * x22
        return [a * s for s in sig], [b * s for s in sig]

    def update(
        self,
        q: tuple[float, float, float, float],
        qd: tuple[float, float, float, float, float, float],
        dt: float,
    ) -> ControlOutput:
        """One discrete controller tick: evaluate the law with the current Ŵ, then advance Ŵ
        by one explicit Euler step of eq. 13 (the torque is held for the tick)."""
        tau1, tau2, u1, u2, ws1, ws2, sig, x21, x22 = self.law(q, qd, self.W)
        norm = 0.0
        if self._rbf:
            a = -dt * self._eta * x21
            b = -dt * self._eta * x22
            W0, W1 = self.W
            W0 = [w + a * s for w, s in zip(W0, sig, strict=True)]
            W1 = [w + b * s for w, s in zip(W1, sig, strict=True)]
            self.W = [W0, W1]
            for w in W0:
                norm += w * w
            for w in W1:
                norm += w * w
        return ControlOutput(tau1, tau2, u1, u2, ws1, ws2, math.sqrt(norm))

    def weight_norm(self) -> float:
        """Frobenius norm ‖Ŵ‖."""
        return math.sqrt(sum(w * w for row in self.W for w in row))
