"""Calibration: identify the arm's joint-torque model from collision-free trials, and pick thresholds for a
target false-alarm rate on data the identification did not fit.

Identification is maximum a posteriori least squares on Pinocchio's joint-torque regressor Y(q, q̇, q̈):

    τ − armature·q̈ = Y π + D q̇ + F_c sign(q̇) + o − Σ_s c_s·φ(q_s) + noise,    π ~ N(π_URDF, diag(s²))

with 10 inertial parameters per link (mass, first moments, inertia about the joint origin), viscous
damping D and Coulomb friction F_c per joint, a constant sensor offset o per joint, and for each
spring-loaded joint s (``Robot.spring_joints``; Baxter's s1) the torque of its parallel spring on the
basis φ (:func:`torquewatch.model.spring_basis`), which the joint-torque sensor does not see. The prior
is physical: the URDF's links are close to the truth (masses within ~1 %, centres of mass within ~2 mm:
``LINK_PRIOR_SCALE`` of a CAD model's ~10 % and ~2 cm, since on real Baxter recordings a looser prior fitted
the poses it saw and missed others by up to 5 N·m), and the last link may carry an unmodelled gripper or
payload (~1 kg within 0.15 m, its mass ~10 %). It keeps what the data cannot see (e.g. rotational
inertia in static poses) at the URDF's values. Masses stay above a fifth of their URDF value
(active-set re-solve). Each joint's rows are weighted by its torque noise, estimated from the data
(:func:`torquewatch.detect.filters.torque_noise`).

Trials (separate logs) are kept apart: derivatives are taken within each (from its time stamps, any
jitter, across no gap), and detectors restart at each. Thresholds and the reported model error come
from cross-validation: the trials (or, with one trial, contiguous blocks of it) are split into folds,
each fold is scored by a model identified on the others, and the final model is identified on all.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import pinocchio as pin

from ..model import SPRING_BASIS_SIZE, Robot, smooth_sign, spring_basis
from ..samples import InputError, Sample, SampleLog
from .filters import offline_derivatives, torque_noise

__all__ = ["Identification", "identify_dynamics", "choose_link_prior", "model_rms_error", "prior_std", "threshold_for_rate",
           "as_trials", "cross_validation_folds"]

MASS_RELATIVE_STD = 0.1     # of each link mass
COM_STD_M = 0.02            # centre-of-mass uncertainty (m)
PAYLOAD_STD_KG = 1.0        # unmodelled gripper / payload on the last link (kg)
PAYLOAD_REACH_M = 0.15      # ... within this distance of the last link's frame (m)
INERTIA_RELATIVE_STD = 0.3  # of each rotational inertia entry (floor 0.01 kg·m²)
FRICTION_STD = 0.5          # damping (N·m·s/rad) and Coulomb friction (N·m)
OFFSET_STD = 2.0            # joint-torque sensor offsets (N·m)
TRIAL_OFFSET_STD = 0.5      # ... and how far they drift from one trial to the next (N·m)
SPRING_STD = (30.0, 30.0, 3.0, 3.0)  # spring torque coefficients (N·m per basis function): a smooth spring,
                                     # mostly its first harmonic (a geometric spring's torque is near-sinusoidal)
LINK_PRIOR_SCALE = 0.1      # the prior of every link but the last (which carries what the URDF lacks) is this much
                            # tighter: on real Baxter recordings the URDF's links held better across poses than a fit
LOOSE_LINK_PRIOR_SCALE = 1.0  # ... unless the held-out error says otherwise (choose_link_prior)
MIN_MASS_FRACTION = 0.2     # identified masses stay above this fraction of the URDF's
NOISE_FLOOR = 0.02          # the estimated torque noise is at least this (N·m): a weight, not a claim
MIN_TAIL_SHAPE = -0.1       # the tail fit's shape ξ is at least this (a Gaussian's fitted ξ beyond its 95 % quantile
                            # is ≈ −0.13, but extrapolating with it under-reaches the Gaussian's far tail)
MAX_FOLDS = 5               # cross-validation folds at most
BLOCKS_OF_ONE_TRIAL = 4     # one trial is cut into this many contiguous folds


def prior_std(robot: Robot, link_prior_scale: float = LINK_PRIOR_SCALE) -> np.ndarray:
    """Prior standard deviations of [π (10 nq), damping (nq), Coulomb (nq), offsets (nq), springs (4 per
    spring-loaded joint)] (SI units); the links but the last at ``link_prior_scale`` of a CAD model's spread."""
    params = robot.dynamic_parameters()
    std = np.empty_like(params)
    mass = params[:, 0]
    std[:, 0] = MASS_RELATIVE_STD * mass
    std[:, 1:4] = (mass * COM_STD_M + MASS_RELATIVE_STD * np.abs(params[:, 1:4]).max(axis=1))[:, None]
    std[:, 4:] = INERTIA_RELATIVE_STD * np.maximum(np.abs(params[:, 4:]), 0.01)
    std[:-1] *= link_prior_scale
    std[-1, 0] = np.hypot(std[-1, 0], PAYLOAD_STD_KG)
    std[-1, 1:4] = np.hypot(std[-1, 1:4], PAYLOAD_STD_KG * PAYLOAD_REACH_M)
    std[-1, 4:] = np.hypot(std[-1, 4:], PAYLOAD_STD_KG * PAYLOAD_REACH_M ** 2)
    return np.concatenate([std.reshape(-1), np.full(2 * robot.nq, FRICTION_STD), np.full(robot.nq, OFFSET_STD),
                           np.tile(SPRING_STD, len(robot.spring_joints))])


@dataclass(frozen=True)
class Identification:
    """The identified model and its joint-torque error (N·m, (nq,) each): of the nominal model, of the
    identified one on the data it was fitted to, and the estimated sensor noise."""

    robot: Robot
    rms_before_nm: np.ndarray
    rms_after_nm: np.ndarray
    noise_nm: np.ndarray


def as_trials(samples: SampleLog | Sequence[SampleLog] | Iterable[Sample], nq: int) -> list[SampleLog]:
    """One or several collision-free trials as a list of logs (``nq`` joints each).

    Accepts a :class:`SampleLog`, a list or tuple of them (separate trials: filters restart at each), or
    an iterable of :class:`Sample` (one trial).
    """
    if isinstance(samples, SampleLog):
        trials = [samples]
    elif isinstance(samples, (list, tuple)) and samples and all(isinstance(s, SampleLog) for s in samples):
        trials = list(samples)
    else:
        trials = [SampleLog.from_samples(samples, nq)]
    for k, log in enumerate(trials):
        if log.nq != nq:
            raise InputError(f"samples: trial {k + 1} has {log.nq} joints, expected {nq}")
        if len(log) > 1 and np.any(np.diff(log.t) <= 0):
            raise InputError(f"t: time does not increase in trial {k + 1} at sample "
                             f"{int(np.argmax(np.diff(log.t) <= 0)) + 1}")
    return trials


def cross_validation_folds(trials: list[SampleLog]) -> list[tuple[list[SampleLog], list[SampleLog]]]:
    """(fit, held-out) pairs of trial lists: trials dealt into up to :data:`MAX_FOLDS` folds, or one trial
    cut into :data:`BLOCKS_OF_ONE_TRIAL` contiguous blocks (each then a trial of its own)."""
    if len(trials) == 1:
        log = trials[0]
        edges = np.linspace(0, len(log), BLOCKS_OF_ONE_TRIAL + 1).astype(int)
        trials = [log.select(slice(a, b)) for a, b in zip(edges[:-1], edges[1:])]
    n_folds = min(MAX_FOLDS, len(trials))
    folds = []
    for f in range(n_folds):
        held = [log for k, log in enumerate(trials) if k % n_folds == f]
        fit = [log for k, log in enumerate(trials) if k % n_folds != f]
        folds.append((fit, held))
    return folds


@dataclass(frozen=True)
class _Rows:
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray
    trial: np.ndarray  # (T,) index of the trial each row comes from


def _rows(trials: list[SampleLog], max_samples: int | None, *, max_gap: float) -> _Rows:
    """Finite samples of all trials with their offline derivatives (evenly thinned to ``max_samples``)."""
    parts = []
    for log in trials:
        if len(log) < 9:
            continue
        qd, qdd = offline_derivatives(log, window_s=0.15, max_gap=max_gap)
        finite = (np.all(np.isfinite(log.q), axis=1) & np.all(np.isfinite(log.tau), axis=1)
                  & np.all(np.isfinite(qd), axis=1) & np.all(np.isfinite(qdd), axis=1))
        parts.append((log.q[finite], qd[finite], qdd[finite], log.tau[finite],
                      np.full(int(finite.sum()), len(parts))))
    count = sum(p[0].shape[0] for p in parts)
    if count < 50:
        raise InputError(f"samples: need at least 50 finite collision-free samples, got {count}")
    q, qd, qdd, tau, trial = (np.concatenate([p[i] for p in parts]) for i in range(5))
    if max_samples is not None and count > max_samples:
        index = np.linspace(0, count - 1, max_samples).astype(int)
        q, qd, qdd, tau, trial = q[index], qd[index], qdd[index], tau[index], trial[index]
    return _Rows(q, qd, qdd, tau, trial)


def model_rms_error(robot: Robot, trials: SampleLog | list[SampleLog], *, max_gap: float = 0.2) -> np.ndarray:
    """RMS of τ − expected torque (RNEA + friction + offsets − springs) per joint over the trials, (nq,) N·m."""
    rows = _rows(trials if isinstance(trials, list) else [trials], None, max_gap=max_gap)
    error = rows.tau - robot.expected_torque(rows.q, rows.qd, rows.qdd)
    return np.sqrt(np.mean(error ** 2, axis=0))


def estimate_noise(trials: list[SampleLog], *, max_gap: float = 0.2) -> np.ndarray:
    """Joint-torque noise (N·m, (nq,)) pooled over the trials (see :func:`filters.torque_noise`)."""
    estimates, weights = [], []
    for log in trials:
        try:
            estimates.append(torque_noise(log, max_gap=max_gap) ** 2)
            weights.append(len(log))
        except InputError:
            continue
    if not estimates:
        raise InputError("samples: no trial long enough to estimate the torque noise")
    return np.sqrt(np.average(np.array(estimates), axis=0, weights=weights))


def identify_dynamics(robot: Robot, trials: SampleLog | list[SampleLog], *, torque_noise: np.ndarray | float | None = None,
                      max_samples: int = 4000, max_gap: float = 0.2,
                      link_prior_scale: float = LINK_PRIOR_SCALE) -> Identification:
    """Identify link inertial parameters, friction, sensor offsets and spring torques (MAP least squares).

    Parameters
    ----------
    robot : Robot, the nominal model (its URDF values are the prior mean, see :func:`prior_std`; its
        ``spring_joints`` say which joints get a spring term)
    trials : SampleLog or list of them, collision-free samples (T, nq) of one or several trials
    torque_noise : joint-torque noise std (N·m, scalar or (nq,)); default: estimated from the data
    max_samples : at most this many samples (evenly spaced over all trials) enter the fit
    max_gap : s, derivatives are not taken across a longer gap between samples
    link_prior_scale : the prior spread of the links but the last, as a fraction of a CAD model's (see
        :func:`prior_std`, :func:`choose_link_prior`)

    Raises
    ------
    InputError
        Too few finite samples, time not increasing.
    """
    trials = trials if isinstance(trials, list) else [trials]
    nq = robot.nq
    rows = _rows(trials, max_samples, max_gap=max_gap)
    q, qd, qdd, tau = rows.q, rows.qd, rows.qdd, rows.tau
    noise = estimate_noise(trials, max_gap=max_gap) if torque_noise is None else \
        np.broadcast_to(np.asarray(torque_noise, dtype=float), (nq,)).copy()
    if not np.all(np.isfinite(noise) & (noise > 0)):
        raise InputError(f"torque_noise: expected positive values (N·m), got {noise}")
    noise = np.maximum(noise, NOISE_FLOOR)
    model = robot.pin_model
    data = model.createData()
    n_inertial = 10 * nq
    springs = robot.spring_joints
    n_model = n_inertial + 3 * nq + SPRING_BASIS_SIZE * len(springs)
    n_trials = int(rows.trial.max()) + 1 if rows.trial.max() > 0 else 0
    n_columns = n_model + nq * n_trials  # each trial's offset drift (not kept: the model has the common offset)
    design = np.zeros((q.shape[0], nq, n_columns))
    for k in range(q.shape[0]):
        design[k, :, :n_inertial] = pin.computeJointTorqueRegressor(model, data, q[k], qd[k], qdd[k])
    diagonal = np.arange(nq)
    design[:, diagonal, n_inertial + diagonal] = qd
    design[:, diagonal, n_inertial + nq + diagonal] = smooth_sign(qd)
    design[:, diagonal, n_inertial + 2 * nq + diagonal] = 1.0
    for row, joint in enumerate(springs):
        first = n_inertial + 3 * nq + SPRING_BASIS_SIZE * row
        design[:, joint, first:first + SPRING_BASIS_SIZE] = -spring_basis(q[:, joint])
    for k in range(n_trials):
        mine = np.flatnonzero(rows.trial == k)[:, None]
        design[mine, diagonal[None, :], (n_model + k * nq + diagonal)[None, :]] = 1.0
    target = tau - robot.armature * qdd
    prior_mean = np.concatenate([robot.dynamic_parameters().reshape(-1), robot.damping, robot.friction,
                                 robot.torque_offset, robot.spring_coefficients.reshape(-1),
                                 np.zeros(nq * n_trials)])
    std = np.concatenate([prior_std(robot, link_prior_scale), np.full(nq * n_trials, TRIAL_OFFSET_STD)])
    min_mass = MIN_MASS_FRACTION * prior_mean[0:n_inertial:10]
    flat_design = design.reshape(-1, n_columns)

    def solve(weight: np.ndarray) -> np.ndarray:
        # normal equations of ||(A π − b)/w||² + ||(π − π₀)/s||²; masses below their bound are pinned there
        weighted = (design / weight[None, :, None]).reshape(-1, n_columns)
        normal = weighted.T @ weighted
        rhs = weighted.T @ (target / weight).reshape(-1)
        pinned = np.zeros(nq, bool)
        for _ in range(nq + 1):
            precision = 1.0 / std ** 2
            centre = prior_mean.copy()
            precision[0:n_inertial:10][pinned] = 1e12
            centre[0:n_inertial:10][pinned] = min_mass[pinned]
            solution = np.linalg.solve(normal + np.diag(precision), rhs + precision * centre)
            low = (solution[0:n_inertial:10] < min_mass) & ~pinned
            if not low.any():
                break
            pinned |= low
        return solution

    # two passes: what the model cannot explain (e.g. a payload picked up during a trial) counts as noise
    # in the second, and correlated residuals count as fewer samples (an AR(1) effective sample size), so
    # the prior keeps its say where the data are not what the model describes or say less than their count
    solution = solve(noise)
    residual = (flat_design @ solution).reshape(target.shape) - target
    misfit = np.sqrt(np.mean(residual ** 2, axis=0))
    solution = solve(np.hypot(noise, misfit) * np.sqrt(_correlation_factor(residual)))
    parameters = solution[:n_inertial].reshape(nq, 10)
    identified = robot.with_dynamic_parameters(
        parameters, damping=solution[n_inertial:n_inertial + nq], friction=solution[n_inertial + nq:n_inertial + 2 * nq],
        torque_offset=solution[n_inertial + 2 * nq:n_inertial + 3 * nq],
        spring_coefficients=solution[n_inertial + 3 * nq:n_model].reshape(len(springs), SPRING_BASIS_SIZE),
        name=robot.name if robot.name.endswith("(identified)") else f"{robot.name} (identified)")
    before = np.sqrt(np.mean((tau - robot.expected_torque(q, qd, qdd)) ** 2, axis=0))
    after = np.sqrt(np.mean((tau - identified.expected_torque(q, qd, qdd)) ** 2, axis=0))
    return Identification(identified, before, after, noise)


def choose_link_prior(robot: Robot, folds: list[tuple[list[SampleLog], list[SampleLog]]], *,
                      torque_noise=None, max_gap: float = 0.2) -> tuple[float, list[Robot], np.ndarray]:
    """The links' prior spread by cross-validation: :data:`LINK_PRIOR_SCALE` (the URDF's links trusted) unless
    :data:`LOOSE_LINK_PRIOR_SCALE` fits the held-out folds clearly better on some joint (its RMS error more than
    10 % + 0.1 N·m lower: e.g. Baxter's idle left arm, whose s1 the tight prior leaves 6 N·m off). Returns the
    scale, the models identified on each fold's fit trials with it, and the held-out RMS error (nq,) N·m."""
    results = {}
    for scale in (LINK_PRIOR_SCALE, LOOSE_LINK_PRIOR_SCALE):
        robots, squared, count = [], 0.0, 0
        for fit, held in folds:
            model = identify_dynamics(robot, fit, torque_noise=torque_noise, max_gap=max_gap,
                                      link_prior_scale=scale).robot
            n = sum(len(log) for log in held)
            squared = squared + model_rms_error(model, held, max_gap=max_gap) ** 2 * n
            count += n
            robots.append(model)
        results[scale] = (robots, np.sqrt(squared / count))
    tight, loose = results[LINK_PRIOR_SCALE][1], results[LOOSE_LINK_PRIOR_SCALE][1]
    scale = LOOSE_LINK_PRIOR_SCALE if np.any(tight > 1.1 * loose + 0.1) else LINK_PRIOR_SCALE
    return scale, *results[scale]


def lag1_autocorrelation(residual: np.ndarray) -> np.ndarray:
    """ρ per joint (nq,), the lag-1 autocorrelation of the rows (T, nq) of a residual (rows with NaN are
    dropped), clipped to [0, 0.999]."""
    residual = residual[np.isfinite(residual).all(axis=1)]
    if len(residual) < 3:
        return np.zeros(residual.shape[1])
    centred = residual - residual.mean(axis=0)
    variance = np.sum(centred ** 2, axis=0)
    rho = np.sum(centred[1:] * centred[:-1], axis=0) / np.maximum(variance, 1e-300)
    return np.clip(rho, 0.0, 0.999)


def _correlation_factor(residual: np.ndarray) -> np.ndarray:
    """(1 + ρ) / (1 − ρ) per joint, ρ the lag-1 autocorrelation of the residual rows (T, nq): how many
    samples count as one in an AR(1) sequence (1 for white noise)."""
    rho = lag1_autocorrelation(residual)
    return (1.0 + rho) / (1.0 - rho)


def threshold_for_rate(values: np.ndarray, *, false_alarms_per_hour: float, samples_per_hour: float,
                       tail_fraction: float = 0.05, margin: float = 0.2) -> float:
    """A threshold that collision-free ``values`` exceed at about ``false_alarms_per_hour`` onsets per hour.

    Peaks over threshold: the values above their ``1 − tail_fraction`` quantile u are fitted by a generalized
    Pareto distribution (probability-weighted moments; its shape ξ kept in [:data:`MIN_TAIL_SHAPE`, 0]: a little
    lighter than exponential where the data say so, never heavier, so spikes do not make it explode), and the
    exceedance probability is extrapolated from it. (Measured: for |N(0, 1)| values and p = 2.8·10⁻⁸ it gives
    5.1–5.2 against the exact 5.55, the exponential tail 7.4; on real Baxter recordings the exponential tail set
    thresholds 1.4–2× the largest held-out residual.) Onsets, not samples, are counted: the rate of exceedance runs is the extremal index
    θ (runs of the values over u per value over u) times the rate of exceedances. The result is never below
    the largest value seen, plus ``margin`` times its distance from the median.

    Parameters
    ----------
    values : (T,) array, the detector's score on collision-free samples in time order (NaN = not evaluated,
        ignored; it ends a run)
    false_alarms_per_hour : float, target rate (1/h)
    samples_per_hour : float, evaluated samples per hour of operation
    """
    x = np.asarray(values, dtype=float)
    finite = np.isfinite(x)
    values_seen = x[finite]
    if values_seen.size < 200:
        raise InputError(f"samples: need at least 200 evaluated collision-free samples to set a threshold, "
                         f"got {values_seen.size}")
    u = float(np.quantile(values_seen, 1.0 - tail_fraction))
    over = x > u  # NaN (not evaluated) is never over: it ends a run
    excess = np.sort(values_seen[values_seen > u] - u)
    p_u = excess.size / values_seen.size
    runs = int(np.sum(over & ~np.concatenate([[False], over[:-1]])))
    extremal_index = runs / max(int(over.sum()), 1)
    p_target = false_alarms_per_hour / (samples_per_hour * max(extremal_index, 1e-6))
    scale, shape = _generalized_pareto_pwm(excess)
    if p_target < p_u and scale > 0:
        ratio = p_u / p_target
        threshold = u + (scale * math.log(ratio) if abs(shape) < 1e-9 else scale / shape * (ratio ** shape - 1.0))
    else:
        threshold = float(np.quantile(values_seen, 1.0 - min(p_target, 1.0)))
    largest, median = float(values_seen.max()), float(np.median(values_seen))
    return max(threshold, largest + margin * (largest - median))


def _generalized_pareto_pwm(excess: np.ndarray) -> tuple[float, float]:
    """Scale σ and shape ξ (clipped to [:data:`MIN_TAIL_SHAPE`, 0]) of a generalized Pareto fit to ``excess`` (sorted, ≥ 0) by
    probability-weighted moments (Hosking & Wallis 1987); (mean, 0) — exponential — for fewer than 10 values."""
    n = excess.size
    if n < 10:
        return (float(np.mean(excess)) if n else 0.0), 0.0
    a0 = float(np.mean(excess))
    a1 = float(np.mean(excess * (n - np.arange(1, n + 1)) / (n - 1)))
    if a0 - 2.0 * a1 <= 0:
        return a0, 0.0
    k = a0 / (a0 - 2.0 * a1) - 2.0   # Hosking's k = −ξ
    shape = float(np.clip(-k, MIN_TAIL_SHAPE, 0.0))
    scale = a0 * (1.0 - shape)       # the mean excess of a GPD is σ / (1 − ξ)
    return scale, shape


#: In calibration data, a load announced as unknown is left out for this long (s) from when it weighs on the hand
#: (the object still coming off its support), and not used for its estimate.
LIFT_S = 0.5
#: A load-free stretch shorter than this (s) does not go into the model the unknown loads are estimated with.
MIN_FREE_S = 2.0


def _announced_masses(log: SampleLog) -> tuple[np.ndarray, list]:
    """Per sample of ``log``: the announced mass (kg; NaN: unknown; 0 before any announcement) and the
    announcement in force (None before any)."""
    mass = np.zeros(len(log))
    active: list = [None] * len(log)
    for a, b in zip(log.announcements, list(log.announcements[1:]) + [None]):
        inside = (log.t >= a.t) & (log.t < (b.t if b is not None else np.inf))
        mass[inside] = a.mass_kg
        for i in np.flatnonzero(inside):
            active[i] = a
    return mass, active


def take_out_announced_loads(robot: Robot, trials: list[SampleLog], *, max_gap: float = 0.2,
                             torque_noise: float | np.ndarray | None = None) -> tuple[list[SampleLog], list[dict]]:
    """Calibration data with the loads their announcements name (``SampleLog.announcements``) taken out of the
    measured joint torques, so that the model and the thresholds are those of the arm alone (the detector then
    carries the load it is told of: ``Detector.set_payload``).

    A known load's torque −A(q, q̇, q̈) θ (:func:`torquewatch.detect.payload.load_regressor`, offline derivatives) is
    taken out where it is announced. A load of unknown mass is estimated per stretch, from the arm's model identified
    on the load-free stretches (τ − model = −A θ), the first :data:`LIFT_S` s of it left out of the data. Returns the
    corrected trials (without announcements) and, per loaded stretch, what was taken out."""
    from .payload import LOAD_ON_KG, LOAD_ON_SAMPLES, LoadFit, load_regressor

    if not any(log.announcements for log in trials):
        return trials, []
    model = None
    if any(np.isnan(a.mass_kg) for log in trials for a in log.announcements):
        free = []
        for log in trials:
            mass, _ = _announced_masses(log)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], (mass == 0).astype(int), [0]])))
            for start, stop in zip(edges[::2], edges[1::2]):
                if log.t[stop - 1] - log.t[start] >= MIN_FREE_S:
                    free.append(log.select(slice(start, stop)))
        if not free:
            raise InputError("announcements: a load of unknown mass needs load-free stretches of at least "
                             f"{MIN_FREE_S:g} s to be estimated from")
        model = identify_dynamics(robot, free, max_gap=max_gap, torque_noise=torque_noise).robot
    corrected, loads = [], []
    for k, log in enumerate(trials):
        mass, active = _announced_masses(log)
        if not np.any(mass != 0):
            corrected.append(dataclasses.replace(log, announcements=()))
            continue
        qd, qdd = offline_derivatives(log, window_s=0.15, max_gap=max_gap)
        tau = log.tau.copy()
        keep = np.ones(len(log), bool)
        for announcement in dict.fromkeys(a for a in active if a is not None):
            rows = np.flatnonzero([a is announcement for a in active])
            if announcement.mass_kg == 0.0 or not rows.size:
                continue
            regressors = [load_regressor(robot, log.q[i], qd[i], qdd[i]) for i in rows]
            if announcement.unknown:
                expected = model.expected_torque(log.q[rows], qd[rows], qdd[rows])
                # the load is in the hand from when single samples weigh LOAD_ON_KG, three in a row (the object may
                # leave its support a second after the grasp); the lift, LIFT_S after it, is left out
                weighing = np.zeros(len(rows), int)
                for i in range(len(rows)):
                    single = LoadFit(robot.tool_point, np.ones(robot.nq))
                    if np.all(np.isfinite(expected[i])) and np.all(np.isfinite(regressors[i])):
                        single.add(regressors[i], expected[i] - log.tau[rows[i]])
                        heavy = single.solve()[0][0] >= LOAD_ON_KG
                        weighing[i] = (weighing[i - 1] + 1 if i else 1) if heavy else 0
                on = np.flatnonzero(weighing >= LOAD_ON_SAMPLES)
                on_t = log.t[rows[on[0]]] if on.size else announcement.t
                lifting = log.t[rows] < on_t + LIFT_S
                keep[rows[lifting]] = False
                fit = LoadFit(robot.tool_point, np.ones(robot.nq))
                for i, row in enumerate(rows):
                    if not lifting[i] and np.all(np.isfinite(expected[i])) and np.all(np.isfinite(regressors[i])):
                        fit.add(regressors[i], expected[i] - log.tau[row])  # τ = model − A θ
                if fit.count < 10:
                    keep[rows] = False
                    continue
                payload, _ = fit.payload(source="estimated", t=float(announcement.t))
                theta = payload.parameters
            else:
                com = robot.tool_point if announcement.com is None else np.asarray(announcement.com)
                theta = np.concatenate([[announcement.mass_kg], announcement.mass_kg * com])
                payload = None
            for i, row in enumerate(rows):
                tau[row] = log.tau[row] + regressors[i] @ theta
            loads.append({"trial": k, "t": float(announcement.t), "duration_s": float(log.t[rows[-1]] - log.t[rows[0]]),
                          "mass_kg": float(theta[0]), "com_m": (theta[1:] / theta[0]).tolist(),
                          "source": "announced" if payload is None else "estimated",
                          "mass_std_kg": None if payload is None else payload.mass_std_kg})
        fixed = dataclasses.replace(log, tau=tau, announcements=())
        corrected.append(fixed.select(keep) if not keep.all() else fixed)
    return corrected, loads
