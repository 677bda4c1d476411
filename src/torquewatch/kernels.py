"""Pure batched dynamics kernels over ``(N, nq)`` arrays (compiled, SIMD over configurations).

The compiled code (``torquewatch._kernels``) takes C-contiguous arrays (converting inputs of other dtypes or
layouts), refuses wrong shapes and reports a NaN or inf without saying where; the functions here turn each refusal
into an :class:`InputError` naming the field (and the index of a non-finite value), and return new arrays (or
fill ``out``). An ``(nq,)`` input returns ``(nq,)``.
Use them through :class:`torquewatch.Robot` unless you hold a ``ChainKernels`` yourself.
"""

from __future__ import annotations

import numpy as np

from . import _kernels
from .samples import InputError, as_joint_array

__all__ = ["ChainKernels", "gravity", "inverse_dynamics", "seed_pf_step", "draw_truncated_normal",
           "resampling_offset", "draw_birth_uniforms"]

ChainKernels = _kernels.ChainKernels
MAX_JOINTS: int = _kernels.MAX_JOINTS


def _out(out: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if out is None:
        return np.empty(shape)
    if (not isinstance(out, np.ndarray) or out.shape != shape or out.dtype != np.float64
            or not out.flags.c_contiguous or not out.flags.writeable):
        raise InputError(f"out: expected a writable C-contiguous float64 array of shape {shape}")
    return out


def _joint_array(value: object, field: str, nq: int) -> np.ndarray:
    """Shape-checked float64 C-contiguous (nq,) or (N, nq); finiteness is checked by the kernel."""
    if (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.flags.c_contiguous
            and value.ndim in (1, 2) and value.shape[-1] == nq):
        return value
    return as_joint_array(value, field, nq, check_finite=False)


def _raise_non_finite(nq: int, **arrays: object) -> None:
    for field, value in arrays.items():  # arrays or anything the binding converted (lists)
        as_joint_array(value, field, nq)  # raises InputError naming field and index
    raise InputError("non-finite input")  # unreachable: the kernel saw a NaN or inf


def gravity(chain: ChainKernels, q: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Generalized gravity torque g(q).

    Parameters
    ----------
    chain : ChainKernels
        Compiled constants of the robot.
    q : (nq,) or (N, nq) array
        Joint angles (rad).
    out : array shaped like ``q``, optional
        Written in place and returned.

    Returns
    -------
    (nq,) or (N, nq) array
        Joint torques (N·m) that hold the arm still against gravity.

    Raises
    ------
    InputError
        Wrong shape or a NaN/inf value (the message names ``q`` and the index).
    """
    try:  # an (nq,) or (N, nq) array (of any dtype and layout: the binding converts it) takes no Python checks
        result = np.empty(q.shape) if out is None else out
        finite = chain.gravity(q, result)
    except (AttributeError, TypeError, ValueError):  # not an array, a wrong shape, or `out` unusable: say which
        q = _joint_array(q, "q", chain.nq)
        result = _out(out, q.shape)
        finite = chain.gravity(q, result)
    if not finite:
        _raise_non_finite(chain.nq, q=q)
    return result


def inverse_dynamics(chain: ChainKernels, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, *,
                     out: np.ndarray | None = None) -> np.ndarray:
    """Inverse dynamics by RNEA: τ = M(q) q̈ + C(q, q̇) q̇ + g(q) (+ armature · q̈).

    Parameters
    ----------
    q, qd, qdd : (nq,) or (N, nq) arrays, all the same shape
        Joint angles (rad), velocities (rad/s) and accelerations (rad/s²).

    Returns
    -------
    (nq,) or (N, nq) array
        Joint torques (N·m). Joint damping and friction are not included (as in Pinocchio's rnea);
        see :meth:`torquewatch.Robot.joint_friction`.

    Raises
    ------
    InputError
        Wrong or mismatched shapes, or a NaN/inf value (the message names the field).
    """
    try:  # as in gravity: arrays of the right shapes take no Python checks
        result = np.empty(q.shape) if out is None else out
        finite = chain.inverse_dynamics(q, qd, qdd, result)
    except (AttributeError, TypeError, ValueError):
        q = _joint_array(q, "q", chain.nq)
        qd = _joint_array(qd, "qd", chain.nq)
        qdd = _joint_array(qdd, "qdd", chain.nq)
        for name, arr in (("qd", qd), ("qdd", qdd)):
            if arr.shape != q.shape:
                raise InputError(f"{name}: expected the shape of q {q.shape}, got {arr.shape}")
        result = _out(out, q.shape)
        finite = chain.inverse_dynamics(q, qd, qdd, result)
    if not finite:
        _raise_non_finite(chain.nq, q=q, qd=qd, qdd=qdd)
    return result


def draw_truncated_normal(seed: int, step: int, count: int) -> np.ndarray:
    """The standard normal draws truncated at ±3 that ``seed_pf_step`` uses for (seed, step): (count,)."""
    out = np.empty(count)
    _kernels.draw_truncated_normal(seed, step, out)
    return out


def draw_birth_uniforms(seed: int, step: int, count: int) -> np.ndarray:
    """The uniforms in (0, 1) the contact particle update draws for (seed, step): (count,); particle i uses
    4 i (reborn?), 4 i + 1 (link), 4 i + 2 and 4 i + 3 (surface point)."""
    out = np.empty(count)
    _kernels.draw_birth_uniforms(seed, step, out)
    return out


def resampling_offset(seed: int, step: int) -> float:
    """The systematic-resampling offset u0 in (0, 1) that ``seed_pf_step`` uses for (seed, step)."""
    return float(_kernels.resampling_offset(seed, step))


def seed_pf_step(chain: ChainKernels, q_ref: np.ndarray, tau: np.ndarray, *, sigma_q: float, sigma_tau: float,
                 n_particles: int, seed: int, step: int) -> dict[str, np.ndarray | float]:
    """One update of the seed's particle filter (DESIGN §3), validated; returns all of its outputs.

    Parameters
    ----------
    q_ref : (nq,) rad, the prior's centre (measured or commanded angles)
    tau : (nq,) N·m, measured joint torques
    sigma_q : rad, prior standard deviation (truncated at ±3 sigma_q)
    sigma_tau : N·m, likelihood standard deviation per joint
    n_particles : int;  seed, step : the random stream (draws are a function of both)

    Returns
    -------
    dict with ``log_eta`` (log of the average likelihood), ``prior`` (N, nq), ``loglik`` (N,),
    ``particles`` (resampled, (N, nq)), ``mean`` (posterior mean angle, (nq,)) and
    ``predicted`` (posterior mean of g(x), (nq,)).
    """
    q_ref = as_joint_array(q_ref, "q_ref", chain.nq, allow_single=True)
    tau = as_joint_array(tau, "tau", chain.nq, allow_single=True)
    if q_ref.ndim != 1 or tau.ndim != 1:
        raise InputError("q_ref, tau: expected single (nq,) vectors")
    if not (sigma_q >= 0 and sigma_tau > 0 and n_particles >= 1):
        raise InputError("sigma_q >= 0, sigma_tau > 0 and n_particles >= 1 are required")
    nq = chain.nq
    out = {"particles": np.empty((n_particles, nq)), "loglik": np.empty(n_particles),
           "prior": np.empty((n_particles, nq)), "mean": np.empty(nq), "predicted": np.empty(nq)}
    out["log_eta"] = chain.seed_pf_step(q_ref, tau, sigma_q, sigma_tau, seed, step, out["particles"],
                                        out["loglik"], out["prior"], out["mean"], out["predicted"])
    return out
