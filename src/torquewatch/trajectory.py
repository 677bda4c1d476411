"""Point-to-point trajectories shared by the simulator's setpoints and the synthetic streams."""

from __future__ import annotations

import numpy as np

__all__ = ["quintic", "quintic_position"]


def quintic(p0: np.ndarray, p1: np.ndarray, duration: float, t: np.ndarray, *,
            v0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The quintic from (p0, v0, a = 0) to (p1, v = 0, a = 0) in ``duration`` s, at times t (T,) s.

    Parameters
    ----------
    p0, p1 : (nq,) rad;  v0 : (nq,) rad/s, default 0 (rest to rest)

    Returns
    -------
    q, qd, qdd : (T, nq) each (rad, rad/s, rad/s²); times outside [0, duration] are clamped to it.
    """
    p0, v0, tau, c3, c4, c5 = _quintic_coefficients(p0, p1, duration, t, v0)
    q = p0 + v0 * tau + c3 * tau**3 + c4 * tau**4 + c5 * tau**5
    qd = v0 + 3 * c3 * tau**2 + 4 * c4 * tau**3 + 5 * c5 * tau**4
    qdd = 6 * c3 * tau + 12 * c4 * tau**2 + 20 * c5 * tau**3
    return q, qd, qdd


def quintic_position(p0: np.ndarray, p1: np.ndarray, duration: float, t: np.ndarray, *,
                     v0: np.ndarray | None = None) -> np.ndarray:
    """The positions (T, nq) rad of :func:`quintic` alone (the same values, less than half the work)."""
    p0, v0, tau, c3, c4, c5 = _quintic_coefficients(p0, p1, duration, t, v0)
    return p0 + v0 * tau + c3 * tau**3 + c4 * tau**4 + c5 * tau**5


def _quintic_coefficients(p0, p1, duration, t, v0):
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    v0 = np.zeros_like(p0) if v0 is None else np.asarray(v0, dtype=float)
    tau = np.clip(np.asarray(t, dtype=float), 0.0, duration)[:, None]
    # q = p0 + v0 τ + c3 τ³ + c4 τ⁴ + c5 τ⁵ with q(T) = p1, q̇(T) = q̈(T) = 0, and h = p1 − p0 − v0 T
    h = p1 - p0 - v0 * duration
    c3 = (10 * h + 4 * v0 * duration) / duration**3
    c4 = (-15 * h - 7 * v0 * duration) / duration**4
    c5 = (6 * h + 3 * v0 * duration) / duration**5
    return p0, v0, tau, c3, c4, c5
