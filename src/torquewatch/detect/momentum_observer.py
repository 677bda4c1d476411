"""``momentum_observer``: the generalized-momentum observer (De Luca 2003; Haddadin et al. 2017).

With p = M(q) q̇ and M q̈ + C q̇ + g + D q̇ + F_c sign(q̇) = τ + τ_ext (so ṗ = τ + τ_ext + Cᵀq̇ − g − Dq̇ − F_c sign q̇;
the calibrated sensor offsets and parallel springs, ``Robot.extra_joint_torque``, enter with the friction):

    r = K_O [ p − p₀ − ∫ (τ + Cᵀ q̇ − g − D q̇ − F_c sign(q̇) + r) dt ],    ṙ = K_O (τ_ext − r)

discretized exactly for a τ_ext constant over a sample period:
    r_k = r_{k−1} + (1 − e^{−K_O Δt}) [ (p_k − p_{k−1})/Δt − ½(β_k + β_{k−1}) − r_{k−1} ],  β = τ + Cᵀq̇ − g − Dq̇ − F_c sign q̇

With a velocity low-pass (``velocity_filter`` T_v > 0, chosen by ``calibrate`` from the data), the whole drive
(p_k − p_{k−1})/Δt − ½(β_k + β_{k−1}) passes a first-order filter before r follows it: the velocity's noise, which
p = M q̇ carries into r K_O-fold, is filtered out, and r estimates τ_ext through that filter too (T_v more lag),
every term of it in step. Filtering q̇ in p alone (before) made p lag β in fast moves and a heavy load's sway
(false alarms on an independent MuJoCo scene).

No acceleration is needed, so it suits motion at 100 Hz. r estimates τ_ext directly: isolation takes the
last joint with a significant residual, identification F̂ = (J_cᵀ)⁺ r at the best-fitting link point.
"""

from __future__ import annotations

import math

import numpy as np

from ..samples import Sample
from .base import Parameter
from .joint_torque import JOINT_PARAMETERS, JointTorqueDetector

__all__ = ["MomentumObserver", "GeneralizedMomentumResidual"]


class GeneralizedMomentumResidual:
    """The observer's state and update (per run): r (nq,) N·m ≈ τ_ext, the exact discretization above.
    Shared by ``momentum_observer`` and ``dynamics_pf`` (its measurement)."""

    def __init__(self, gain: float, *, velocity_filter: float = 0.0) -> None:
        self.gain = gain
        self.velocity_filter = velocity_filter
        self.residual: np.ndarray | None = None
        self._momentum: np.ndarray | None = None
        self._beta: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._qd_used: np.ndarray | None = None  # the velocity p and β of the last sample were computed with
        self._drive: np.ndarray | None = None    # the low-passed drive (velocity_filter > 0)

    def _velocity(self, sample: Sample, dt: float | None) -> np.ndarray:
        if sample.qd is not None:
            return sample.qd
        if dt is None or self._q_prev is None:
            return np.zeros_like(sample.q)
        return (sample.q - self._q_prev) / dt

    @property
    def time_constant(self) -> float:
        """The time constant (s) r follows τ_ext with: the observer's and the drive's low-pass, in series."""
        return 1.0 / self.gain + self.velocity_filter

    @staticmethod
    def _momentum_and_beta(robot, sample: Sample, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        momentum, terms = robot.momentum_terms(sample.q, qd)
        return momentum, sample.tau + terms

    def restart(self, robot, sample: Sample) -> None:
        """Start from ``sample`` with r = 0."""
        self._q_prev = sample.q.copy()
        self._qd_used = self._velocity(sample, None)
        self._momentum, self._beta = self._momentum_and_beta(robot, sample, self._qd_used)
        self.residual = np.zeros(robot.nq)
        self._drive = np.zeros(robot.nq)

    def step(self, robot, sample: Sample, dt: float) -> np.ndarray:
        """Advance by ``sample`` (``dt`` s after the previous one); returns r (the state itself: copy to keep)."""
        qd = self._qd_used = self._velocity(sample, dt)
        self._q_prev = sample.q.copy()
        momentum, beta = self._momentum_and_beta(robot, sample, qd)
        drive = (momentum - self._momentum) / dt - 0.5 * (beta + self._beta)
        if self.velocity_filter > 0.0:  # the velocity's noise, differentiated in ṗ, low-passed with all of the drive
            drive = self._drive = self._drive + (1.0 - math.exp(-dt / self.velocity_filter)) * (drive - self._drive)
        a = 1.0 - math.exp(-self.gain * dt)
        self.residual = self.residual + a * (drive - self.residual)
        self._momentum, self._beta = momentum, beta
        return self.residual

    def carry_over(self, old, new) -> None:
        """The model changes from ``old`` to ``new`` (Robot) before the next sample, as the load it adds comes on:
        p and β of the last sample as they would have been under the new model with that load on, r unchanged (it
        then follows τ_ext under the new model at the observer's rate). p = M q̇ takes the new M; β = τ + Cᵀq̇ − g …
        takes the new model's terms and the measured torque the load would have added, C q̇ + g more (its q̈ part
        unknown, 0): together Ṁ's change times q̇, nothing at rest. (A load announced after it came on is no longer
        in step for one sample: its torque, halved, for the observer's share of one period.)"""
        if self._q_prev is None:
            return
        q, qd = self._q_prev, self._qd_used
        p_old, terms_old = old.momentum_terms(q, qd)
        p_new, terms_new = new.momentum_terms(q, qd)
        still = np.zeros_like(qd)
        torque_change = new.expected_torque(q, qd, still) - old.expected_torque(q, qd, still)
        self._momentum = self._momentum + (p_new - p_old)
        self._beta = self._beta + (terms_new - terms_old) + torque_change

    def shift(self, torque: np.ndarray) -> None:
        """Take ``torque`` (nq,) N·m out of r (and of the low-passed drive it follows)."""
        self.residual = self.residual - torque
        if self.velocity_filter > 0.0 and self._drive is not None:
            self._drive = self._drive - torque


class MomentumObserver(JointTorqueDetector):
    kind = "momentum_observer"
    summary = "generalized-momentum observer: rest and motion, no acceleration needed"
    PARAMETERS = {
        **JOINT_PARAMETERS,
        "threshold_nm": Parameter(2.5, "N·m", "per-joint |r| threshold before calibration", minimum=1e-6),
        "gain": Parameter(25.0, "1/s", "observer gain K_O (bandwidth of r; time constant 1/K_O)", minimum=1e-3),
        "debounce": Parameter(2, "samples", "consecutive samples over the threshold before a collision", kind=int,
                              minimum=1),
        "velocity_filter": Parameter(0.0, "s", "time constant of a low-pass of the observer's drive, against the "
                                     "measured velocity's noise that p = M q̇ carries into r K_O-fold (0: none; "
                                     "calibrate chooses it from the data)", minimum=0.0),
    }

    def reset(self) -> None:
        super().reset()
        self._observer = GeneralizedMomentumResidual(self._params["gain"],
                                                     velocity_filter=self._params["velocity_filter"])

    @property
    def residual(self) -> np.ndarray | None:
        """The observer's residual r (nq,) N·m (≈ τ_ext), or None before the first sample."""
        if self._t_prev is None:
            return None
        r = self._state[2] if self._compiled_step is not None else self._observer.residual
        return r.copy()

    def _restart_estimate(self, sample: Sample) -> None:
        self._observer.restart(self.robot, sample)

    # the compiled update (ChainKernels.momentum_observer_step): state rows p, beta, r, the q̇ used, q, the low-passed
    # drive, bias
    _state_rows = 7

    def _compiled_kernel(self) -> tuple:
        p = self._params
        return self.robot.kernels.momentum_observer_step, np.array(
            [p["gain"], p["velocity_filter"], p["bias_time"], p["bias_limit"]], dtype=float)

    def _pack_state(self) -> None:
        observer, state = self._observer, self._state
        state[0], state[1], state[2] = observer._momentum, observer._beta, observer.residual
        state[3], state[4], state[5] = observer._qd_used, observer._q_prev, observer._drive

    def _unpack_state(self) -> None:
        observer, state = self._observer, self._state
        observer._momentum, observer._beta, observer.residual = state[0].copy(), state[1].copy(), state[2].copy()
        observer._qd_used, observer._q_prev, observer._drive = state[3].copy(), state[4].copy(), state[5].copy()

    def _carry_over(self, old, new) -> None:
        self._observer.carry_over(old, new)

    def _shift_estimate(self, torque: np.ndarray) -> None:
        self._observer.shift(torque)

    def _estimate(self, sample: Sample, dt: float) -> tuple[np.ndarray, np.ndarray]:
        residual = self._observer.step(self.robot, sample, dt).copy()
        # the torque the model expects for this sample: τ = ṗ − Cᵀq̇ + g + friction − τ_ext ≈ τ − r
        return residual, sample.tau + residual

    def _correlation_time(self) -> float:
        return self._observer.time_constant
