"""A load in the hand: announced, estimated, and told apart from a push (DESIGN §4, Haddadin et al. 2017's
classification step).

A point load of mass m at c (m, the last link's frame) weighs on the arm with the force m g at p = o + R c (o, R
the last link's origin and rotation): the external joint torque

    τ_load = J_vᵀ g m + J_ωᵀ ((R m c) × g) = A(q) θ,    θ = [m, m c_x, m c_y, m c_z]

(``load_regressor``: the last link's gravity regressor, four of its ten parameters). Its signature: a force along
gravity, fixed in the hand's frame as the arm moves. A collision is a transient anywhere.

* :class:`LoadFit` solves for θ by weighted least squares on τ̂_ext, with a prior that keeps the centre of mass at
  the tool point along the directions the poses seen cannot fix (one pose fixes m and the two components of c across
  gravity; a change of orientation fixes the third).
* :class:`PayloadEstimator` is the detector's estimate after an announcement of unknown mass
  (``Detector.set_payload(None)``): the detector's own filter of τ̂_ext applied to A(q), so the fit follows the
  estimate as it rises; meanwhile the collision level tests τ̂_ext less what the fit explains (never blind: a push
  stays visible except along the three directions of joint torque the load itself can produce).
* :class:`AlarmDiagnosis` names an alarm's cause: ``"payload"`` when a load at the hand explains its residual at
  every pose since the onset, ``"model_mismatch"`` when it was there from the detector's first samples and no load
  explains it, else ``"contact"``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..model import Robot
from ..samples import InputError

__all__ = ["Payload", "estimate_payload_in", "load_regressor", "LoadFit", "PayloadEstimator", "PayloadRefinement", "PayloadTransition",
           "AlarmDiagnosis", "CAUSES",
           "COM_PRIOR_M", "explain_cause"]

#: The causes an alarm is diagnosed with (``Decision.cause``).
CAUSES = ("contact", "payload", "model_mismatch")
#: Prior spread (m) of a load's centre of mass about the tool point, per axis (a load in the hand is held a few cm
#: from it): where the poses seen do not fix it, the fit keeps it there.
COM_PRIOR_M = 0.05
#: A centre-of-mass component counts as fixed by the data when its posterior spread is below this share of the prior.
COM_FIXED_FRACTION = 0.5
#: An alarm whose onset comes this soon (s) after the detector's (re)start is "there from the first sample".
MISMATCH_ONSET_S = 0.5
#: An alarm's diagnosis goes on through this long (s) below the contact level (an alarm that flickers is one residual).
DIAGNOSIS_MEMORY_S = 1.0
#: After an announcement of unknown mass the load is taken to be in the hand once a fit of each sample alone weighs at
#: least this (kg) ...
LOAD_ON_KG = 0.1
#: ... this many samples in a row.
LOAD_ON_SAMPLES = 3
#: While an estimate's window lasts, the fit's torque is scaled per sample by at most this (a load still settling).
LOAD_SCALE_MAX = 2.0
#: An estimated load goes on being refined from the quiet samples of about this long (s) ...
REFINE_WINDOW_S = 10.0
#: ... its refinement adopted this often (s).
REFINE_EVERY_S = 1.0
#: The diagnosis leaves out at least this long (s) after an alarm's onset: a load still coming onto the hand as it
#: is lifted off its support (and the arm's servo taking it up).
DIAGNOSIS_SETTLE_S = 0.15
#: The diagnosis fits the residual of about this long (s) before (an exponential window).
DIAGNOSIS_WINDOW_S = 1.0
#: A load explains an alarm's residual when the fit leaves at most this share of its weighted energy ...
PAYLOAD_UNEXPLAINED_MAX = 0.1
#: ... or, for a residual near the noise, at most this share when what it leaves is at most this many times the
#: noise the weights assume (per degree of freedom) ...
PAYLOAD_WEAK_UNEXPLAINED_MAX = 0.3
PAYLOAD_NOISE_LEFT_MAX = 3.0
#: ... it weighs at least this (kg) (a load pulls down: a negative mass is a push up) ...
PAYLOAD_MIN_KG = 0.05
#: ... and its centre of mass is within this (m) of the tool point: in the hand (a push across gravity at the hand can
#: look like a weight with a lever of a metre or more).
PAYLOAD_COM_MAX_M = 0.15


@dataclass(frozen=True)
class Payload:
    """A load at the hand: ``mass_kg`` kg at ``com`` (3,) m in the last link's frame.

    ``source``: ``"announced"`` (``set_payload``), ``"estimated"`` (after ``set_payload(None)``), or ``"diagnosed"``
    (an unannounced load that explains an alarm: ``Decision.payload`` when ``cause == "payload"``; not adopted).
    ``mass_std_kg`` and ``com_std_m`` (3,) are the estimate's 1-σ uncertainty (0 when announced); ``com_fixed``
    says which components of ``com`` the poses seen fixed (the others stay at the tool point). ``t``: the sample
    time (s) it was adopted or diagnosed at."""

    mass_kg: float
    com: np.ndarray
    source: str = "announced"
    mass_std_kg: float = 0.0
    com_std_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    com_fixed: tuple[bool, bool, bool] = (True, True, True)
    t: float | None = None

    def __post_init__(self) -> None:
        com = np.array(self.com, dtype=float)
        com.setflags(write=False)
        object.__setattr__(self, "com", com)
        std = np.array(self.com_std_m, dtype=float)
        std.setflags(write=False)
        object.__setattr__(self, "com_std_m", std)

    @property
    def parameters(self) -> np.ndarray:
        """θ = [m, m c] (4,) kg, kg·m."""
        return np.concatenate([[self.mass_kg], self.mass_kg * self.com])

    def as_dict(self) -> dict:
        return {"mass_kg": self.mass_kg, "com_m": self.com.tolist(), "source": self.source,
                "mass_std_kg": self.mass_std_kg, "com_std_m": self.com_std_m.tolist(), "com_fixed": list(self.com_fixed),
                "t": self.t}

    @classmethod
    def from_dict(cls, data: dict) -> "Payload":
        try:
            return cls(float(data["mass_kg"]), np.array(data["com_m"], dtype=float), str(data.get("source", "announced")),
                       float(data.get("mass_std_kg", 0.0)), np.array(data.get("com_std_m", [0.0] * 3), dtype=float),
                       tuple(bool(v) for v in data.get("com_fixed", (True,) * 3)),
                       None if data.get("t") is None else float(data["t"]))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"payload: invalid payload record ({err})") from err

    def describe(self) -> str:
        """One line: mass ± σ and the centre of mass (cm), the components the data did not fix marked."""
        com = ", ".join(f"{100 * v:.1f}" + ("" if fixed else "*") for v, fixed in zip(self.com, self.com_fixed))
        spread = f" ± {self.mass_std_kg:.2f}" if self.mass_std_kg > 0 else ""
        note = " (*: not fixed by the poses seen, kept near the tool point)" if not all(self.com_fixed) else ""
        return f"{self.mass_kg:.2f}{spread} kg at ({com}) cm, last link's frame{note}"


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def load_regressor(robot: Robot, q: np.ndarray, qd: np.ndarray | None = None,
                   qdd: np.ndarray | None = None) -> np.ndarray:
    """A(q, q̇, q̈) (nq, 4): the external joint torque (N·m) a point load θ = [m, m c] (kg, kg·m; c in the last link's
    frame) causes, τ_load = A θ. q (nq,) rad finite float64 (the per-sample path: not checked).

    At rest (q̇, q̈ None) its weight alone. In motion also its inertia: the force on the hand m (g − a_p),
    a_p = a_o + α × r + ω × (ω × r) (r = R c), its moment r × m (g − a_p) about the link origin o, whose part of
    second order in c (the load's rotational inertia about o) is taken at the tool point: exact for a load there,
    off by m |c − tool point| |c| |α| otherwise (about 0.01 N·m for 2 kg 3 cm off at 1 rad/s²)."""
    g = robot.gravity_vector
    regressor = np.empty((robot.nq, 4))
    if qd is None or qdd is None:
        rotation, _, jacobian = robot.link_frames(q)
        linear, angular = jacobian[-1, :3], jacobian[-1, 3:]
        regressor[:, 0] = linear.T @ g
        regressor[:, 1:] = -angular.T @ (_skew(g) @ rotation[-1])  # (R m c) × g = −[g]× R (m c)
        return regressor
    _, _, jacobian = robot.link_frames(q)
    linear, angular = jacobian[-1, :3], jacobian[-1, 3:]
    rotation, omega, alpha, acceleration = robot.link_motion(q, qd, qdd, robot.link_names[-1])
    pull = g - acceleration
    skew_omega = _skew(omega)
    # the load's own rotational inertia about o, m (|r|² E − r rᵀ), with r at the tool point (its second order in
    # c − tool point left out): its moment −(I α + ω × I ω) is linear in m
    r = rotation @ robot.tool_point
    inertia = (r @ r) * np.eye(3) - np.outer(r, r)
    regressor[:, 0] = linear.T @ pull - angular.T @ (inertia @ alpha + np.cross(omega, inertia @ omega))
    regressor[:, 1:] = (linear.T @ (-_skew(alpha) - skew_omega @ skew_omega) - angular.T @ _skew(pull)) @ rotation
    return regressor


class _Derivative:
    """q̇ (the measured one, else differences of q) and its difference for q̈, low-passed over ``time_constant`` s
    (5 ms: a longer lag than the detector's own filter misses the arm's sway as a heavy load comes on), per sample."""

    def __init__(self, time_constant: float = 0.005) -> None:
        self.time_constant = time_constant
        self.q = self.qd = None
        self.qdd: np.ndarray | None = None

    def step(self, q: np.ndarray, qd: np.ndarray | None, dt: float) -> tuple[np.ndarray, np.ndarray]:
        if qd is None:
            qd = np.zeros_like(q) if self.q is None or not dt > 0 else (q - self.q) / dt
        if self.qd is None or not dt > 0:
            qdd = np.zeros_like(q)
        else:
            raw = (qd - self.qd) / dt
            a = 1.0 - math.exp(-dt / self.time_constant)
            qdd = raw if self.qdd is None else self.qdd + a * (raw - self.qdd)
        self.q, self.qd, self.qdd = q.copy(), qd.copy(), qdd
        return qd, qdd


class LoadFit:
    """Weighted least squares of τ̂_ext ≈ A θ accumulated over samples (the normal equations), solved with the
    prior m (c − tool point) ~ N(0, (m · COM_PRIOR_M)²) per axis. ``weights`` (nq,) 1/N·m²: the estimate's
    inverse noise variance per joint."""

    def __init__(self, tool_point: np.ndarray, weights: np.ndarray, *, correlation: float = 1.0,
                 prior_mass: float | None = None) -> None:
        self.weights = np.asarray(weights, dtype=float)
        self.correlation = float(correlation)  # variance inflation of successive, correlated samples
        #: the mass the prior's spread scales with (None: the fitted one; a refinement fits a change of load)
        self.prior_mass = prior_mass
        self.normal = np.zeros((4, 4))
        self.moment = np.zeros(4)
        self.energy = 0.0
        self.count = 0
        self.centre_prior_on(tool_point)

    def centre_prior_on(self, point: np.ndarray) -> None:
        """The prior keeps the centre of mass at ``point`` (3,) m where the data do not fix it."""
        self.tool_point = np.asarray(point, dtype=float)
        # θ = T φ with φ = [m, μ], μ = m (c − point): the prior is on μ alone
        self._transform = np.eye(4)
        self._transform[1:, 0] = self.tool_point

    def shift(self, change: np.ndarray) -> None:
        """The samples so far, as they would read with the load ``change`` θ (4,) taken out of τ̂_ext."""
        self.energy += -2.0 * change @ self.moment + change @ self.normal @ change
        self.moment = self.moment - self.normal @ change

    def forget(self, keep: float) -> None:
        """Weigh the samples so far by ``keep`` (0..1): an exponential window."""
        self.normal *= keep
        self.moment *= keep
        self.energy *= keep
        self.count *= keep

    def add(self, regressor: np.ndarray, external: np.ndarray) -> None:
        """One sample: A (nq, 4) and τ̂_ext (nq,) N·m."""
        weighted = regressor * self.weights[:, None]
        self.normal += regressor.T @ weighted
        self.moment += weighted.T @ external
        self.energy += float(external @ (self.weights * external))
        self.count += 1

    def solve(self, *, max_mass: float = math.inf) -> tuple[np.ndarray, np.ndarray, float]:
        """(θ (4,), its covariance (4, 4) in φ = [m, μ] coordinates, the share of the weighted energy left
        unexplained). The mass is clipped to [−max_mass, max_mass]."""
        t = self._transform
        normal = t.T @ self.normal @ t
        moment = t.T @ self.moment
        phi = np.zeros(4)
        precision = normal.copy()
        for _ in range(2):  # the prior's scale follows the mass (twice: from the first solve's mass)
            mass = abs(phi[0]) if self.prior_mass is None else self.prior_mass
            scale = max(mass, 0.1) * COM_PRIOR_M
            precision = normal + np.diag([1e-9, 1.0, 1.0, 1.0]) / scale**2
            phi = np.linalg.solve(precision, moment)
        if abs(phi[0]) > max_mass:  # clipped: the centre of mass for that mass
            phi[0] = math.copysign(max_mass, phi[0])
            sub = precision[1:, 1:]
            phi[1:] = np.linalg.solve(sub, moment[1:] - precision[1:, 0] * phi[0])
        # energy left: ‖y − A θ‖²_W = yᵀWy − 2 θᵀ b + θᵀ N θ
        left = max(self.energy - 2.0 * phi @ moment + phi @ normal @ phi, 0.0)
        unexplained = left / self.energy if self.energy > 0 else 1.0
        # the spread the fit leaves, where it exceeds the noise the weights assume (what the load model misses: its
        # second-order terms, the arm's model error) widens the uncertainty as much
        dof = max(self.count * len(self.weights) - 4.0, 1.0)
        covariance = np.linalg.inv(precision) * self.correlation * max(1.0, left / dof)
        return t @ phi, covariance, unexplained

    def payload(self, *, source: str, t: float | None, max_mass: float = math.inf,
                solved: tuple[np.ndarray, np.ndarray, float] | None = None) -> tuple[Payload, float]:
        """The fitted load as a :class:`Payload` (with its uncertainty) and the share left unexplained. Along the
        directions of the centre of mass the data leave uncertain (a posterior spread of more than
        :data:`COM_FIXED_FRACTION` of the prior's) it stays at the prior's centre (the tool point): a load seen in
        one orientation of the hand says nothing of its centre of mass along gravity."""
        theta, covariance, unexplained = self.solve(max_mass=max_mass) if solved is None else solved
        mass = float(theta[0])
        safe = mass if abs(mass) > 1e-6 else 1e-6
        if abs(mass) <= 1e-6:
            com, com_std = self.tool_point.copy(), np.full(3, COM_PRIOR_M)
        else:
            offset = theta[1:] / safe - self.tool_point
            spread, directions = np.linalg.eigh(covariance[1:, 1:] / safe**2)
            loose = np.sqrt(np.maximum(spread, 0.0)) >= COM_FIXED_FRACTION * COM_PRIOR_M
            for k in np.flatnonzero(loose):
                offset = offset - (directions[:, k] @ offset) * directions[:, k]
            com = self.tool_point + offset
            com_std = np.sqrt(np.maximum(np.diag(covariance)[1:], 0.0)) / abs(safe)
        fixed = tuple(bool(s < COM_FIXED_FRACTION * COM_PRIOR_M) for s in com_std)
        return Payload(mass, com, source, float(math.sqrt(max(covariance[0, 0], 0.0))), com_std, fixed, t), unexplained


#: the load regressor is computed at most this often (s): every sample up to 100 Hz, every tenth at Franka's 1 kHz
#: (a load's torque changes with the arm's pose, slowly next to a sample; the fits take 100 samples a second)
REGRESSOR_PERIOD_S = 0.0099


class _FilteredRegressor:
    """A(q, q̇, q̈) per sample (:func:`load_regressor`, q̈ from :class:`_Derivative`) through the detector's own
    first-order filter of τ̂_ext (``time_constant`` s; 0: none), from zero at the start, and that filter's decay
    since the start (what τ̂_ext held then is that much of it now)."""

    def __init__(self, robot: Robot, time_constant: float) -> None:
        self.robot = robot
        self.time_constant = float(time_constant)
        self.value = np.zeros((robot.nq, 4))
        self.decay = 1.0
        self._derivative = _Derivative()
        self._held: np.ndarray | None = None  # A of the last sample it was computed at
        self._since = 0.0                     # s since then
        #: whether this step computed A anew (at most every REGRESSOR_PERIOD_S: the fits take only those samples)
        self.fresh = False

    def step(self, sample, dt: float) -> np.ndarray:
        """This sample's filtered regressor (nq, 4), ``dt`` s after the previous (NaN: the first). A itself is
        computed at most every :data:`REGRESSOR_PERIOD_S` (every sample up to 100 Hz) and held in between."""
        if self._held is None or not dt > 0.0 or self._since + dt >= REGRESSOR_PERIOD_S:
            step = dt if self._held is None or not dt > 0.0 else self._since + dt
            qd, qdd = self._derivative.step(sample.q, sample.qd, step)
            self._held = load_regressor(self.robot, sample.q, qd, qdd)
            self._since, self.fresh = 0.0, True
        else:
            self._since += dt
            self.fresh = False
        regressor = self._held
        if self.time_constant <= 0.0:
            self.value, self.decay = regressor, 0.0
        elif dt > 0.0:
            keep = math.exp(-dt / self.time_constant)
            self.value = keep * self.value + (1.0 - keep) * regressor
            self.decay *= keep
        return self.value


class PayloadEstimator:
    """The estimate of a load announced as unknown, over ``duration_s`` s of samples from its start.

    The detector's estimate of τ_ext is (for a τ_ext that starts at the window) its own first-order filter of
    τ_ext, time constant ``time_constant`` s (0: none), plus what it held at the start decaying with that filter:
    τ̂_k ≈ d_k τ̂_0 + Ã_k θ, with Ã the same filter of A(q) from zero and d_k its decay since the start. The fit
    regresses τ̂_k − d_k τ̂_0 on Ã_k. :meth:`add` returns the torque the fit explains at this sample (subtracted
    from τ̂_ext for the collision test while the window lasts)."""

    def __init__(self, robot: Robot, start_t: float, start_estimate: np.ndarray, *, duration_s: float,
                 time_constant: float, noise: np.ndarray, max_mass: float, wait_s: float = 5.0) -> None:
        self.robot = robot
        self.start_t = float(start_t)
        self.duration_s = float(duration_s)
        self.time_constant = float(time_constant)
        self.max_mass = float(max_mass)
        self._start_estimate = np.array(start_estimate, dtype=float)
        self._regressor = _FilteredRegressor(robot, time_constant)
        self.fit = LoadFit(robot.tool_point, 1.0 / np.square(noise))
        self.last_t = self.start_t
        self.explained = np.zeros(robot.nq)
        #: the window's clock starts when the load weighs on the hand (LOAD_ON_KG for LOAD_ON_SAMPLES samples: a
        #: program announces at the grasp, and the object may leave its support a second later), at the latest
        #: ``wait_s`` s after the announcement ...
        self.load_t: float | None = None
        self.wait_s = float(wait_s)
        self._weighing = 0
        #: ... the fit leaves out its first this long (s): the lift, the load still coming onto the hand (meanwhile the
        #: collision level tests what a fit of each sample alone leaves) ...
        self.settle_s = min(DIAGNOSIS_SETTLE_S + 0.1, 0.5 * self.duration_s)
        #: ... and forgets with this time constant (s) (0: never)
        self.forget_s = 0.0
        self._theta: np.ndarray | None = None  # the fit of the last sample whose regressor was computed

    def add(self, sample, external: np.ndarray, dt: float) -> np.ndarray:
        """This sample's (:class:`torquewatch.Sample`) τ̂_ext (nq,) N·m, ``dt`` s after the previous: the torque the
        fit explains."""
        t = sample.t
        filtered = self._regressor.step(sample, dt)
        carried = self._regressor.decay * self._start_estimate
        target = external - carried
        self.last_t = float(t)
        fresh = self._regressor.fresh
        if self.load_t is None or t - self.load_t < self.settle_s:
            # before the load is in the hand and while it is lifted: any load, sample by sample (not fitted)
            if fresh or self._theta is None:
                single = LoadFit(self.fit.tool_point, self.fit.weights)
                single.add(filtered, target)
                self._theta, _, _ = single.solve(max_mass=self.max_mass)
            theta = self._theta
            self.explained = carried + filtered @ theta
            if self.load_t is None and fresh:  # in the hand once it weighs for LOAD_ON_SAMPLES samples in a row
                self._weighing = self._weighing + 1 if theta[0] >= LOAD_ON_KG else 0
            if self.load_t is None and (self._weighing >= LOAD_ON_SAMPLES or t - self.start_t >= self.wait_s):
                self.load_t = float(t)
                self._theta = None
            return self.explained
        if self.forget_s > 0.0:
            self.fit.forget(math.exp(-dt / self.forget_s))
        if fresh or self._theta is None:
            self.fit.add(filtered, target)
            self._theta, _, _ = self.fit.solve(max_mass=self.max_mass)
        theta = self._theta
        # the load may still be settling in the hand: the fit's torque, scaled per sample by up to LOAD_SCALE_MAX (a
        # fit that finds no load explains nothing)
        if theta[0] >= LOAD_ON_KG:
            self.explained = carried + _projection(filtered @ theta, target, self.fit.weights, 0.0, LOAD_SCALE_MAX)
        else:
            self.explained = carried + filtered @ theta
        return self.explained

    @property
    def done(self) -> bool:
        return self.load_t is not None and self.last_t - self.load_t >= self.duration_s - 1e-9

    def result(self) -> tuple[Payload, float]:
        """The estimated load (the correlation of successive samples in its uncertainty) and the share of the
        estimate's energy it leaves unexplained."""
        if self.fit.count == 0:  # no load came onto the hand within wait_s
            return Payload(0.0, self.robot.tool_point, "estimated", 0.0, np.full(3, COM_PRIOR_M), (False,) * 3,
                           self.last_t), 1.0
        span = min(self.last_t - self.load_t, self.forget_s if self.forget_s > 0 else math.inf)
        n_independent = max(1.0, span / max(2.0 * self.time_constant, 1e-3))
        self.fit.correlation = max(1.0, self.fit.count / n_independent)
        return self.fit.payload(source="estimated", t=self.last_t, max_mass=self.max_mass)


class PayloadRefinement:
    """After an estimated load is adopted, what the estimate could not see (the centre of mass along gravity during
    its window, which other orientations of the hand show) is what τ̂_ext keeps while nothing touches the arm. Fitted
    on the samples below the contact level (the detector's filter of A, an exponential window of
    :data:`REFINE_WINDOW_S`), the change is adopted every :data:`REFINE_EVERY_S` s: the load estimate goes on
    learning, as the drifting bias does, from quiet samples only (a push at the contact level or above never
    enters it)."""

    def __init__(self, robot: Robot, payload: Payload, start_t: float, *, time_constant: float, noise: np.ndarray,
                 max_mass: float) -> None:
        self.payload = payload
        self.max_mass = float(max_mass)
        self.fit = LoadFit(payload.com, 1.0 / np.square(noise), prior_mass=payload.mass_kg)
        self._regressor = _FilteredRegressor(robot, time_constant)
        self.last_t = float(start_t)
        self.adopted_t = float(start_t)
        self._last_fit_t: float | None = None

    def add(self, sample, external: np.ndarray, *, quiet: bool) -> None:
        """One sample's τ̂_ext (nq,) N·m; ``quiet``: below the contact level (only those are fitted)."""
        dt = sample.t - self.last_t
        self.last_t = float(sample.t)
        filtered = self._regressor.step(sample, dt)
        if quiet and dt > 0.0 and self._regressor.fresh:
            since = sample.t - (self._last_fit_t if self._last_fit_t is not None else sample.t - dt)
            self._last_fit_t = float(sample.t)
            self.fit.forget(math.exp(-since / REFINE_WINDOW_S))
            self.fit.add(filtered, external)

    @property
    def due(self) -> bool:
        return self.last_t - self.adopted_t >= REFINE_EVERY_S and self.fit.count >= 10

    def change(self) -> tuple[Payload, np.ndarray]:
        """The refined load and the torque (nq,) N·m the change explains in τ̂_ext now; the fit goes on from it."""
        delta, covariance, _ = self.fit.solve(max_mass=self.max_mass)
        theta = self.payload.parameters + delta
        mass = min(max(float(theta[0]), 1e-3), self.max_mass)
        com = theta[1:] / mass
        std = np.sqrt(np.maximum(np.diag(covariance)[1:], 0.0)) / mass
        fixed = tuple(bool(a or s < COM_FIXED_FRACTION * COM_PRIOR_M) for a, s in zip(self.payload.com_fixed, std))
        self.payload = Payload(mass, com, "estimated", self.payload.mass_std_kg, np.minimum(self.payload.com_std_m, std),
                               fixed, self.last_t)
        explained = self._regressor.value @ delta
        self.fit.shift(delta)
        self.fit.centre_prior_on(com)
        self.fit.prior_mass = mass
        self.adopted_t = self.last_t
        return self.payload, explained


def _projection(direction: np.ndarray, target: np.ndarray, weights: np.ndarray, low: float,
                high: float) -> np.ndarray:
    """s · direction, s ∈ [low, high] the weighted least-squares scale of ``direction`` (nq,) that fits ``target``."""
    norm = float(direction @ (weights * direction))
    if norm <= 0.0:
        return np.zeros_like(direction)
    scale = min(max(float(direction @ (weights * target)) / norm, low), high)
    return scale * direction


class PayloadTransition:
    """An announced change of load θ → θ + Δθ takes effect in the model at once; the load itself comes onto (or off)
    the hand as the object is lifted (or set down), before or after the announcement. For ``duration_s`` s the
    part of τ̂_ext along the change's own torque A(q, q̇, q̈) Δθ (its share s ∈ [−1, 1], fitted per sample) is what the
    transition explains (subtracted for the collision test): a push along it is hidden that long, none other."""

    def __init__(self, robot: Robot, start_t: float, change: np.ndarray, *, duration_s: float,
                 noise: np.ndarray) -> None:
        self.start_t = float(start_t)
        self.duration_s = float(duration_s)
        self.change = np.asarray(change, dtype=float)
        self.weights = 1.0 / np.square(noise)
        self.last_t = self.start_t
        self._regressor = _FilteredRegressor(robot, 0.0)  # unfiltered: this sample's A

    def add(self, sample, external: np.ndarray, dt: float) -> np.ndarray:
        self.last_t = float(sample.t)
        direction = self._regressor.step(sample, dt) @ self.change
        return _projection(direction, external, self.weights, -1.0, 1.0)

    @property
    def done(self) -> bool:
        return self.last_t - self.start_t >= self.duration_s - 1e-9


class AlarmDiagnosis:
    """What an alarm's residual looks like, from its onset on (one per alarm): a load at the hand fitted to the
    τ̂_ext (nq,) of the samples since the onset, as :class:`PayloadEstimator` fits it (the detector's filter of A from
    the onset, what τ̂_ext held before it decaying), over an exponential window of :data:`DIAGNOSIS_WINDOW_S`; the
    first ``settle_s`` s are left out (a load still coming onto the hand)."""

    def __init__(self, robot: Robot, onset_t: float, weights: np.ndarray, *, since_start_s: float,
                 settle_s: float, time_constant: float, start_estimate: np.ndarray | None) -> None:
        self.robot = robot
        self.onset_t = float(onset_t)
        self.settle_s = float(settle_s)
        self.from_start = since_start_s <= MISMATCH_ONSET_S
        self.fit = LoadFit(robot.tool_point, weights)
        self._start_estimate = np.zeros(robot.nq) if start_estimate is None else np.array(start_estimate, dtype=float)
        self._regressor = _FilteredRegressor(robot, time_constant)
        self.cause = "model_mismatch" if self.from_start else "contact"
        self.payload: Payload | None = None
        self._t_prev: float | None = None
        self.quiet_since: float | None = None  # since when the residual has been below the contact level
        self._t_prev_fit: float | None = None

    def add(self, sample, external: np.ndarray) -> tuple[str, Payload | None]:
        """One sample of the alarm (:class:`torquewatch.Sample`, its τ̂_ext (nq,) N·m): its cause so far and, for
        ``"payload"``, the load that explains it."""
        t = sample.t
        dt = math.nan if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        filtered = self._regressor.step(sample, dt)
        if not self._regressor.fresh and self._t_prev_fit is not None:  # between the regressor's samples
            return self.cause, self.payload
        if t - self.onset_t >= self.settle_s:
            if self._t_prev_fit is not None:  # an exponential window: what the residual looks like now
                self.fit.forget(math.exp(-(t - self._t_prev_fit) / DIAGNOSIS_WINDOW_S))
            self._t_prev_fit = t
            self.fit.add(filtered, external - self._regressor.decay * self._start_estimate)
        if self.fit.count > 0:
            solved = self.fit.solve()
            fitted, unexplained = self.fit.payload(source="diagnosed", t=float(t), solved=solved)
            in_hand = self._in_hand(solved)
            # explained: all but PAYLOAD_UNEXPLAINED_MAX of the residual, or (a weak one) all but about the noise
            per_dof = unexplained * self.fit.energy / max(self.fit.count * len(self.fit.weights) - 4.0, 1.0)
            explained = unexplained <= PAYLOAD_UNEXPLAINED_MAX or (
                unexplained <= PAYLOAD_WEAK_UNEXPLAINED_MAX and per_dof <= PAYLOAD_NOISE_LEFT_MAX)
            if fitted.mass_kg >= PAYLOAD_MIN_KG and explained and in_hand:
                self.cause, self.payload = "payload", fitted
            else:
                self.cause = "model_mismatch" if self.from_start else "contact"
                self.payload = None
        return self.cause, self.payload

    def _in_hand(self, solved: tuple[np.ndarray, np.ndarray, float]) -> bool:
        """Whether the centre of mass the data ask for can be in the hand: within PAYLOAD_COM_MAX_M of the tool
        point along every direction, give or take twice the fit's spread along it (what the data fix must be near
        the hand; what they leave loose may be anywhere near it)."""
        theta, covariance, _ = solved
        if abs(theta[0]) <= 1e-6:
            return False
        offset = theta[1:] / theta[0] - self.robot.tool_point
        spread, directions = np.linalg.eigh(covariance[1:, 1:] / theta[0] ** 2)
        along = np.abs(directions.T @ offset)
        return bool(np.all(along <= PAYLOAD_COM_MAX_M + 2.0 * np.sqrt(np.maximum(spread, 0.0))))


def explain_cause(cause: str | None, payload: Payload | None = None) -> str:
    """What a user should do about an alarm of this cause (the live node's diagnostic, ``replay``'s listing)."""
    if cause == "payload" and payload is not None:
        return (f"the residual fits an unannounced load of {payload.mass_kg:.2f} kg at the hand: announce it on "
                "/torquewatch/payload (or Detector.set_payload)")
    if cause == "model_mismatch":
        return ("the residual is there from the first sample and no single contact or load explains it: the model "
                "does not fit this arm: recalibrate (torquewatch calibrate)")
    if cause == "contact":
        return "a contact"
    return ""


def estimate_payload_in(detector, log, start_t: float, stop_t: float) -> tuple[Payload, float, int]:
    """The load the arm carried from ``start_t`` to ``stop_t`` (s, the log's clock) of ``log``: ``detector`` (its
    model: the arm without that load; its payload set aside for this) runs over the log, and its estimate of τ_ext in
    the window is fitted as :class:`PayloadEstimator` fits it (the detector's filter of A from the window's start,
    what τ̂_ext held there decaying). Returns the load, the share of the residual it leaves unexplained and the number
    of samples fitted. The detector is reset (an estimate under way is dropped); its payload is as it was."""
    from ..samples import InputError

    if not stop_t > start_t:
        raise InputError(f"to: the window must end after it starts ({start_t:.3f} s .. {stop_t:.3f} s)")
    saved = detector.payload
    detector.reset()
    detector._put_payload(None)
    robot = detector.robot
    estimator = None
    used = 0
    try:
        previous = None
        for sample in log.samples():
            if sample.t > stop_t:
                break
            decision = detector.update(sample)
            if sample.t < start_t or decision.external_torque is None or decision.fault is not None:
                previous = decision
                continue
            if estimator is None:
                start = previous.external_torque if previous is not None and previous.external_torque is not None \
                    else np.zeros(robot.nq)
                estimator = PayloadEstimator(robot, sample.t, start, duration_s=max(stop_t - start_t, 1e-3),
                                             time_constant=detector._estimate_time_constant(),
                                             noise=detector._estimate_noise(), max_mass=math.inf, wait_s=0.0)
                estimator.load_t = sample.t  # the load is there from the window's start
                estimator.settle_s = 0.0
            estimator.add(sample, decision.external_torque, sample.t - estimator.last_t)
            used += 1
            previous = decision
    finally:
        detector.reset()
        detector._put_payload(saved)  # as it was: its source and uncertainty too
    if estimator is None or used < 5:
        raise InputError(f"from, to: fewer than 5 usable samples in {start_t - log.t[0]:.2f}..{stop_t - log.t[0]:.2f} s")
    payload, unexplained = estimator.result()
    return payload, unexplained, used
