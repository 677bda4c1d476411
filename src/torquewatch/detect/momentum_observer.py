"""``momentum_observer``: the generalized-momentum observer (De Luca 2003; Haddadin et al. 2017).

With p = M(q) q̇ and M q̈ + C q̇ + g + D q̇ + F_c sign(q̇) = τ + τ_ext (so ṗ = τ + τ_ext + Cᵀq̇ − g − Dq̇ − F_c sign q̇;
the calibrated sensor offsets and parallel springs, ``Robot.extra_joint_torque``, enter with the friction):

    r = K_O [ p − p₀ − ∫ (τ + Cᵀ q̇ − g − D q̇ − F_c sign(q̇) + r) dt ],    ṙ = K_O (τ_ext − r)

discretized exactly for a τ_ext constant over a sample period:
    r_k = r_{k−1} + (1 − e^{−K_O Δt}) [ (p_k − p_{k−1})/Δt − ½(β_k + β_{k−1}) − r_{k−1} ],  β = τ + Cᵀq̇ − g − Dq̇ − F_c sign q̇

No acceleration is needed, so it suits motion at 100 Hz. r estimates τ_ext directly: isolation takes the
last joint with a significant residual, identification F̂ = (J_cᵀ)⁺ r at the best-fitting link point.
"""

from __future__ import annotations

import numpy as np

from ..samples import Sample
from .base import Parameter
from .joint_torque import JOINT_PARAMETERS, JointTorqueDetector

__all__ = ["MomentumObserver"]


class MomentumObserver(JointTorqueDetector):
    kind = "momentum_observer"
    summary = "generalized-momentum observer: rest and motion, no acceleration needed"
    PARAMETERS = {
        **JOINT_PARAMETERS,
        "threshold_nm": Parameter(2.5, "N·m", "per-joint |r| threshold before calibration", minimum=1e-6),
        "gain": Parameter(25.0, "1/s", "observer gain K_O (bandwidth of r; time constant 1/K_O)", minimum=1e-3),
        "debounce": Parameter(2, "samples", "consecutive samples over the threshold before a collision", kind=int,
                              minimum=1),
    }

    def reset(self) -> None:
        super().reset()
        self._residual: np.ndarray | None = None
        self._momentum: np.ndarray | None = None
        self._beta: np.ndarray | None = None

    @property
    def residual(self) -> np.ndarray | None:
        """The observer's residual r (nq,) N·m (≈ τ_ext), or None before the first sample."""
        return None if self._residual is None else self._residual.copy()

    def _velocity(self, sample: Sample, dt: float | None) -> np.ndarray:
        if sample.qd is not None:
            return sample.qd
        if dt is None or self._q_prev is None:
            return np.zeros_like(sample.q)
        return (sample.q - self._q_prev) / dt

    def _momentum_and_beta(self, sample: Sample, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        robot = self.robot
        mass = robot.mass_matrix(sample.q)
        coriolis = robot.coriolis_matrix(sample.q, qd)
        gravity = robot.gravity(sample.q)
        beta = sample.tau + coriolis.T @ qd - gravity - robot.extra_joint_torque(sample.q, qd)
        return mass @ qd, beta

    def _restart(self, sample: Sample) -> None:
        self._q_prev = sample.q.copy()
        qd = self._velocity(sample, None)
        self._momentum, self._beta = self._momentum_and_beta(sample, qd)
        self._residual = np.zeros(self.nominal_robot.nq)
        self._over_count = 0

    def _estimate(self, sample: Sample, dt: float) -> tuple[np.ndarray, np.ndarray]:
        qd = self._velocity(sample, dt)
        self._q_prev = sample.q.copy()
        momentum, beta = self._momentum_and_beta(sample, qd)
        a = 1.0 - np.exp(-self._params["gain"] * dt)
        drive = (momentum - self._momentum) / dt - 0.5 * (beta + self._beta)
        self._residual = self._residual + a * (drive - self._residual)
        self._momentum, self._beta = momentum, beta
        # the torque the model expects for this sample: τ = ṗ − Cᵀq̇ + g + friction − τ_ext ≈ τ − r
        predicted = sample.tau + self._residual
        return self._residual.copy(), predicted
