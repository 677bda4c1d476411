"""Calibration: identify the arm's dynamic parameters from collision-free samples, and pick thresholds
for a target false-alarm rate.

Identification is maximum a posteriori least squares on Pinocchio's joint-torque regressor Y(q, q̇, q̈):

    τ − armature·q̈ = Y π + D q̇ + F_c sign(q̇) + noise,    π ~ N(π_URDF, diag(s²))

with 10 inertial parameters per link (mass, first moments, inertia about the joint origin), viscous
damping D and Coulomb friction F_c per joint. The prior is physical: link masses within ~10 %, centres
of mass within ~2 cm, and the last link may carry an unmodelled gripper or payload (~1 kg within
0.15 m). It keeps what the data cannot see (e.g. rotational inertia in static poses) at the URDF's
values, while the mass and centre-of-mass errors and the payload, which a constant torque bias cannot
absorb, are fitted. Masses stay above a fifth of their URDF value (active-set re-solve).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..model import Robot, smooth_sign
from ..samples import InputError, SampleLog
from .filters import offline_derivatives

__all__ = ["Identification", "identify_dynamics", "model_rms_error", "prior_std", "threshold_for_rate"]

MASS_RELATIVE_STD = 0.1     # of each link mass
COM_STD_M = 0.02            # centre-of-mass uncertainty (m)
PAYLOAD_STD_KG = 1.0        # unmodelled gripper / payload on the last link (kg)
PAYLOAD_REACH_M = 0.15      # ... within this distance of the last link's frame (m)
INERTIA_RELATIVE_STD = 0.3  # of each rotational inertia entry (floor 0.01 kg·m²)
FRICTION_STD = 0.5          # damping (N·m·s/rad) and Coulomb friction (N·m)
MIN_MASS_FRACTION = 0.2     # identified masses stay above this fraction of the URDF's


def prior_std(robot: Robot) -> np.ndarray:
    """Prior standard deviations of [π (10 nq), damping (nq), Coulomb (nq)] (SI units)."""
    params = robot.dynamic_parameters()
    std = np.empty_like(params)
    mass = params[:, 0]
    std[:, 0] = MASS_RELATIVE_STD * mass
    std[:, 1:4] = (mass * COM_STD_M + MASS_RELATIVE_STD * np.abs(params[:, 1:4]).max(axis=1))[:, None]
    std[:, 4:] = INERTIA_RELATIVE_STD * np.maximum(np.abs(params[:, 4:]), 0.01)
    std[-1, 0] = np.hypot(std[-1, 0], PAYLOAD_STD_KG)
    std[-1, 1:4] = np.hypot(std[-1, 1:4], PAYLOAD_STD_KG * PAYLOAD_REACH_M)
    std[-1, 4:] = np.hypot(std[-1, 4:], PAYLOAD_STD_KG * PAYLOAD_REACH_M ** 2)
    return np.concatenate([std.reshape(-1), np.full(2 * robot.nq, FRICTION_STD)])


@dataclass(frozen=True)
class Identification:
    robot: Robot
    rms_before_nm: np.ndarray
    rms_after_nm: np.ndarray


def _predicted(robot: Robot, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    return robot.inverse_dynamics(q, qd, qdd) + robot.joint_friction(qd)


def _rows(log: SampleLog, max_samples: int) -> np.ndarray:
    finite = np.all(np.isfinite(log.q), axis=1) & np.all(np.isfinite(log.tau), axis=1)
    if log.qd is not None:
        finite &= np.all(np.isfinite(log.qd), axis=1)
    index = np.flatnonzero(finite)
    if index.size < 50:
        raise InputError(f"samples: need at least 50 finite collision-free samples, got {index.size}")
    if index.size > max_samples:
        index = index[np.linspace(0, index.size - 1, max_samples).astype(int)]
    return index


def model_rms_error(robot: Robot, log: SampleLog) -> np.ndarray:
    """RMS of τ − (RNEA + friction) per joint over the log (N·m), (nq,)."""
    qd, qdd = offline_derivatives(log)
    index = _rows(log, len(log))
    error = log.tau[index] - _predicted(robot, log.q[index], qd[index], qdd[index])
    return np.sqrt(np.mean(error ** 2, axis=0))


def identify_dynamics(robot: Robot, log: SampleLog, *, torque_noise: float = 0.5,
                      max_samples: int = 3000) -> Identification:
    """Identify link inertial parameters, damping and Coulomb friction (MAP least squares).

    Parameters
    ----------
    robot : Robot, the nominal model (its URDF values are the prior mean, see :func:`prior_std`)
    log : SampleLog, collision-free samples (T, nq); velocities and accelerations are estimated offline
    torque_noise : float, joint-torque noise standard deviation (N·m)
    max_samples : int, at most this many samples (evenly spaced) enter the fit

    Raises
    ------
    InputError
        Too few finite samples, non-increasing or non-uniform time.
    """
    nq = robot.nq
    qd_all, qdd_all = offline_derivatives(log, window_s=0.15)
    index = _rows(log, max_samples)
    q, qd, qdd, tau = log.q[index], qd_all[index], qdd_all[index], log.tau[index]
    model = robot.pin_model
    data = model.createData()
    n_inertial = 10 * nq
    design = np.zeros((index.size * nq, n_inertial + 2 * nq))
    for k in range(index.size):
        rows = slice(k * nq, (k + 1) * nq)
        design[rows, :n_inertial] = pin.computeJointTorqueRegressor(model, data, q[k], qd[k], qdd[k])
        design[rows, n_inertial:n_inertial + nq] = np.diag(qd[k])
        design[rows, n_inertial + nq:] = np.diag(smooth_sign(qd[k]))
    target = (tau - robot.armature * qdd).reshape(-1)
    prior_mean = np.concatenate([robot.dynamic_parameters().reshape(-1), robot.damping, robot.friction])
    std = prior_std(robot)
    # normal equations of ||(A π − b)/σ||² + ||(π − π₀)/s||²; masses below their bound are pinned there
    weighted = design / torque_noise
    normal = weighted.T @ weighted
    rhs = weighted.T @ (target / torque_noise)
    min_mass = MIN_MASS_FRACTION * prior_mean[0:n_inertial:10]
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
    parameters = solution[:n_inertial].reshape(nq, 10)
    damping = solution[n_inertial:n_inertial + nq]
    friction = solution[n_inertial + nq:]
    identified = robot.with_dynamic_parameters(parameters, damping=damping, friction=friction,
                                               name=f"{robot.name} (identified)")
    before = np.sqrt(np.mean((tau - _predicted(robot, q, qd, qdd)) ** 2, axis=0))
    after = np.sqrt(np.mean((tau - _predicted(identified, q, qd, qdd)) ** 2, axis=0))
    return Identification(identified, before, after)


def threshold_for_rate(values: np.ndarray, *, false_alarms_per_hour: float, samples_per_hour: float,
                       tail_fraction: float = 0.05, margin: float = 0.1) -> float:
    """A threshold that collision-free ``values`` exceed at about ``false_alarms_per_hour`` onsets per hour.

    The exceedance probability per sample is extrapolated from an exponential fit to the top
    ``tail_fraction`` of the values (a peaks-over-threshold model; conservative for Gaussian-like
    tails), each exceedance counted as an alarm onset (conservative for correlated scores). The result
    is never below the largest value seen, plus ``margin`` times its distance from the median.

    Parameters
    ----------
    values : (T,) array, the detector's score on collision-free samples (NaN = not evaluated, ignored)
    false_alarms_per_hour : float, target rate (1/h)
    samples_per_hour : float, evaluated samples per hour of operation
    """
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if x.size < 200:
        raise InputError(f"samples: need at least 200 evaluated collision-free samples to set a threshold, "
                         f"got {x.size}")
    p_target = false_alarms_per_hour / samples_per_hour
    u = float(np.quantile(x, 1.0 - tail_fraction))
    excess = x[x > u] - u
    p_u = excess.size / x.size
    beta = float(np.mean(excess)) if excess.size else 0.0
    if p_target < p_u and beta > 0:
        threshold = u + beta * math.log(p_u / p_target)
    else:
        threshold = float(np.quantile(x, 1.0 - min(p_target, 1.0)))
    largest, median = float(x.max()), float(np.median(x))
    return max(threshold, largest + margin * (largest - median))
