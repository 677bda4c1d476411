"""``residual``: the direct joint-torque residual r = τ − (RNEA(q, q̇_f, q̈_f) + extra(q, q̇_f)), where extra is
friction, sensor offsets and the parallel springs (``Robot.extra_joint_torque``).

Velocity and acceleration are low-passed finite differences (``cutoff_hz``); the measured torque is
low-passed the same way. The external torque estimate is τ̂_ext = −r (τ = model − τ_ext). Simple and
immediate, but the acceleration estimate lags fast moves at 100 Hz: prefer ``momentum_observer``
when the arm moves quickly.
"""

from __future__ import annotations

import numpy as np

from ..samples import Sample
from .base import Parameter
from .filters import DerivativeFilter, lowpass_gain
from .joint_torque import JOINT_PARAMETERS, JointTorqueDetector

__all__ = ["TorqueResidual"]


class TorqueResidual(JointTorqueDetector):
    kind = "residual"
    summary = "direct torque residual with filtered derivatives: rest and slow motion"
    PARAMETERS = {
        **JOINT_PARAMETERS,
        "cutoff_hz": Parameter(8.0, "Hz", "low-pass cut-off of velocity, acceleration and torque", minimum=1e-3),
    }

    def reset(self) -> None:
        super().reset()
        self._derivatives = DerivativeFilter(self._params["cutoff_hz"])
        self._tau_filtered: np.ndarray | None = None

    def _restart_estimate(self, sample: Sample) -> None:
        self._derivatives.restart(sample.q, sample.qd)
        self._tau_filtered = sample.tau.copy()

    # the compiled update (ChainKernels.residual_step): state rows the filtered q̇ and q̈, q, the filtered τ, bias
    _state_rows = 5

    def _compiled_kernel(self) -> tuple:
        p = self._params
        return self.robot.kernels.residual_step, np.array([p["cutoff_hz"], p["bias_time"], p["bias_limit"]],
                                                          dtype=float)

    def _pack_state(self) -> None:
        derivatives, state = self._derivatives, self._state
        state[0], state[1], state[2], state[3] = derivatives.qd, derivatives.qdd, derivatives._q_prev, self._tau_filtered

    def _unpack_state(self) -> None:
        derivatives, state = self._derivatives, self._state
        derivatives.qd, derivatives.qdd, derivatives._q_prev = state[0].copy(), state[1].copy(), state[2].copy()
        self._tau_filtered = state[3].copy()

    def _carry_over(self, old, new) -> None:
        # the model's torque at the last sample jumps: so does the filtered τ it is compared with (τ̂_ext stays), which
        # then follows the measured torque at the filter's rate (with a load arriving now, exactly as the model does)
        derivatives = self._derivatives
        if derivatives.qd is None:
            return
        q, qd, qdd = derivatives._q_prev, derivatives.qd, derivatives.qdd
        self._tau_filtered = self._tau_filtered + (new.expected_torque(q, qd, qdd) - old.expected_torque(q, qd, qdd))

    def _shift_estimate(self, torque: np.ndarray) -> None:
        self._tau_filtered = self._tau_filtered + torque  # τ̂_ext = predicted − filtered τ

    def _estimate(self, sample: Sample, dt: float) -> tuple[np.ndarray, np.ndarray]:
        self._derivatives.step(sample.q, sample.qd, dt)
        a = lowpass_gain(self._params["cutoff_hz"], dt)
        self._tau_filtered = self._tau_filtered + a * (sample.tau - self._tau_filtered)
        qd, qdd = self._derivatives.qd, self._derivatives.qdd
        predicted = self.robot.expected_torque(sample.q, qd, qdd)
        return predicted - self._tau_filtered, predicted

    def _correlation_time(self) -> float:
        return 1.0 / (2.0 * np.pi * self._params["cutoff_hz"])
