"""``seed_pf``: the 2017 seed's particle filter in joint-torque space, with its maths corrected.

Each update (DESIGN §3):
  x⁽ⁿ⁾ = q_ref + ε,  ε ~ N(0, σ_q² I) truncated at ±3σ_q   (q_ref = measured q, or q_cmd)
  τ̂⁽ⁿ⁾ = g(x⁽ⁿ⁾) + offset − spring(q)                     (gravity only: valid at rest; calibrated sensor
                                                           offsets and parallel springs at the measured q)
  log p⁽ⁿ⁾ = Σᵢ log N(τᵢ − τ̂ᵢ⁽ⁿ⁾; 0, σ_τ²)
  η = (1/N) Σₙ p⁽ⁿ⁾ (log-sum-exp);  score = −log η;  collision when score > threshold (η below e^−threshold)
  systematic resampling of the particles by p (the posterior over the true joint angles)
It is evaluated only at rest: |q̇| below ``settle_velocity`` for ``settle_time``, and with
``prior="commanded"`` also the command unchanged for ``command_settle_time``; otherwise
``evaluated=False``. The whole update runs in one compiled kernel (``ChainKernels.seed_pf_step``).
"""

from __future__ import annotations

import math

import numpy as np

from ..model import spring_torque_at
from ..samples import InputError, Sample, SampleLog
from .base import CONTACT_FRACTION, Decision, DetectionRule, Detector, Parameter, level_of
from .calibration import threshold_for_rate
from .contact import ContactTracker
from .filters import lowpass_gain

__all__ = ["SeedParticleFilter", "reference_step"]


class SeedParticleFilter(Detector):
    kind = "seed_pf"
    summary = "the seed's particle filter (gravity-only, corrected): at rest only"
    judges_motion = False
    can_estimate_payload = False  # its likelihood has no estimate of τ_ext to correct: announce the mass
    PARAMETERS = {
        "n_particles": Parameter(1000, "", "number of particles", kind=int, minimum=1),
        "sigma_q": Parameter(0.0087, "rad", "joint-angle prior standard deviation (Baxter's 0.5° tolerance)",
                             minimum=0.0),
        "sigma_tau": Parameter(0.5, "N·m", "joint-torque likelihood standard deviation", minimum=1e-6),
        "prior": Parameter("measured", "", "centre of the joint-angle prior", kind=str,
                           choices=("measured", "commanded")),
        "threshold": Parameter(30.0, "", "score (−log η) above which a collision is declared (uncalibrated)"),
        "settle_velocity": Parameter(0.05, "rad/s", "the arm is at rest when every |q̇| is below this",
                                     minimum=0.0),
        "settle_time": Parameter(0.25, "s", "how long the arm must have been at rest", minimum=0.0),
        "command_settle_time": Parameter(1.0, "s", "with prior='commanded': how long the command must be unchanged",
                                         minimum=0.0),
        "seed": Parameter(0, "", "random stream of the particles", kind=int, minimum=0),
        "isolation_interval": Parameter(0.01, "s", "during an alarm, the contact locator is updated at most this "
                                        "often (its particle posterior starts at the alarm onset)", minimum=0.0),
    }

    def _default_thresholds(self) -> dict:
        return {"threshold": self._params["threshold"], "contact_threshold": CONTACT_FRACTION * self._params["threshold"]}

    def _set_thresholds(self, thresholds: dict) -> None:
        threshold = float(thresholds["threshold"])
        contact = float(thresholds.get("contact_threshold", CONTACT_FRACTION * threshold))
        if not (math.isfinite(threshold) and math.isfinite(contact)):
            raise InputError("threshold: expected finite thresholds (−log η)")
        super()._set_thresholds(thresholds)
        self._contact_threshold = min(contact, threshold)

    @property
    def contact_threshold(self) -> float:
        """The contact level's score threshold (−log η; never above :attr:`threshold`)."""
        return self._contact_threshold

    def detection_rule(self, q: np.ndarray, *, rate_hz: float = 100.0) -> DetectionRule:
        """At rest the score of a constant τ_ext is ≈ score₀ + ‖τ_ext/σ_τ‖²/2, score₀ the score of the model's own
        torque at ``q`` (computed here with the compiled update, particles about q): detected when
        ‖τ_ext/σ_τ‖ ≥ √(2 (threshold − score₀))."""
        q = np.asarray(q, dtype=float)
        n, nq = self._params["n_particles"], self.robot.nq
        model_torque = self.robot.gravity(q)  # the measured torque less offsets and springs, without a contact
        work = [np.empty((n, nq)), np.empty(n), np.empty((n, nq)), np.empty(nq), np.empty(nq)]
        score0 = float(np.mean([-self.robot.kernels.seed_pf_step(
            q, model_torque, self._params["sigma_q"], self._params["sigma_tau"], self._params["seed"], step, *work)
            for step in range(4)]))
        level = math.sqrt(2.0 * max(self.threshold - score0, 0.0))
        return DetectionRule("quadratic", np.full(nq, self._params["sigma_tau"]), level,
                             f"computed from the score threshold ({self.threshold:.3g}) less the score of the "
                             f"model's own torque at this pose ({score0:.3g}): ‖Jᵀd F / σ_τ‖ ≥ √(2 (threshold − score₀))")

    def _on_payload_change(self) -> None:
        self._seed_pf_step = self.robot.kernels.seed_pf_step  # the gravity of the model with the load

    def _on_model_change(self) -> None:
        self._tracker = ContactTracker(self.robot, interval=self._params["isolation_interval"])
        # the per-update constants: the compiled update and its parameters, the prior's centre
        self._seed_pf_step = self.robot.kernels.seed_pf_step
        self._commanded_prior = self._params["prior"] == "commanded"
        self._noise = np.full(self.robot.nq, self._params["sigma_tau"])
        robot = self.robot  # the calibrated offsets and springs, for the per-update correction below
        self._springs = [(joint, tuple(map(float, c))) for joint, c in zip(robot.spring_joints, robot.spring_coefficients)
                         if np.any(c)]
        self._offset = robot.torque_offset.copy() if robot.torque_offset.any() else None

    def _static_extra(self, q: np.ndarray) -> np.ndarray | None:
        """offset − spring(q) (N·m, (nq,)), or None when the model has neither (uncalibrated); the spring per
        joint in plain math (``spring_torque_at``): it runs at every update."""
        if self._offset is None and not self._springs:
            return None
        extra = np.zeros(self.robot.nq) if self._offset is None else self._offset.copy()
        for joint, coefficients in self._springs:
            extra[joint] -= spring_torque_at(float(q[joint]), coefficients)
        return extra

    def reset(self) -> None:
        super().reset()
        n, nq = self._params["n_particles"], self.nominal_robot.nq
        self._particles = np.empty((n, nq))
        self._prior = np.empty((n, nq))
        self._loglik = np.empty(n)
        self._mean = np.empty(nq)
        self._predicted = np.empty(nq)
        self._step_index = 0
        self._still_since: float | None = None
        self._command_since: float | None = None
        self._q_cmd_prev: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._velocity_filtered: np.ndarray | None = None
        self._tracker.reset()

    # -- read-only state ------------------------------------------------------------------------------
    @property
    def particles(self) -> np.ndarray:
        """Resampled particles of the last evaluated update, (N, nq) rad (a copy)."""
        return self._particles.copy()

    @property
    def q_estimate(self) -> np.ndarray:
        """Posterior mean of the joint angles at the last evaluated update, (nq,) rad."""
        return self._mean.copy()


    def _restart(self, sample: Sample) -> None:
        self._still_since = None
        self._command_since = sample.t
        self._q_cmd_prev = None if sample.q_cmd is None else sample.q_cmd.copy()
        self._q_prev = sample.q.copy()
        self._velocity_filtered = None

    def _at_rest(self, sample: Sample, dt: float) -> bool:
        if sample.qd is not None:
            speed = max(map(abs, sample.qd.tolist()))
        else:  # differentiate q, smoothed (encoder steps make raw differences spiky)
            raw = (sample.q - self._q_prev) / dt
            a = lowpass_gain(5.0, dt)
            self._velocity_filtered = raw if self._velocity_filtered is None else (
                self._velocity_filtered + a * (raw - self._velocity_filtered))
            speed = float(np.max(np.abs(self._velocity_filtered)))
            self._q_prev = sample.q.copy()
        if speed > self._params["settle_velocity"]:
            self._still_since = None
        elif self._still_since is None:
            self._still_since = sample.t
        rest = self._still_since is not None and sample.t - self._still_since >= self._params["settle_time"]
        if self._commanded_prior:
            if self._q_cmd_prev is None or not np.array_equal(sample.q_cmd, self._q_cmd_prev):
                self._command_since = sample.t
                self._q_cmd_prev = sample.q_cmd.copy()
            rest = rest and sample.t - self._command_since >= self._params["command_settle_time"]
        return rest

    def _step(self, sample: Sample, dt: float) -> Decision:
        # with prior='commanded' a sample without a known command (e.g. before the first one) is not judged
        commanded = self._commanded_prior
        if (commanded and sample.q_cmd is None) or not self._at_rest(sample, dt):
            return Decision(sample.t, False, math.nan, self._threshold, False)
        q_ref = sample.q_cmd if commanded else sample.q
        # the calibrated sensor offsets and parallel springs (at rest: no friction), at the measured angles
        extra = self._static_extra(sample.q)
        params, predicted = self._params, self._predicted
        log_eta = self._seed_pf_step(
            q_ref, sample.tau if extra is None else sample.tau - extra, params["sigma_q"], params["sigma_tau"],
            params["seed"], self._step_index, self._particles, self._loglik, self._prior, self._mean, predicted)
        self._step_index += 1
        if extra is not None:
            predicted += extra
        score = -log_eta
        collision = score > self._threshold
        link = force = point = None
        external = predicted - sample.tau  # τ_ext = g(x̂) + extra − τ at rest
        if collision:
            estimate = self._tracker.estimate(sample.t, self._mean, external, self._noise)
            link, force, point = estimate.link, estimate.force, estimate.point
        else:
            self._tracker.reset()
        return Decision(sample.t, collision, score, self._threshold, True, link, force, None, external,
                        predicted.copy(), point, level_of(collision, score > self._contact_threshold))

    def _calibration_scores(self, log: SampleLog) -> np.ndarray:
        self.reset()
        return np.array([self.update(sample).score for sample in log.samples()])

    def _thresholds_from_scores(self, values: np.ndarray, samples_per_hour: float, false_alarms_per_hour: float,
                                contact_alarms_per_hour: float) -> dict:
        threshold = threshold_for_rate(values, false_alarms_per_hour=false_alarms_per_hour,
                                       samples_per_hour=samples_per_hour)
        contact = threshold_for_rate(values, false_alarms_per_hour=contact_alarms_per_hour,
                                     samples_per_hour=samples_per_hour, margin=0.0)
        return {"threshold": threshold, "contact_threshold": min(contact, threshold)}


def reference_step(model, data, q_ref: np.ndarray, tau: np.ndarray, *, sigma_q: float, sigma_tau: float,
                   n_particles: int, seed: int, step: int) -> dict[str, np.ndarray | float]:
    """The same update as the compiled kernel, in numpy with a Python loop over Pinocchio's gravity
    (the benchmark's reference and the tests' independent implementation; same random draws)."""
    import pinocchio as pin

    from ..kernels import draw_truncated_normal, resampling_offset

    nq = q_ref.shape[0]
    prior = q_ref + sigma_q * draw_truncated_normal(seed, step, n_particles * nq).reshape(n_particles, nq)
    predicted = np.array([pin.computeGeneralizedGravity(model, data, x) for x in prior])
    loglik = (-0.5 * np.sum(((tau - predicted) / sigma_tau) ** 2, axis=1)
              - nq * (math.log(sigma_tau) + 0.5 * math.log(2 * math.pi)))
    top = loglik.max()
    weights = np.exp(loglik - top)
    total = weights.sum()
    log_eta = top + math.log(total) - math.log(n_particles)
    cdf = np.cumsum(weights)
    u = (resampling_offset(seed, step) + np.arange(n_particles)) * (total / n_particles)
    index = np.minimum(np.searchsorted(cdf, u, side="left"), n_particles - 1)
    w = weights / total
    return {"log_eta": log_eta, "prior": prior, "loglik": loglik, "particles": prior[index],
            "mean": w @ prior, "predicted": w @ predicted}
