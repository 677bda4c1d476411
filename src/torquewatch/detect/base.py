"""The detector protocol: ``update(Sample) -> Decision``, ``reset()``, ``calibrate(samples)``.

A detector is a small class whose parameters are fixed at construction and whose state is read-only
from outside. The base class owns what every detector shares: parameter checking, sensor-fault
handling (NaN/inf, time going backwards, gaps), the calibrated model and thresholds, save/load.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Iterable, Mapping, NamedTuple

import numpy as np

from ..model import SPRING_BASIS_SIZE, Robot
from ..samples import InputError, Sample, SampleLog, as_joint_vector
from .payload import (DIAGNOSIS_MEMORY_S, DIAGNOSIS_SETTLE_S, AlarmDiagnosis, Payload, PayloadEstimator,
                      PayloadRefinement, PayloadTransition)

__all__ = ["Decision", "Detector", "Parameter", "Calibration", "LEVELS", "level_of", "CONTACT_FRACTION", "DetectionRule"]

#: The levels of a decision, as Franka's lower and upper thresholds: ``contact`` is reported, ``collision`` is
#: reacted to (``collision`` <=> ``level == "collision"``).
LEVELS = ("none", "contact", "collision")
#: Before calibration, the contact level sits at this fraction of the collision level's threshold.
CONTACT_FRACTION = 0.6


def level_of(collision: bool, contact: bool) -> str:
    """The decision level: ``collision`` wins over ``contact``."""
    return "collision" if collision else ("contact" if contact else "none")


@dataclass(frozen=True)
class DetectionRule:
    """How a detector's collision level reads a constant external joint torque τ_ext (nq,) N·m at rest: the
    sensitivity map's (``torquewatch.sensitivity``) view of its thresholds.

    ``kind="per_joint"``: detected when some |τ_ext,j| ≥ level · scale_j (the joint-torque detectors' per-joint
    thresholds); ``kind="quadratic"``: detected when ‖τ_ext / scale‖ ≥ level (the particle filters' likelihoods).
    ``method`` says how the rule was obtained (computed from the thresholds, or how it was approximated)."""

    kind: str
    scale: np.ndarray   # (nq,) N·m
    level: float
    method: str

    def __post_init__(self) -> None:
        if self.kind not in ("per_joint", "quadratic"):
            raise InputError(f"kind: expected per_joint or quadratic, got {self.kind!r}")
        scale = np.array(self.scale, dtype=float)  # a copy: the detector's thresholds stay its own
        if scale.ndim != 1 or not np.all(scale > 0) or not np.all(np.isfinite(scale)):
            raise InputError("scale: expected positive finite values (N·m)")
        scale.setflags(write=False)
        object.__setattr__(self, "scale", scale)

    def min_force(self, torque_per_newton: np.ndarray) -> np.ndarray:
        """The smallest detectable force (N) of pushes whose joint torque per newton is ``torque_per_newton``
        (..., nq) N·m/N (Jᵀd for a unit direction d): shape (...); inf where the push moves no joint."""
        ratio = np.abs(np.asarray(torque_per_newton, dtype=float)) / self.scale
        size = ratio.max(axis=-1) if self.kind == "per_joint" else np.linalg.norm(ratio, axis=-1)
        with np.errstate(divide="ignore"):
            return np.where(size > 0, self.level / np.maximum(size, 1e-300), np.inf)


class Decision(NamedTuple):
    """What a detector concludes from one sample (it does not latch: halting is the caller's job).
    Immutable (a named tuple: cheap to create at 1 kHz).

    Attributes
    ----------
    t : float, the sample's time (s)
    collision : bool, a contact is declared for this sample (also True on a fault when fail-safe)
    score : float, the detector's test statistic (NaN when not evaluated)
    threshold : float, ``collision`` when ``score > threshold`` (same scale as ``score``)
    evaluated : bool, False when the detector could not judge this sample (e.g. ``seed_pf`` in motion)
    link : str or None, the estimated contact link (one of ``robot.link_names``)
    force : (3,) array or None, estimated contact force, world frame (N)
    fault : str or None, a sensor fault found in the sample (names the field)
    contact_point : (3,) array or None, estimated contact point, world frame (m)
    external_torque : (nq,) array or None, estimated external joint torque τ_ext (N·m)
    predicted_tau : (nq,) array or None, the model's joint torque for this sample (N·m)
    level : "none", "contact" (over the contact level, below the collision level) or "collision"
        (``collision`` <=> ``level == "collision"``)
    cause : what a collision looks like: "contact", "payload" (a load at the hand explains the residual: still an
        alarm, it may be a hand pressing down), "model_mismatch" (there from the first samples, no load explains it:
        recalibrate); None without a collision
    payload : the load the model carries (:class:`~torquewatch.detect.payload.Payload`, announced or estimated), or
        with ``cause == "payload"`` the unannounced load that explains the alarm (``source="diagnosed"``); None:
        no load
    """

    t: float
    collision: bool
    score: float
    threshold: float
    evaluated: bool
    link: str | None = None
    force: np.ndarray | None = None
    fault: str | None = None
    external_torque: np.ndarray | None = None
    predicted_tau: np.ndarray | None = None
    contact_point: np.ndarray | None = None
    level: str = "none"
    cause: str | None = None
    payload: Payload | None = None


@dataclass(frozen=True)
class Parameter:
    """A detector parameter: default, unit and meaning (also the help text of the CLI)."""

    default: Any
    unit: str
    doc: str
    kind: type = float
    choices: tuple = ()
    minimum: float | None = None
    maximum: float | None = None

    def check(self, name: str, value: Any) -> Any:
        if self.choices:
            if value not in self.choices:
                raise InputError(f"{name}: expected one of {', '.join(map(str, self.choices))}, got {value!r}")
            return value
        if self.kind is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise InputError(f"{name}: expected true or false, got {value!r}")
            return bool(value)
        try:
            converted = self.kind(value)
        except (TypeError, ValueError) as err:
            raise InputError(f"{name}: expected a {self.kind.__name__} ({self.unit}), got {value!r}") from err
        if self.kind in (int, float) and not math.isfinite(converted):
            raise InputError(f"{name}: expected a finite number ({self.unit}), got {value!r}")
        if self.minimum is not None and converted < self.minimum:
            raise InputError(f"{name}: must be at least {self.minimum} {self.unit}, got {value!r}")
        if self.maximum is not None and converted > self.maximum:
            raise InputError(f"{name}: must be at most {self.maximum} {self.unit}, got {value!r}")
        return converted


COMMON_PARAMETERS: dict[str, Parameter] = {
    "fail_safe": Parameter(True, "", "declare a collision on a sensor fault (NaN/inf, time going back, gap)",
                           kind=bool),
    "max_gap": Parameter(0.2, "s", "a longer time between samples is a fault; the detector restarts after it "
                         "(a real Baxter's joint states come every 10–20 ms with gaps up to ~110 ms)", minimum=1e-4),
    "payload_estimate_s": Parameter(1.0, "s", "after a load announced as unknown (set_payload(None)), the samples "
                                    "its mass and centre of mass are estimated from", minimum=0.05),
    "payload_wait_s": Parameter(5.0, "s", "after a load announced as unknown: how long its estimate waits for the load "
                                "to weigh on the hand (an object may leave its support a second after the grasp)",
                                minimum=0.0),
    "payload_transition_s": Parameter(0.5, "s", "after an announced load: how long the part of the residual along the "
                                      "change's own torque is taken as the load still coming onto (or off) the hand",
                                      minimum=0.0),
    "payload_max_kg": Parameter(5.0, "kg", "the heaviest load an estimate may find (beyond it, the rest stays in "
                                "the residual)", minimum=0.01),
}

#: The velocity low-passes (s) ``calibrate`` chooses from on its held-out folds (none included) ...
VELOCITY_FILTER_CANDIDATES_S = (0.0, 0.01, 0.02, 0.04)
#: ... a filter only where it lowers the collision level by more than this share (none is the default).
VELOCITY_FILTER_GAIN = 0.1

_NO_REQUEST = object()  # no announcement waiting for the next sample
_ESTIMATE = "estimate"  # an announcement of unknown mass


@dataclass
class Calibration:
    """What ``calibrate`` learnt from collision-free samples; saved with the detector's configuration.

    Attributes
    ----------
    dynamic_parameters : (nq, 10) identified link parameters (see ``Robot.with_dynamic_parameters``)
    damping, friction : (nq,) identified viscous (N·m·s/rad) and Coulomb (N·m) friction
    torque_offset : (nq,) identified joint-torque sensor offsets (N·m)
    spring_joints : names of the spring-loaded joints; spring_coefficients : (len, 4) their spring torque (N·m)
    thresholds : detector-specific thresholds of both levels (``threshold`` and/or ``joint_thresholds``; the
        contact level's under ``contact_``-prefixed keys)
    false_alarms_per_hour : the rate the collision level was chosen for
    contact_alarms_per_hour : the rate the contact level was chosen for
    samples, duration_s, trials : size of the calibration data
    rms_before_nm : (nq,) RMS joint-torque error of the nominal model
    rms_after_nm : (nq,) RMS joint-torque error of the identified model, out of sample (cross-validated)
    rms_in_sample_nm : (nq,) the same on the data it was fitted to
    noise_nm : (nq,) joint-torque sensor noise estimated from the data
    folds : cross-validation folds the thresholds were chosen on
    link_prior_scale : the links' prior spread the identification chose (``calibration.choose_link_prior``)
    velocity_filter_s : the velocity low-pass (s) the detector was calibrated with (chosen on the held-out folds unless
        given); velocity_filter_costs_nm : per candidate, the collision level's geometric-mean joint torque (N·m)
    loads : the loads announced in the data and taken out of their torques (``calibration.take_out_announced_loads``):
        per loaded stretch its trial, time, duration, mass, centre of mass and source (announced or estimated)
    """

    dynamic_parameters: np.ndarray
    damping: np.ndarray
    friction: np.ndarray
    thresholds: dict
    false_alarms_per_hour: float
    samples: int
    duration_s: float
    rms_before_nm: np.ndarray
    rms_after_nm: np.ndarray
    torque_offset: np.ndarray | None = None
    spring_joints: tuple[str, ...] = ()
    spring_coefficients: np.ndarray | None = None
    rms_in_sample_nm: np.ndarray | None = None
    noise_nm: np.ndarray | None = None
    trials: int = 1
    folds: int = 0
    contact_alarms_per_hour: float | None = None
    link_prior_scale: float | None = None
    velocity_filter_s: float | None = None
    velocity_filter_costs_nm: dict | None = None
    loads: list | None = None

    _ARRAYS: ClassVar[tuple[str, ...]] = ("dynamic_parameters", "damping", "friction", "rms_before_nm",
                                          "rms_after_nm")
    _OPTIONAL_ARRAYS: ClassVar[tuple[str, ...]] = ("torque_offset", "spring_coefficients", "rms_in_sample_nm",
                                                   "noise_nm")

    def as_dict(self) -> dict:
        return {**{name: _jsonable(getattr(self, name)) for name in self._ARRAYS + self._OPTIONAL_ARRAYS},
                "spring_joints": list(self.spring_joints), "thresholds": _jsonable(self.thresholds),
                "false_alarms_per_hour": self.false_alarms_per_hour,
                "contact_alarms_per_hour": self.contact_alarms_per_hour, "samples": self.samples,
                "duration_s": self.duration_s, "trials": self.trials, "folds": self.folds,
                "link_prior_scale": self.link_prior_scale, "velocity_filter_s": self.velocity_filter_s,
                "velocity_filter_costs_nm": self.velocity_filter_costs_nm, "loads": self.loads}

    @classmethod
    def from_dict(cls, data: Mapping) -> "Calibration":
        """From :meth:`as_dict` (records written before offsets and springs existed load with none)."""
        try:
            arrays = {name: np.array(data[name], dtype=float) for name in cls._ARRAYS}
            optional = {name: None if data.get(name) is None else np.array(data[name], dtype=float)
                        for name in cls._OPTIONAL_ARRAYS}
            return cls(**arrays, **optional, thresholds=dict(data["thresholds"]),
                       false_alarms_per_hour=float(data["false_alarms_per_hour"]), samples=int(data["samples"]),
                       duration_s=float(data["duration_s"]), spring_joints=tuple(data.get("spring_joints", ())),
                       trials=int(data.get("trials", 1)), folds=int(data.get("folds", 0)),
                       contact_alarms_per_hour=None if data.get("contact_alarms_per_hour") is None else
                       float(data["contact_alarms_per_hour"]),
                       link_prior_scale=None if data.get("link_prior_scale") is None else float(data["link_prior_scale"]),
                       velocity_filter_s=None if data.get("velocity_filter_s") is None else float(data["velocity_filter_s"]),
                       velocity_filter_costs_nm=data.get("velocity_filter_costs_nm"), loads=data.get("loads"))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"calibration: invalid or incomplete calibration record ({err})") from err


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


class Detector(ABC):
    """Base class of all detectors. Subclasses set ``kind``, ``PARAMETERS`` and implement
    ``_restart`` (state from a first sample), ``_step`` (one well-formed sample),
    ``_calibration_scores`` and ``_thresholds_from_scores`` (thresholds from collision-free samples)."""

    kind: ClassVar[str]
    summary: ClassVar[str]
    PARAMETERS: ClassVar[dict[str, Parameter]]
    #: False for a detector that judges the arm at rest only (its decisions in motion are ``evaluated=False``)
    judges_motion: ClassVar[bool] = True

    def __init__(self, robot: Robot, **params: Any) -> None:
        if not isinstance(robot, Robot):
            raise InputError(f"robot: expected a torquewatch.Robot, got {type(robot).__name__}")
        spec = self.parameter_spec()
        unknown = sorted(set(params) - set(spec))
        if unknown:
            raise InputError(f"{', '.join(unknown)}: unknown parameter(s) of {self.kind}; "
                             f"known: {', '.join(sorted(spec))}")
        self._params = {name: p.default for name, p in spec.items()}
        for name, value in params.items():
            self._params[name] = spec[name].check(name, value)
        self._given = frozenset(params)  # what the user chose (calibration chooses the velocity filter otherwise)
        self._validate_params()
        self.nominal_robot = robot
        self._unloaded_robot = robot  # the model without the load in the hand
        self._robot = robot           # ... with it: the one every part of the detector predicts with
        self._payload: Payload | None = None
        #: the latest estimate adopted after an announcement of unknown mass (also one of no load), or None
        self.last_estimate: Payload | None = None
        self._payload_request: Any = _NO_REQUEST
        self._estimator: PayloadEstimator | None = None
        self._refiner: PayloadRefinement | None = None
        self._calibration: Calibration | None = None
        self._on_model_change()
        self._set_thresholds(self._default_thresholds())
        self.reset()

    # -- parameters --------------------------------------------------------------------------------
    @classmethod
    def parameter_spec(cls) -> dict[str, Parameter]:
        return {**cls.PARAMETERS, **COMMON_PARAMETERS}

    @property
    def params(self) -> dict[str, Any]:
        """The parameters in force (a copy)."""
        return dict(self._params)

    def _validate_params(self) -> None:
        """Cross-parameter checks (override)."""

    @property
    def robot(self) -> Robot:
        """The model the detector predicts with: the identified one after ``calibrate``, with the load in the hand
        (:attr:`payload`)."""
        return self._robot

    @property
    def calibration(self) -> Calibration | None:
        return self._calibration

    # -- state -----------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget all state (filters, particles, time); parameters, calibration and the payload stay (an estimate
        under way starts again at the next samples)."""
        self._t_prev: float | None = None
        self._restart_t: float | None = None
        self._started = False
        self._max_gap = float(self._params["max_gap"])
        self._drop_estimator()
        self._refiner = None
        self._diagnosis: AlarmDiagnosis | None = None
        self._last_external: np.ndarray | None = None
        self._watching = self._payload is not None

    #: A detector's compiled per-sample update, ``(sample, dt) -> Decision``, or None (the Python ``_step``); it
    #: returns None, changing nothing, when the sample holds a NaN or inf (the Python path then names the fault).
    _compiled_step = None

    def update(self, sample: Sample) -> Decision:
        """Decide for this sample only.

        Raises
        ------
        InputError
            Wrong joint count or types, or a field the detector needs is missing.
        """
        if not isinstance(sample, Sample):
            raise InputError(f"sample: expected a torquewatch.Sample, got {type(sample).__name__}")
        s = sample.checked(self._robot.nq)
        self._check_fields(s)
        t_prev = self._t_prev
        if self._payload_request is not _NO_REQUEST and t_prev is not None:
            self._apply_payload_request()
        compiled = self._compiled_step
        if compiled is not None and t_prev is not None:  # the compiled per-sample update (the common case)
            dt = s.t - t_prev
            if 0.0 < dt <= self._max_gap:  # False for a NaN time stamp
                decision = compiled(s, dt)
                if decision is not None:  # None: a NaN or inf value, the state untouched (named below)
                    self._t_prev = s.t
                    if decision.collision or self._watching:
                        decision = self._after_decision(s, decision)
                    self._last_external = decision.external_torque
                    return decision
        decision = self._python_update(s, t_prev)
        if decision.collision or self._watching:
            decision = self._after_decision(s, decision)
        self._last_external = decision.external_torque
        return decision

    def _python_update(self, s: Sample, t_prev: float | None) -> Decision:
        fault = s.fault()
        restart = False
        dt = math.nan if t_prev is None else s.t - t_prev
        if fault is None and t_prev is not None:
            if dt <= 0.0:
                fault = f"t: time did not advance ({s.t:.6f} s after {t_prev:.6f} s)"
            elif dt > self._params["max_gap"]:
                fault = f"t: gap of {dt:.3f} s between samples (max_gap {self._params['max_gap']} s)"
                restart = True
        if fault is not None:
            if restart:
                self._t_prev = s.t
                self._restart_from(s)
            fail_safe = bool(self._params["fail_safe"])
            return Decision(t=s.t, collision=fail_safe, score=math.nan, threshold=self.threshold, evaluated=False,
                            fault=fault, level=level_of(fail_safe, False))
        self._t_prev = s.t
        if t_prev is None:
            self._restart_from(s)
            return self._first_decision(s)
        return self._step(s, dt)

    def _restart_from(self, sample: Sample) -> None:
        self._restart(sample)
        self._restart_t = sample.t
        self._last_external = None
        self._drop_estimator()

    def _drop_estimator(self) -> None:
        """The state restarts: an estimate under way starts again (its filters are the detector's); an announced
        load's transition ends."""
        if isinstance(self._estimator, PayloadEstimator):
            self._payload_request = _ESTIMATE
        self._estimator = None

    # -- a load in the hand --------------------------------------------------------------------------
    @property
    def payload(self) -> Payload | None:
        """The load the model carries at the hand (announced, or estimated after ``set_payload(None)``), or None."""
        return self._payload

    @property
    def diagnosis_settle_s(self) -> float:
        """How long (s) after an alarm's onset its diagnosis starts fitting the residual: until then its cause is
        the default (``"contact"``; ``"model_mismatch"`` for an alarm from the first samples)."""
        return max(3.0 * self._estimate_time_constant(), DIAGNOSIS_SETTLE_S)

    @property
    def estimating_payload(self) -> bool:
        """True from an announcement of unknown mass until its estimate is adopted."""
        return isinstance(self._estimator, PayloadEstimator) or self._payload_request == _ESTIMATE

    def set_payload(self, mass_kg: float | None, com: np.ndarray | None = None) -> None:
        """Announce the load the hand carries: ``mass_kg`` kg at ``com`` (3,) m in the last link's frame (default:
        ``robot.tool_point``); 0 removes it; None (or NaN) asks the detector to estimate mass and centre of mass
        from ``payload_estimate_s`` s of samples once the load weighs on the hand (see :meth:`estimate_payload`).

        It takes effect at the next sample, in the model every part of the detector uses (gravity, dynamics, the
        contact filter), without a transient: the estimate of τ_ext is carried over as if the load came on with the
        announcement and then follows the new model. It does not change the decision of a collision under way
        (latching is the caller's). An announcement replaces the load before it: ``None`` estimates the whole load
        the hand now carries, the model holding none meanwhile."""
        if mass_kg is None or (isinstance(mass_kg, (float, np.floating)) and math.isnan(mass_kg)):
            if not self.can_estimate_payload:
                raise InputError(f"payload: {self.kind} cannot estimate a load; announce its mass")
            request: Any = _ESTIMATE
        else:
            try:
                mass = float(mass_kg)
            except (TypeError, ValueError) as err:
                raise InputError(f"mass_kg: expected a mass (kg) or None, got {mass_kg!r}") from err
            if not (math.isfinite(mass) and mass >= 0.0):
                raise InputError(f"mass_kg: expected a finite mass >= 0 kg (or None: estimate it), got {mass_kg!r}")
            where = self._unloaded_robot.tool_point if com is None else as_joint_vector(com, "com", 3)
            request = None if mass == 0.0 else Payload(mass, where, "announced")
        if self._t_prev is None and request is not _ESTIMATE:  # no state yet: at once
            self._put_payload(request)
        else:
            self._payload_request = request

    def estimate_payload(self) -> None:
        """``set_payload(None)``: estimate the load the hand now carries (m and m·c, the last link's gravity
        regressor) from ``payload_estimate_s`` s of samples, at rest or moving, and adopt it. The window starts when
        the load weighs on the hand (a fit of single samples finds 0.1 kg three samples in a row; an object may leave
        its support a second after the grasp is announced), at the latest ``payload_wait_s`` after the announcement;
        it leaves out the first 0.25 s (the lift). After it the estimate goes on learning from the samples below the
        contact level (:class:`~torquewatch.detect.payload.PayloadRefinement`).

        Meanwhile the collision level stays armed: it tests τ̂_ext less what the load being fitted explains, so a
        push stays visible except for its share along the three joint-torque directions a load at the hand can
        produce (a push down at the hand, which no detector can tell from a load); the drifting bias is frozen.
        The estimate (with its uncertainty) is :attr:`payload` after it and in ``Decision.payload``."""
        self.set_payload(None)

    #: False for a detector whose estimate of τ_ext cannot take an estimate's correction (``seed_pf``)
    can_estimate_payload: ClassVar[bool] = True

    def _load(self, payload: Payload | None) -> None:
        """Set the load and the model with it (no state carried over: see :meth:`_switch_load`)."""
        self._payload = payload
        self._robot = self._unloaded_robot if payload is None else \
            self._unloaded_robot.with_payload(payload.mass_kg, payload.com, name=f"{self._unloaded_robot.name} + load")

    def _put_payload(self, payload: Payload | None) -> None:
        """The load, at once, with no state to carry over (before the first sample, or right after a reset): as
        saved, with its source and uncertainty."""
        self._payload_request = _NO_REQUEST
        self._estimator = self._refiner = None
        self._load(payload)
        self._on_payload_change()
        self._watching = payload is not None

    def _switch_load(self, payload: Payload | None) -> None:
        """The load and the model with it, the state carried over from the old model to the new (within
        :meth:`_python_state`)."""
        old = self._robot
        self._load(payload)
        self._on_payload_change()
        self._carry_over(old, self._robot)

    def _apply_payload_request(self) -> None:
        """Before this sample: the announced load (or the start of an estimate) takes effect."""
        request, self._payload_request = self._payload_request, _NO_REQUEST
        old_load = self._payload
        self._refiner = None
        with self._python_state():
            self._switch_load(None if request is _ESTIMATE else request)
            if request is _ESTIMATE:
                start = self._last_external if self._last_external is not None else np.zeros(self._robot.nq)
                self._estimator = PayloadEstimator(
                    self._robot, self._t_prev, start, duration_s=self._params["payload_estimate_s"],
                    time_constant=self._estimate_time_constant(), noise=self._estimate_noise(),
                    max_mass=self._params["payload_max_kg"], wait_s=self._params["payload_wait_s"])
            else:
                change = (np.zeros(4) if request is None else request.parameters) - \
                    (np.zeros(4) if old_load is None else old_load.parameters)
                duration = self._params["payload_transition_s"]
                self._estimator = PayloadTransition(self._robot, self._t_prev, change, duration_s=duration,
                                                    noise=self._estimate_noise()) if duration > 0 else None
        self._watching = self._payload is not None or self._estimator is not None

    def _adopt_estimate(self) -> None:
        """The estimate's window is over: adopt the load it found, and take what it explains out of τ̂_ext."""
        estimator, self._estimator = self._estimator, None
        payload, _ = estimator.result()
        self.last_estimate = payload
        with self._python_state():
            self._switch_load(payload if payload.mass_kg > 0.0 else None)
            if payload.mass_kg > 0.0:  # no load found: the residual stays as it is
                self._shift_estimate(estimator.explained)
        if self._payload is not None:
            self._refiner = PayloadRefinement(self._robot, self._payload, estimator.last_t,
                                              time_constant=self._estimate_time_constant(),
                                              noise=self._estimate_noise(), max_mass=self._params["payload_max_kg"])
        self._watching = self._payload is not None

    def _refine_estimate(self) -> None:
        """Adopt the refinement of the estimated load (the refiner goes on from it)."""
        payload, explained = self._refiner.change()
        self.last_estimate = payload
        with self._python_state():
            self._switch_load(payload)
            self._shift_estimate(explained)

    def _after_decision(self, sample: Sample, decision: Decision) -> Decision:
        """The load's part of a decision: the estimate under way, the current load, an alarm's cause."""
        if self._estimator is not None and self._estimator.done:
            if isinstance(self._estimator, PayloadEstimator):
                self._adopt_estimate()
            else:  # an announced load's transition is over
                with self._python_state():
                    self._estimator = None
        usable = decision.fault is None and decision.external_torque is not None
        if self._refiner is not None and usable:
            self._refiner.add(sample, decision.external_torque, quiet=decision.level == "none")
            if self._refiner.due and decision.level == "none":
                self._refine_estimate()
        payload = self._payload
        diagnosis = self._diagnosis
        if diagnosis is None and decision.collision and usable:
            since = math.inf if self._restart_t is None else sample.t - self._restart_t
            diagnosis = self._diagnosis = AlarmDiagnosis(
                self._robot, sample.t, 1.0 / np.square(self._estimate_noise()), since_start_s=since,
                settle_s=self.diagnosis_settle_s, time_constant=self._estimate_time_constant(),
                start_estimate=self._last_external)
        if diagnosis is not None and usable:
            # the alarm's residual, while it lasts at either level (an alarm that flickers is one residual); forgotten
            # once the residual has been below the contact level for DIAGNOSIS_MEMORY_S
            if decision.level != "none":
                diagnosis.add(sample, decision.external_torque)
                diagnosis.quiet_since = None
            elif diagnosis.quiet_since is None:
                diagnosis.quiet_since = sample.t
            elif sample.t - diagnosis.quiet_since >= DIAGNOSIS_MEMORY_S:
                diagnosis = self._diagnosis = None
        self._watching = payload is not None or self._estimator is not None or diagnosis is not None
        if decision.collision and diagnosis is not None:
            return decision._replace(cause=diagnosis.cause,
                                     payload=diagnosis.payload if diagnosis.payload is not None else payload)
        return decision if decision.payload is payload else decision._replace(payload=payload)

    def _python_state(self):
        """A context in which the detector's state is in its Python form (override where a compiled update keeps it
        elsewhere): what payload changes edit."""
        return _NullContext()

    def _on_payload_change(self) -> None:
        """The load changed ``self.robot``'s dynamics (not its kinematics): rebuild what depends on them
        (override)."""

    def _carry_over(self, old: Robot, new: Robot) -> None:
        """The model changes from ``old`` to ``new`` before the next sample: edit the state so that the estimate of
        τ_ext continues without a jump, then follows the new model with the detector's own filter (override)."""

    def _shift_estimate(self, torque: np.ndarray) -> None:
        """Take ``torque`` (nq,) N·m out of the estimate of τ_ext (override)."""

    def _estimate_time_constant(self) -> float:
        """The time constant (s) of the detector's filter of τ_ext (0: none; override)."""
        return 0.0

    def _estimate_noise(self) -> np.ndarray:
        """Per-joint noise σ (nq,) N·m of the estimate of τ_ext: what a load's fit weighs joints by (override)."""
        return np.full(self.nominal_robot.nq, 0.5)

    def _check_fields(self, sample: Sample) -> None:
        """Raise InputError when a field this detector needs is missing (override)."""

    def _first_decision(self, sample: Sample) -> Decision:
        return Decision(t=sample.t, collision=False, score=math.nan, threshold=self.threshold, evaluated=False)

    @abstractmethod
    def _restart(self, sample: Sample) -> None:
        """Initialize the state from a (first, or first after a gap) well-formed sample."""

    @abstractmethod
    def _step(self, sample: Sample, dt: float) -> Decision:
        """Advance by one well-formed sample, ``dt`` s after the previous one."""

    def detection_rule(self, q: np.ndarray, *, rate_hz: float = 100.0) -> DetectionRule:
        """The collision level's :class:`DetectionRule` for a constant push at rest at ``q`` (nq,) rad, samples at
        ``rate_hz`` Hz (the sensitivity map, DESIGN §4)."""
        raise NotImplementedError(f"{self.kind}: no detection rule for the sensitivity map")

    # -- thresholds and calibration ------------------------------------------------------------------
    @property
    def threshold(self) -> float:
        """The score threshold (score > threshold is a collision)."""
        return self._threshold

    def _set_thresholds(self, thresholds: dict) -> None:
        self._thresholds = dict(thresholds)
        self._threshold = float(thresholds["threshold"])

    @abstractmethod
    def _default_thresholds(self) -> dict:
        """Thresholds before calibration, from the parameters."""

    @abstractmethod
    def _calibration_scores(self, log: SampleLog) -> np.ndarray:
        """The statistics the thresholds bound, for every sample of one collision-free trial (run from a
        reset state with the current model): (T,) or (T, k), NaN where not evaluated."""

    @abstractmethod
    def _thresholds_from_scores(self, values: np.ndarray, samples_per_hour: float, false_alarms_per_hour: float,
                                contact_alarms_per_hour: float) -> dict:
        """Thresholds of both levels from pooled :meth:`_calibration_scores` of collision-free data: the collision
        level for ``false_alarms_per_hour``, the contact level (``contact_`` keys) for ``contact_alarms_per_hour``,
        both by :func:`torquewatch.detect.calibration.threshold_for_rate`; the contact level is never above the
        collision level."""

    def _scores_over(self, trials: list[SampleLog]) -> np.ndarray:
        values = [self._calibration_scores(log) for log in trials]
        self.reset()
        return np.concatenate(values)

    def _use_model(self, robot: Robot) -> None:
        self._unloaded_robot = robot
        self._load(self._payload)
        self._on_model_change()
        self.reset()

    def calibrate(self, samples: SampleLog | Iterable[SampleLog] | Iterable[Sample],
                  false_alarms_per_hour: float = 0.1, *, contact_alarms_per_hour: float | None = None,
                  identify: bool = True, spring_joints: Iterable[str] | None = None,
                  torque_noise: float | np.ndarray | None = None) -> Calibration:
        """Learn from collision-free samples: identify the joint-torque model, then set both levels' thresholds.

        All or nothing: if it raises, the detector is exactly as it was (model, thresholds, calibration).

        Parameters
        ----------
        samples : SampleLog, a list of SampleLog (separate trials: filters restart at each), or an iterable
            of Sample. Collision-free data from the robot in use (rest and motion; the more poses the better);
            any sampling jitter, gaps longer than ``max_gap`` split a trial.
        false_alarms_per_hour : float
            Target rate of false alarm onsets (1/h) of the collision level (the one reactions act on).
        contact_alarms_per_hour : float
            Target rate of contact-level onsets (1/h) in collision-free operation (reported, not reacted to);
            at least ``false_alarms_per_hour`` (default: max(10, ``false_alarms_per_hour``)).
        identify : bool
            Identify link inertial parameters, joint friction, sensor offsets and parallel springs first
            (regularized least squares on Pinocchio's joint-torque regressor). With False, the nominal model
            is kept.
        spring_joints : names of the joints with a parallel spring (default: the robot's, Baxter: s1; ``()``
            for none)
        torque_noise : joint-torque noise std (N·m) to weigh the fit by (default: estimated from the data)

        Thresholds are chosen on data the identification did not fit: the trials (or blocks of a single
        trial) are split into cross-validation folds, each scored with a model identified on the others;
        the model kept is then identified on all the data. ``rms_after_nm`` is the out-of-fold error.
        """
        if contact_alarms_per_hour is None and isinstance(false_alarms_per_hour, (int, float)):
            contact_alarms_per_hour = max(10.0, float(false_alarms_per_hour))
        for name, rate in (("false_alarms_per_hour", false_alarms_per_hour),
                           ("contact_alarms_per_hour", contact_alarms_per_hour)):
            if not (isinstance(rate, (int, float)) and rate > 0 and math.isfinite(rate)):
                raise InputError(f"{name}: expected a positive rate, got {rate!r}")
        if contact_alarms_per_hour < false_alarms_per_hour:
            raise InputError(f"contact_alarms_per_hour: the contact level is the lower one: expected at least "
                             f"false_alarms_per_hour ({false_alarms_per_hour}), got {contact_alarms_per_hour}")
        saved = (self._unloaded_robot, self._thresholds, self._calibration, self._payload, dict(self._params))
        self._payload = None  # calibration data carry no load (a known one is taken out of them first)
        try:
            calibration = self._calibrate(samples, false_alarms_per_hour, contact_alarms_per_hour, identify=identify,
                                          spring_joints=spring_joints, torque_noise=torque_noise)
        except BaseException:
            self._unloaded_robot, thresholds, self._calibration, self._payload, self._params = saved
            self._load(self._payload)
            self._on_model_change()
            self._set_thresholds(thresholds)
            self.reset()
            raise
        self._payload = saved[3]
        self._use_model(self._unloaded_robot)
        return calibration

    def _calibrate(self, samples, false_alarms_per_hour: float, contact_alarms_per_hour: float, *, identify: bool,
                   spring_joints, torque_noise) -> Calibration:
        from .calibration import LINK_PRIOR_SCALE, as_trials, choose_link_prior, cross_validation_folds, \
            estimate_noise, identify_dynamics, model_rms_error, take_out_announced_loads

        trials = as_trials(samples, self.nominal_robot.nq)
        nominal = self.nominal_robot if spring_joints is None else \
            self.nominal_robot.with_spring_joints(tuple(spring_joints))
        # the loads the data's announcements name come out of the measured torques: the model is of the arm alone
        trials, loads = take_out_announced_loads(nominal, trials, max_gap=self._params["max_gap"],
                                                 torque_noise=torque_noise)
        max_gap = self._params["max_gap"]
        folds = cross_validation_folds(trials) if identify else [(trials, trials)]
        link_prior = LINK_PRIOR_SCALE
        if identify:
            link_prior, fold_robots, rms_after = choose_link_prior(nominal, folds, torque_noise=torque_noise,
                                                                   max_gap=max_gap)
        else:
            fold_robots, rms_after = [nominal], model_rms_error(nominal, trials, max_gap=max_gap)
        held_duration = sum(log.duration for _, held in folds for log in held)

        def held_out_values() -> np.ndarray:
            values = []
            for robot, (fit, held) in zip(fold_robots, folds):
                self._use_model(robot)
                values.append(self._scores_over(held))
            return np.concatenate(values)

        def rate_of(values: np.ndarray) -> float:
            evaluated = np.isfinite(values).all(axis=1) if values.ndim == 2 else np.isfinite(values)
            return max(int(evaluated.sum()), 1) / (max(held_duration, 1e-9) / 3600.0)

        velocity_filter_costs = None
        if identify and "velocity_filter" in self._params and "velocity_filter" not in self._given:
            # the velocity low-pass from the data: each candidate's collision level on the held-out folds, by the
            # force it needs at a pose of the data (the geometric mean over joints of the per-joint torque it takes)
            pose = np.median(np.concatenate([log.q for log in trials]), axis=0)
            velocity_filter_costs = {}
            for candidate in VELOCITY_FILTER_CANDIDATES_S:
                self._params["velocity_filter"] = candidate
                values = held_out_values()
                self._set_thresholds(self._thresholds_from_scores(values, rate_of(values), false_alarms_per_hour,
                                                                  contact_alarms_per_hour))
                rule = self.detection_rule(pose)
                velocity_filter_costs[candidate] = float(np.exp(np.mean(np.log(rule.scale * rule.level))))
            none = velocity_filter_costs[0.0]
            best = min(velocity_filter_costs, key=velocity_filter_costs.get)
            # a filter only where it lowers the collision level by more than VELOCITY_FILTER_GAIN: none by default
            self._params["velocity_filter"] = best if velocity_filter_costs[best] < (1.0 - VELOCITY_FILTER_GAIN) * none \
                else 0.0
        held_values = [held_out_values()]
        if identify:
            identified = identify_dynamics(nominal, trials, torque_noise=torque_noise, max_gap=max_gap,
                                           link_prior_scale=link_prior)
            robot, rms_before, rms_in, noise = (identified.robot, identified.rms_before_nm,
                                                identified.rms_after_nm, identified.noise_nm)
        else:
            robot = nominal
            rms_before = rms_in = model_rms_error(robot, trials, max_gap=max_gap)
            noise = estimate_noise(trials, max_gap=max_gap)
        values = np.concatenate(held_values)
        duration = sum(log.duration for log in trials)
        samples_per_hour = rate_of(values)
        self._use_model(robot)
        if identify:  # the kept model on its own trials too: the thresholds hold there as well
            values = np.concatenate([values, self._scores_over(trials)])
        thresholds = self._thresholds_from_scores(values, samples_per_hour, false_alarms_per_hour,
                                                  contact_alarms_per_hour)
        self._set_thresholds(thresholds)
        self._calibration = Calibration(
            dynamic_parameters=robot.dynamic_parameters(), damping=robot.damping.copy(),
            friction=robot.friction.copy(), torque_offset=robot.torque_offset.copy(),
            spring_joints=tuple(robot.joint_names[j] for j in robot.spring_joints),
            spring_coefficients=robot.spring_coefficients.copy(), thresholds=thresholds,
            false_alarms_per_hour=false_alarms_per_hour, contact_alarms_per_hour=contact_alarms_per_hour,
            samples=sum(len(log) for log in trials),
            duration_s=duration, rms_before_nm=rms_before, rms_after_nm=rms_after, rms_in_sample_nm=rms_in,
            noise_nm=noise, trials=len(trials), folds=len(folds) if identify else 0,
            link_prior_scale=link_prior if identify else None,
            velocity_filter_s=self._params.get("velocity_filter"),
            velocity_filter_costs_nm=None if velocity_filter_costs is None else
            {f"{k:g}": v for k, v in velocity_filter_costs.items()}, loads=loads or None)
        self.reset()
        return self._calibration

    def _on_model_change(self) -> None:
        """Called when the prediction model changes (calibration, load); override to rebuild caches."""

    def run(self, log: SampleLog) -> list[Decision]:
        """The decisions for every sample of ``log``, from a reset state (the state is reset again after), with the
        log's payload announcements made as they came (each before the first sample at or after its time). The
        payload in force before the run is in force again after it."""
        self.reset()
        saved = self._payload
        pending = list(log.announcements)
        decisions = []
        for s in log.samples():
            while pending and pending[0].t <= s.t:
                self.announce(pending.pop(0))
            decisions.append(self.update(s))
        self.reset()
        if log.announcements:
            self._put_payload(saved)
        return decisions

    def announce(self, announcement) -> None:
        """:meth:`set_payload` from a :class:`torquewatch.PayloadAnnouncement` (NaN mass: estimate it)."""
        self.set_payload(None if announcement.unknown else announcement.mass_kg,
                         None if announcement.com is None else np.array(announcement.com))

    # -- configuration ----------------------------------------------------------------------------------
    def config(self) -> dict:
        """A JSON-able description: kind, parameters, calibration (model and thresholds)."""
        return {"kind": self.kind, "robot": self.nominal_robot.name, "params": _jsonable(self._params),
                "params_given": sorted(self._given),
                "calibration": None if self._calibration is None else self._calibration.as_dict(),
                "payload": None if self._payload is None else self._payload.as_dict()}

    def save(self, path: str | Path) -> None:
        """Write :meth:`config` as JSON."""
        Path(path).write_text(json.dumps(self.config(), indent=2))

    def _apply_calibration(self, calibration: Calibration) -> None:
        nq = self.nominal_robot.nq
        if calibration.dynamic_parameters.shape != (nq, 10):
            raise InputError(f"calibration: dynamic_parameters for {calibration.dynamic_parameters.shape[0]} "
                             f"links, the robot has {nq}")
        nominal = self.nominal_robot
        if calibration.spring_joints or nominal.spring_joints:
            nominal = nominal.with_spring_joints(calibration.spring_joints)
        springs = calibration.spring_coefficients
        self._unloaded_robot = nominal.with_dynamic_parameters(
            calibration.dynamic_parameters, damping=calibration.damping, friction=calibration.friction,
            torque_offset=calibration.torque_offset,
            spring_coefficients=None if springs is None else springs.reshape(len(nominal.spring_joints),
                                                                               SPRING_BASIS_SIZE),
            name=f"{nominal.name} (identified)")
        self._load(self._payload)
        self._on_model_change()
        self._set_thresholds(calibration.thresholds)
        self._calibration = calibration
        self.reset()

    def __repr__(self) -> str:
        state = "calibrated" if self._calibration else "uncalibrated"
        if self._payload is not None:
            state += f", payload {self._payload.mass_kg:.3g} kg"
        return (f"{type(self).__name__}(kind={self.kind!r}, robot={self.nominal_robot.name!r}, {state}, "
                f"threshold={self.threshold:.4g})")


class _NullContext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc) -> None:
        return None
