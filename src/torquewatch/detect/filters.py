"""Signal helpers shared by the detectors: first-order low-pass gains and joint-state derivatives."""

from __future__ import annotations

import math

import numpy as np

from ..samples import InputError, SampleLog

__all__ = ["lowpass_gain", "DerivativeFilter", "offline_derivatives"]


def lowpass_gain(cutoff_hz: float, dt: float) -> float:
    """Gain a of the discrete first-order low-pass y += a (x - y) with cut-off ``cutoff_hz`` at step ``dt`` s."""
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * dt)


class DerivativeFilter:
    """Online joint velocity and acceleration estimates (rad/s, rad/s²), each low-passed at ``cutoff_hz``.

    The velocity is the measured one when given, else the finite difference of q; the acceleration is
    the finite difference of the filtered velocity. Both lag by about 1/(2π cutoff) s.
    """

    def __init__(self, cutoff_hz: float) -> None:
        self.cutoff_hz = cutoff_hz
        self.qd: np.ndarray | None = None
        self.qdd: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None

    def restart(self, q: np.ndarray, qd: np.ndarray | None) -> None:
        self.qd = np.zeros_like(q) if qd is None else qd.copy()
        self.qdd = np.zeros_like(q)
        self._q_prev = q.copy()

    def step(self, q: np.ndarray, qd: np.ndarray | None, dt: float) -> None:
        raw = (q - self._q_prev) / dt if qd is None else qd
        a = lowpass_gain(self.cutoff_hz, dt)
        qd_prev = self.qd
        self.qd = qd_prev + a * (raw - qd_prev)
        self.qdd = self.qdd + a * ((self.qd - qd_prev) / dt - self.qdd)
        self._q_prev = q.copy()


def offline_derivatives(log: SampleLog, *, window_s: float = 0.07) -> tuple[np.ndarray, np.ndarray]:
    """Zero-lag joint velocity and acceleration of a whole log (Savitzky–Golay), (T, nq) each.

    Raises
    ------
    InputError
        When time does not increase or the sampling is far from uniform.
    """
    from scipy.signal import savgol_filter

    dt = np.diff(log.t)
    if len(log) < 9:
        raise InputError(f"samples: need at least 9 samples to differentiate, got {len(log)}")
    if np.any(dt <= 0):
        raise InputError(f"t: time does not increase at sample {int(np.argmax(dt <= 0)) + 1}")
    step = float(np.median(dt))
    if np.any(np.abs(dt - step) > 0.5 * step):
        raise InputError("t: sampling is not uniform (gaps or jitter above 50 % of the median period)")
    window = max(5, int(round(window_s / step)) | 1)
    if log.qd is not None:
        qd = savgol_filter(log.qd, window, 2, axis=0)
        qdd = savgol_filter(log.qd, window, 2, deriv=1, delta=step, axis=0)
    else:
        qd = savgol_filter(log.q, window, 3, deriv=1, delta=step, axis=0)
        qdd = savgol_filter(log.q, window, 3, deriv=2, delta=step, axis=0)
    return qd, qdd
