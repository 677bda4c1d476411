"""Shared machinery of detectors that estimate the external joint torque τ_ext directly
(``residual``, ``momentum_observer``): per-joint thresholds, a normalized score, debounce,
isolation/identification at alarm (the shared contact locator, ``contact.py``), and per-joint
threshold calibration.

score = maxᵢ |τ̂_ext,ᵢ| / θᵢ with threshold 1; a collision needs ``debounce`` consecutive samples over it. The
contact level is the same test against its own (lower) per-joint thresholds. τ̂_ext is taken less a slowly
drifting per-joint bias (time constant ``bias_time``, at most ``bias_limit`` N·m, frozen while a collision is
declared): Baxter's joint-torque sensor offsets move between sessions by more than its wrist thresholds.
Calibrated thresholds are at least :data:`MIN_JOINT_THRESHOLD_NM`.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from contextlib import contextmanager

import numpy as np

from ..samples import InputError, Sample, SampleLog
from .base import CONTACT_FRACTION, Decision, DetectionRule, Detector, Parameter, level_of
from .calibration import threshold_for_rate
from .contact import ContactTracker, filter_autocorrelation, tempered_noise

__all__ = ["JointTorqueDetector", "MIN_JOINT_THRESHOLD_NM"]

#: Calibrated per-joint thresholds (both levels) are at least this (N·m): twice the sensor offsets' drift from one
#: session to the next (``calibration.TRIAL_OFFSET_STD``), which data of one session cannot show (measured on real
#: Baxter wrists: 0.3–0.5 N·m at the start of a session recorded on another day).
MIN_JOINT_THRESHOLD_NM = 1.0

JOINT_PARAMETERS = {
    "threshold_nm": Parameter(2.5, "N·m", "per-joint |τ_ext| threshold before calibration", minimum=1e-6),
    "debounce": Parameter(2, "samples", "consecutive samples over the threshold before a collision", kind=int,
                          minimum=1),
    "isolation_interval": Parameter(0.01, "s", "during an alarm, the contact locator is updated at most this "
                                    "often (its particle posterior starts at the alarm onset)", minimum=0.0),
    "bias_time": Parameter(10.0, "s", "time constant of a slowly drifting per-joint bias of τ̂_ext (sensor offsets "
                           "that change between sessions; 0: none); frozen while a collision is declared",
                           minimum=0.0),
    "bias_limit": Parameter(1.0, "N·m", "bound of that bias: the most of a contact it can ever absorb", minimum=0.0),
}


class JointTorqueDetector(Detector):
    """Base of detectors whose estimate is τ̂_ext (nq,) N·m; subclasses implement ``_estimate`` (the Python
    update) and may provide a compiled one (``_compiled_kernel``, ``_state_rows``, ``_pack_state``)."""

    #: Run the per-sample update in Python (the compiled update's reference, which the tests hold it to) instead of
    #: the compiled kernel. Set it before the first sample (or call ``reset()`` after).
    reference_update = False
    #: rows of the compiled update's state array (None: no compiled update)
    _state_rows: int | None = None

    def _default_thresholds(self) -> dict:
        joint = [self._params["threshold_nm"]] * self.nominal_robot.nq
        return {"threshold": 1.0, "joint_thresholds": joint,
                "contact_joint_thresholds": [CONTACT_FRACTION * value for value in joint]}

    def _set_thresholds(self, thresholds: dict) -> None:
        nq = self.nominal_robot.nq
        joint = np.asarray(thresholds["joint_thresholds"], dtype=float)
        if joint.shape != (nq,) or not np.all(joint > 0):
            raise InputError(f"joint_thresholds: expected {nq} positive values (N·m)")
        # configurations saved before the contact level existed: it sits at CONTACT_FRACTION of the collision level
        contact = np.asarray(thresholds.get("contact_joint_thresholds", CONTACT_FRACTION * joint), dtype=float)
        if contact.shape != (nq,) or not np.all(contact > 0):
            raise InputError(f"contact_joint_thresholds: expected {nq} positive values (N·m)")
        super()._set_thresholds(thresholds)
        self._joint_thresholds = joint
        self._contact_thresholds = np.minimum(contact, joint)
        self._threshold_rows = np.ascontiguousarray(np.stack([self._joint_thresholds, self._contact_thresholds]))

    @property
    def joint_thresholds(self) -> np.ndarray:
        """Per-joint |τ_ext| thresholds θ (nq,) N·m of the collision level."""
        return self._joint_thresholds.copy()

    @property
    def contact_joint_thresholds(self) -> np.ndarray:
        """Per-joint |τ_ext| thresholds (nq,) N·m of the contact level (never above the collision level's)."""
        return self._contact_thresholds.copy()

    def detection_rule(self, q: np.ndarray, *, rate_hz: float = 100.0) -> DetectionRule:
        """Per joint: a constant push is detected when some |τ_ext,j| reaches θ_j (at rest the estimate τ̂_ext
        settles on τ_ext; ``debounce`` only delays it). A push that builds up slowly (over many ``bias_time``)
        is partly followed by the drifting bias, by at most ``bias_limit`` per joint."""
        return DetectionRule("per_joint", self._joint_thresholds, 1.0,
                             "computed: min over joints of θ_j / |(Jᵀd)_j|, θ the collision level's per-joint thresholds "
                             f"(for a push that builds up over many times bias_time, up to θ_j + bias_limit = θ_j + "
                             f"{self._params['bias_limit']:g} N·m)")

    def _on_model_change(self) -> None:
        self._tracker = ContactTracker(self.robot, interval=self._params["isolation_interval"])
        self._torque_terms = self.robot.sensor_torque_terms()
        self._kernel, self._settings_array = self._compiled_kernel() or (None, None)

    def _on_payload_change(self) -> None:  # dynamics only: the contact tracker's kinematics stay
        self._kernel, self._settings_array = self._compiled_kernel() or (None, None)

    def _compiled_allowed(self) -> bool:
        return self._kernel is not None and not self.reference_update and self._estimator is None

    @contextmanager
    def _python_state(self):
        """The state in its Python form (the compiled update's rows unpacked), the compiled update back after."""
        if self._compiled_step is not None and self._t_prev is not None:
            self._unpack_state()
            self._bias = self._state[-1].copy()
        self._compiled_step = None
        try:
            yield
        finally:
            if self._compiled_allowed():
                if self._t_prev is not None:
                    self._pack_state()
                    self._state[-1] = self._bias
                self._compiled_step = self._compiled_update

    def _unpack_state(self) -> None:
        """Copy the compiled update's state rows (all but the bias's) into the Python state (override)."""
        raise NotImplementedError

    def _estimate_time_constant(self) -> float:
        return self._correlation_time()

    def _estimate_noise(self) -> np.ndarray:
        return self._noise_scale()

    _collision_free = False

    def reset(self) -> None:
        super().reset()
        self._bias = np.zeros(self.nominal_robot.nq)
        self._over_count = 0
        self._contact_count = 0
        self._debounce = int(self._params["debounce"])
        self._tracker.reset()
        self._compiled_step = self._compiled_update if self._compiled_allowed() else None
        # the compiled update's state (rows as its kernel documents them; the last one the bias)
        self._state = np.zeros((self._state_rows or 1, self.nominal_robot.nq))

    def _compiled_kernel(self) -> tuple | None:
        """(a method of ``robot.kernels``, its settings array) of the compiled update, or None: the Python one
        only (override; its state has ``_state_rows`` rows)."""
        return None

    def _pack_state(self) -> None:
        """Copy the Python state of a (re)start into the compiled update's state rows, all but the bias's
        (override)."""
        raise NotImplementedError

    def _compiled_update(self, sample: Sample, dt: float) -> Decision | None:
        nq = self.nominal_robot.nq
        qd = sample.qd
        external, predicted = np.empty(nq), np.empty(nq)
        score, over_contact = self._kernel(
            sample.q, sample.q if qd is None else qd, qd is not None, sample.tau,
            sample.q if sample.q_cmd is None else sample.q_cmd, dt, self._torque_terms, self._threshold_rows,
            self._settings_array, self._collision_free or self._over_count < self._debounce, self._state, external,
            predicted)
        if score != score:  # NaN: a non-finite value in the sample, nothing changed
            return None
        return self._decide(sample, dt, external, predicted, score, over_contact)

    @abstractmethod
    def _estimate(self, sample: Sample, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(τ̂_ext (nq,), predicted τ (nq,)) in N·m for this sample."""

    def _restart(self, sample: Sample) -> None:
        self._restart_estimate(sample)
        self._over_count = 0
        if self._compiled_step is not None:
            self._pack_state()

    @abstractmethod
    def _restart_estimate(self, sample: Sample) -> None:
        """Initialize the estimate's (Python) state from a (first, or first after a gap) sample."""

    def _step(self, sample: Sample, dt: float) -> Decision:
        """The Python update (the compiled one's reference)."""
        external, predicted = self._estimate(sample, dt)
        if self._params["bias_time"] > 0.0:
            if self._adapting():
                a = 1.0 - math.exp(-dt / self._params["bias_time"])
                limit = self._params["bias_limit"]
                bias = self._bias + a * (external - self._bias)
                self._bias = np.maximum(np.minimum(bias, limit, out=bias), -limit, out=bias)  # clip, per sample
            external = external - self._bias
            predicted = predicted - self._bias  # both detectors: τ̂_ext = predicted − measured
        if self._estimator is not None:  # a load being estimated: the collision level tests what it leaves
            external = external - self._estimator.add(sample, external, dt)
        ratio = np.abs(external) / self._joint_thresholds
        score = float(ratio.max())
        over_contact = bool((np.abs(external) > self._contact_thresholds).any())
        return self._decide(sample, dt, external, predicted, score, over_contact)

    def _decide(self, sample: Sample, dt: float, external: np.ndarray, predicted: np.ndarray, score: float,
                over_contact: bool) -> Decision:
        """Both levels' debounce, isolation during a collision, the decision."""
        debounce = self._debounce
        self._over_count = self._over_count + 1 if score > 1.0 else 0
        collision = self._over_count >= debounce
        self._contact_count = self._contact_count + 1 if over_contact else 0
        contact = self._contact_count >= debounce
        link = force = point = None
        if collision:
            rho = filter_autocorrelation(self._correlation_time(), max(dt, self._params["isolation_interval"]))
            estimate = self._tracker.estimate(sample.t, sample.q, external, tempered_noise(self._noise_scale(), rho))
            link, force, point = estimate.link, estimate.force, estimate.point
        else:
            self._tracker.reset()
        # Decision's fields in order (t, collision, score, threshold, evaluated, link, force, fault, external_torque,
        # predicted_tau, contact_point, level, cause, payload), without NamedTuple's keyword handling: 0.7 µs less per sample
        return tuple.__new__(Decision, (sample.t, collision, score, 1.0, True, link, force, None, external, predicted,
                                        point, level_of(collision, contact), None, self._payload))

    @abstractmethod
    def _correlation_time(self) -> float:
        """Time (s) over which the errors of τ̂_ext are correlated (its filter's time constant)."""

    def _noise_scale(self) -> np.ndarray:
        """Per-joint noise σ (N·m) of τ̂_ext for the contact locator: a sixth of the thresholds (which cover the
        model error in motion too), before the correlation factor."""
        return self._joint_thresholds / 6.0

    def _calibration_scores(self, log: SampleLog) -> np.ndarray:
        self.reset()
        values = np.full((len(log), self.nominal_robot.nq), np.nan)
        self._collision_free = True  # known collision-free: what follows the load follows it at every sample
        try:
            for i, sample in enumerate(log.samples()):
                decision = self.update(sample)
                if decision.evaluated and decision.external_torque is not None:
                    values[i] = decision.external_torque
        finally:
            self._collision_free = False
        return values

    def _adapting(self) -> bool:
        """Whether the slowly drifting bias may follow this sample: not while a collision is
        declared (the last sample's), so a contact is not learnt as a bias; always on known collision-free data."""
        if self._estimator is not None:  # frozen while a load is estimated
            return False
        return self._collision_free or self._over_count < self._params["debounce"]

    def _thresholds_from_scores(self, values: np.ndarray, samples_per_hour: float, false_alarms_per_hour: float,
                                contact_alarms_per_hour: float) -> dict:
        values = np.abs(values[np.isfinite(values).all(axis=1)])
        if not values.size:
            raise InputError("samples: no sample could be evaluated")
        nq = self.nominal_robot.nq

        def joint_levels(rate: float, margin: float) -> list[float]:  # Bonferroni over joints
            return [max(threshold_for_rate(values[:, j], false_alarms_per_hour=rate / nq,
                                           samples_per_hour=samples_per_hour, margin=margin), MIN_JOINT_THRESHOLD_NM)
                    for j in range(nq)]

        joint = joint_levels(false_alarms_per_hour, 0.2)
        contact = np.minimum(joint_levels(contact_alarms_per_hour, 0.0), joint)
        return {"threshold": 1.0, "joint_thresholds": joint, "contact_joint_thresholds": contact.tolist()}
