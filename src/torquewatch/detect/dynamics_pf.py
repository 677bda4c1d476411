"""``dynamics_pf``: the full-dynamics contact particle filter (DESIGN §4; after Manuelli & Tedrake,
"Localizing external contact using proprioceptive sensors: the Contact Particle Filter", IROS 2016).

Measurement: the generalized-momentum residual r (nq,) N·m of the full dynamics (M, C, g, friction,
offsets, springs; no acceleration needed, so it works while the arm moves), less a slowly drifting
per-joint bias b. Hypotheses: no contact, or a contact at a point of a link's surface with its
friction-cone force solved per particle (``contact.py``; one compiled call per update). Per update:

  ℓ = log[(1/N) Σₙ exp(−costₙ/2)] + ‖(r − b)/σ̃‖²/2      evidence of a contact over no contact (≥ 0)
  L ← L e^(−Δt/T) + ℓ                                     the evidence of the last T s (``memory``)
  π = 1 / (1 + e^−(L + log κ))                            posterior probability of a contact

σ̃ is the per-joint noise σ of r tempered for the correlation of successive residuals (r is a first-order
filter of time constant 1/K_O: σ̃ = σ √((1 + ρ)/(1 − ρ)), ρ = e^(−K_O Δt)), so an update counts as the
share of an independent observation that it is and L means about the same at 100 Hz and 1 kHz. κ is the
prior odds of a contact; ``calibrate`` sets σ from collision-free data and log κ = −L* with L* the level
that L exceeds at the requested false-alarm rate there (at least log 100: decisive evidence).
score = π, threshold = 0.5. The hypotheses persist from update to update (resampled, diffused, and
``birth_fraction`` of them reborn uniformly each time), so ℓ is the sequential evidence of a contact that
stays where it is: the prior's spread over the surfaces is paid once, while the particles find the
contact, not again at every update (drawing them afresh each time, as the first version did, charged it
per update and missed more of the weak pushes; measured in ``docs/design.md`` §9). Once a contact is in
sight (π ≥ 5 %) a :class:`~torquewatch.detect.contact.ContactTracker` starts a posterior of its own on
the same r − b, from which ``link``, ``contact_point`` and ``force`` come: the detection particles have
spent the time before the contact explaining noise. The bias follows r with time constant ``bias_time``
while every |r − b| < ``bias_gate`` σ (no contact in sight), within ±``bias_limit`` σ.
"""

from __future__ import annotations

import math

import numpy as np

from ..samples import InputError, Sample, SampleLog
from .base import CONTACT_FRACTION, Decision, DetectionRule, Detector, Parameter, level_of
from .calibration import threshold_for_rate
from .contact import (ContactFitSettings, ContactLocator, ContactTracker, filter_autocorrelation, tempered_noise,
                      tempering_factor)
from .momentum_observer import GeneralizedMomentumResidual

__all__ = ["DynamicsParticleFilter", "reference_update", "MIN_EVIDENCE"]

TRACK_FROM = 0.05  # P(contact) from which the contact's own posterior (the estimate) follows it
MIN_EVIDENCE = math.log(100.0)  # calibrated log κ is at most −this: a contact needs at least 100:1 evidence
MIN_CONTACT_EVIDENCE = math.log(10.0)  # the contact level's log κ is at most −this (10:1)
#: Calibrated σ is at least this (N·m): the sensor offsets' drift from one session to the next (half of
#: ``calibration.TRIAL_OFFSET_STD``), which one session's data cannot show, must stay within the bias' gate (2 σ)
#: and limit (3 σ) (measured on real Baxter wrists: 0.3–0.5 N·m at the start of a session of another day)
MIN_SIGMA_NM = 0.25


class DynamicsParticleFilter(Detector):
    kind = "dynamics_pf"
    summary = "contact particle filter on the full dynamics: P(contact), link, point and force, rest and motion"
    PARAMETERS = {
        "n_particles": Parameter(500, "", "number of contact hypotheses", kind=int, minimum=1),
        "gain": Parameter(25.0, "1/s", "momentum-observer gain K_O of the measurement", minimum=1e-3),
        "velocity_filter": Parameter(0.0, "s", "time constant of the low-pass on the measured joint velocity (and β) of the "
                                     "measurement (0: none)", minimum=0.0),
        "sigma_nm": Parameter(0.5, "N·m", "per-joint residual noise σ before calibration", minimum=1e-6),
        "log_contact_prior": Parameter(-6.0, "", "log κ before calibration: the log prior odds of a contact "
                                       "(more negative: fewer false alarms)"),
        "memory": Parameter(0.05, "s", "time constant T of the evidence accumulated over updates", minimum=1e-4),
        "diffusion": Parameter(0.01, "m", "random walk of a contact point per update", minimum=0.0),
        "birth_fraction": Parameter(0.1, "", "share of hypotheses drawn afresh per update", minimum=0.0,
                                    maximum=1.0),
        "friction": Parameter(0.6, "", "friction coefficient of the contact cone", minimum=1e-6),
        "force_scale": Parameter(50.0, "N", "prior scale of the contact force (prefers the smallest force)",
                                 minimum=1e-6),
        "max_force": Parameter(250.0, "N", "physical bound on the contact force", minimum=1e-6),
        "bias_time": Parameter(5.0, "s", "time constant of the drifting per-joint bias", minimum=1e-3),
        "bias_gate": Parameter(2.0, "σ", "the bias adapts only while every |r − b| is below this", minimum=0.0),
        "bias_limit": Parameter(3.0, "σ", "bound of the bias", minimum=0.0),
        "seed": Parameter(0, "", "random stream of the particles", kind=int, minimum=0),
    }

    # -- thresholds ---------------------------------------------------------------------------------
    def _default_thresholds(self) -> dict:
        log_prior = self._params["log_contact_prior"]
        return {"threshold": 0.5, "sigma_nm": [self._params["sigma_nm"]] * self.nominal_robot.nq,
                "log_contact_prior": log_prior, "contact_log_contact_prior": CONTACT_FRACTION * log_prior}

    def _set_thresholds(self, thresholds: dict) -> None:
        nq = self.nominal_robot.nq
        sigma = np.asarray(thresholds.get("sigma_nm", ()), dtype=float)
        if sigma.shape != (nq,) or not np.all(sigma > 0) or not np.all(np.isfinite(sigma)):
            raise InputError(f"sigma_nm: expected {nq} positive values (N·m)")
        log_prior = float(thresholds.get("log_contact_prior", math.nan))
        if not math.isfinite(log_prior):
            raise InputError("log_contact_prior: expected a finite number")
        # the contact level needs less evidence (a larger log κ); saved before it existed: CONTACT_FRACTION of it
        contact = float(thresholds.get("contact_log_contact_prior", CONTACT_FRACTION * log_prior))
        if not math.isfinite(contact):
            raise InputError("contact_log_contact_prior: expected a finite number")
        super()._set_thresholds({**thresholds, "threshold": 0.5})
        self._sigma = sigma
        self._log_prior = log_prior
        self._contact_log_prior = max(contact, log_prior)

    @property
    def sigma(self) -> np.ndarray:
        """Per-joint residual noise σ (nq,) N·m of the likelihood."""
        return self._sigma.copy()

    @property
    def log_contact_prior(self) -> float:
        """log κ, the log prior odds of a contact (π = 0.5 where the accumulated evidence L = −log κ)."""
        return self._log_prior

    def detection_rule(self, q: np.ndarray, *, rate_hz: float = 100.0) -> DetectionRule:
        """From the evidence threshold: a constant contact that the particles have found brings ℓ ≈ ‖r/σ̃‖²/2 per
        update (its fit cost ≈ 0), so L settles at ℓ / (1 − e^(−Δt/T)); the alarm needs L ≥ −log κ, i.e.
        ‖τ_ext/σ‖ ≥ √(2 (−log κ)(1 − e^(−Δt/T))) · σ̃/σ. At rest, with the particles' spread over the surface
        paid once (measured against the running filter in the tests)."""
        if not rate_hz > 0:
            raise InputError(f"rate_hz: expected a positive rate, got {rate_hz!r}")
        dt = 1.0 / rate_hz
        rho = filter_autocorrelation(self._estimate_time_constant(), dt)
        tempering = tempering_factor(rho)  # the σ̃/σ of the running filter's updates
        settle = 1.0 - math.exp(-dt / self._params["memory"])
        level = math.sqrt(2.0 * max(-self._log_prior, 0.0) * settle) * tempering
        return DetectionRule("quadratic", self._sigma, level,
                             f"computed from the evidence threshold (−log κ = {-self._log_prior:.2f}) at {rate_hz:g} Hz: "
                             "‖Jᵀd F / σ‖ ≥ √(2 (−log κ)(1 − e^(−Δt/T))) σ̃/σ, the steady state of a found contact")

    # -- state ----------------------------------------------------------------------------------------
    def _on_model_change(self) -> None:
        p = self._params
        options = dict(n_particles=p["n_particles"], diffusion_m=p["diffusion"], birth_fraction=p["birth_fraction"],
                       settings=ContactFitSettings(p["friction"], p["force_scale"], p["max_force"]))
        self._locator = ContactLocator(self.robot, seed=p["seed"], **options)
        self._tracker = ContactTracker(self.robot, seed=p["seed"] + 1, **options)

    def reset(self) -> None:
        super().reset()
        self._observer = GeneralizedMomentumResidual(self._params["gain"], velocity_filter=self._params["velocity_filter"])
        self._locator.reset()
        self._tracker.reset()
        self._bias = np.zeros(self.nominal_robot.nq)
        self._probability = 0.0
        self._evidence_sum = 0.0
        self._observer_only = False
        self.evidence = math.nan

    @property
    def bias(self) -> np.ndarray:
        """The drifting per-joint bias b (nq,) N·m."""
        return self._bias.copy()

    @property
    def locator(self) -> ContactLocator:
        """The contact hypotheses (read-only use)."""
        return self._locator

    def _restart(self, sample: Sample) -> None:
        self._observer.restart(self.robot, sample)
        self._probability = 0.0
        self._evidence_sum = 0.0
        self._tracker.reset()

    def _advance(self, q: np.ndarray, residual: np.ndarray, dt: float):
        """Bias, particles and evidence for one residual r (nq,) at q: (r − b, its tempered noise σ̃ (nq,),
        evidence ℓ)."""
        measured = residual - self._bias
        noise = tempered_noise(self._sigma, filter_autocorrelation(self._estimate_time_constant(), dt))
        self._locator.update(q, measured, noise, estimate=False)
        white = measured / noise
        evidence = max(self._locator.log_mean_likelihood + 0.5 * float(white @ white), 0.0)
        if self._estimator is None and (np.abs(measured / self._sigma) < self._params["bias_gate"]).all():
            a = 1.0 - math.exp(-dt / self._params["bias_time"])
            limit = self._params["bias_limit"] * self._sigma
            bias = self._bias + a * (residual - self._bias)
            self._bias = np.maximum(np.minimum(bias, limit, out=bias), -limit, out=bias)  # clip, per sample
        return measured, noise, evidence

    def _accumulate(self, evidence: float, dt: float) -> float:
        """L after this update's evidence."""
        self._evidence_sum = self._evidence_sum * math.exp(-dt / self._params["memory"]) + evidence
        return self._evidence_sum

    def _step(self, sample: Sample, dt: float) -> Decision:
        residual = self._observer.step(self.robot, sample, dt).copy()
        if self._estimator is not None:  # a load being estimated: the evidence is of what it leaves
            residual = residual - self._estimator.add(sample, residual - self._bias, dt)
        if self._observer_only:  # collecting calibration residuals
            return Decision(t=sample.t, collision=False, score=math.nan, threshold=0.5, evaluated=True,
                            external_torque=residual)
        measured, noise, evidence = self._advance(sample.q, residual, dt)
        self.evidence = self._accumulate(evidence, dt)
        self._probability = _sigmoid(self.evidence + self._log_prior)
        collision = self._probability > 0.5
        contact = self.evidence + self._contact_log_prior > 0.0
        link = force = point = None
        if self._probability >= TRACK_FROM:  # a contact in sight: its own posterior follows it
            estimate = self._tracker.estimate(sample.t, sample.q, measured, noise)
            if collision:
                link, force, point = estimate.link, estimate.force, estimate.point
        else:
            self._tracker.reset()
        return Decision(t=sample.t, collision=collision, score=self._probability, threshold=0.5, evaluated=True,
                        link=link, force=force, external_torque=measured, predicted_tau=sample.tau + residual,
                        contact_point=point, level=level_of(collision, contact), payload=self._payload)

    # -- a load in the hand (its dynamics: the contact hypotheses' kinematics stay) ---------------------------
    def _carry_over(self, old, new) -> None:
        self._observer.carry_over(old, new)

    def _shift_estimate(self, torque: np.ndarray) -> None:
        self._observer.shift(torque)

    def _estimate_time_constant(self) -> float:
        return self._observer.time_constant

    def _estimate_noise(self) -> np.ndarray:
        return self._sigma

    # -- calibration ----------------------------------------------------------------------------------
    def _calibration_scores(self, log: SampleLog) -> np.ndarray:
        """Per sample: r (nq), q (nq), dt (s; NaN where the filter restarts); σ and κ come from these."""
        self.reset()
        self._observer_only = True
        nq = self.nominal_robot.nq
        values = np.full((len(log), 2 * nq + 1), np.nan)
        t_prev = None
        for i, sample in enumerate(log.samples()):
            decision = self.update(sample)
            if decision.evaluated and decision.fault is None:
                values[i, :nq] = decision.external_torque
                values[i, nq:2 * nq] = sample.q
                values[i, -1] = sample.t - t_prev
            t_prev = sample.t
        self._observer_only = False
        return values

    def _thresholds_from_scores(self, values: np.ndarray, samples_per_hour: float, false_alarms_per_hour: float,
                                contact_alarms_per_hour: float) -> dict:
        nq = self.nominal_robot.nq
        usable = np.isfinite(values[:, :nq]).all(axis=1)
        if not usable.any():
            raise InputError("samples: no sample could be evaluated")
        residual = values[usable, :nq]
        # σ: the residual's spread about its slowly drifting level, per joint (floored at 2 % of the largest)
        sigma = np.sqrt(np.mean((residual - np.median(residual, axis=0)) ** 2, axis=0))
        sigma = np.maximum(sigma, max(0.02 * float(sigma.max()), MIN_SIGMA_NM))
        thresholds = {"threshold": 0.5, "sigma_nm": sigma.tolist(), "log_contact_prior": 0.0,
                      "contact_log_contact_prior": 0.0}
        self._set_thresholds(thresholds)
        accumulated = self._replay_evidence(values)
        accumulated = accumulated[np.isfinite(accumulated)]
        # margin 1: L is a running sum of evidence, and its tail beyond a short calibration is heavier than the
        # exponential fit says (measured: L up to 3.1 over 20 min of a stream whose first 50 s peaked at 1.8);
        # and never below decisive evidence, odds of 100:1 (MuJoCo arms in motion reached L = 1.8 unpushed)
        level = threshold_for_rate(accumulated, false_alarms_per_hour=false_alarms_per_hour,
                                   samples_per_hour=samples_per_hour, margin=1.0)
        thresholds["log_contact_prior"] = -max(level, MIN_EVIDENCE)
        contact = threshold_for_rate(accumulated, false_alarms_per_hour=contact_alarms_per_hour,
                                     samples_per_hour=samples_per_hour, margin=0.0)
        thresholds["contact_log_contact_prior"] = max(-max(contact, MIN_CONTACT_EVIDENCE),
                                                      thresholds["log_contact_prior"])
        return thresholds

    def _replay_evidence(self, values: np.ndarray) -> np.ndarray:
        """The accumulated evidence L (T,) at every usable sample of ``values`` with the current σ (bias,
        particles and L restart where the samples do; NaN elsewhere), as the live filter would compute it."""
        nq = self.nominal_robot.nq
        accumulated = np.full(len(values), np.nan)
        self.reset()
        for i, row in enumerate(values):
            if not np.isfinite(row).all():
                self.reset()
                continue
            _, _, evidence = self._advance(row[nq:2 * nq], row[:nq], row[-1])
            accumulated[i] = self._accumulate(evidence, row[-1])
        self.reset()
        return accumulated


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x)) if x > -700 else 0.0


def reference_update(robot, q: np.ndarray, measured: np.ndarray, sigma: np.ndarray, link: np.ndarray,
                     point: np.ndarray, *, diffusion: float, birth_fraction: float,
                     settings: ContactFitSettings, seed: int, step: int) -> dict:
    """The particle update of ``ContactLocator.update`` in numpy with a Python loop over Pinocchio's point
    Jacobians and SciPy's NNLS per particle (the benchmark's reference and the tests' independent
    implementation; same random draws): proposal link (N,), point (N, 3), force (N, 3), loglik (N,),
    resampling index (N,), log mean likelihood."""
    from ..kernels import draw_birth_uniforms, draw_truncated_normal, resampling_offset
    from .contact import ContactSurface, reference_fit

    n, nq = len(link), robot.nq
    surface = ContactSurface(robot)
    noise = draw_truncated_normal(seed, step, 3 * n).reshape(n, 3)
    uniforms = draw_birth_uniforms(seed, step, 4 * n).reshape(n, 4)
    new_link, new_point = np.empty(n, int), np.empty((n, 3))
    for i in range(n):
        if uniforms[i, 0] < birth_fraction or link[i] < 0:
            k = min(nq - 1, int(uniforms[i, 1] * nq))
            new_link[i] = k
            new_point[i] = _surface_point(surface, k, uniforms[i, 2], uniforms[i, 3])
        else:
            new_link[i] = link[i]
            new_point[i] = point[i] + diffusion * noise[i]
    new_point, normal = surface.project(new_link, new_point)
    force, loglik = np.empty((n, 3)), np.empty(n)
    for i in range(n):
        force[i], cost = reference_fit(robot, q, int(new_link[i]), new_point[i], normal[i], measured, sigma, settings)
        loglik[i] = -0.5 * cost
    top = loglik.max()
    weights = np.exp(loglik - top)
    cdf = np.cumsum(weights)
    u = (resampling_offset(seed, step) + np.arange(n)) * (cdf[-1] / n)
    index = np.minimum(np.searchsorted(cdf, u, side="left"), n - 1)
    return {"link": new_link, "point": new_point, "force": force, "loglik": loglik, "index": index,
            "log_mean_likelihood": top + math.log(cdf[-1] / n)}


def _surface_point(surface, k: int, u1: float, u2: float) -> np.ndarray:
    """A uniform point of link k's contact surface from two uniforms (the compiled kernel's formula)."""
    start, axis, radius, u, v = surface.start[k], surface.axis[k], surface.radius[k], surface.u[k], surface.v[k]
    length = float(np.linalg.norm(axis))
    cylinder = length / (length + (radius if surface.end_cap[k] > 0.5 else 0.0))
    phi = 2.0 * math.pi * u2
    ring = math.cos(phi) * u + math.sin(phi) * v
    if u1 < cylinder:
        return start + (u1 / cylinder) * axis + radius * ring
    z = (u1 - cylinder) / (1.0 - cylinder)
    rho = math.sqrt(max(0.0, 1.0 - z * z))
    direction = axis / length if length > 1e-9 else np.zeros(3)
    return start + axis + radius * (rho * ring + z * direction)
