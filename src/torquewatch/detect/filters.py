"""Signal helpers shared by the detectors: first-order low-pass gains and joint-state derivatives."""

from __future__ import annotations

import math

import numpy as np

from ..samples import InputError, SampleLog

__all__ = ["lowpass_gain", "DerivativeFilter", "offline_derivatives", "segments", "torque_noise"]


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


def segments(t: np.ndarray, max_gap: float) -> list[slice]:
    """Runs of samples without a gap longer than ``max_gap`` s between neighbours, as slices of ``t``."""
    breaks = np.flatnonzero(np.diff(t) > max_gap) + 1
    edges = [0, *breaks.tolist(), len(t)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def offline_derivatives(log: SampleLog, *, window_s: float = 0.07,
                        max_gap: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Zero-lag joint velocity and acceleration of a whole log, (T, nq) each, from its actual time stamps.

    Any sampling jitter is fine: each run of samples between gaps longer than ``max_gap`` s is resampled
    (linear interpolation) onto a uniform grid at its median period, smoothed and differentiated there
    (Savitzky–Golay over ``window_s`` s) and read back at the sample times. Measured velocities are used when
    the log has them (smoothed, and differentiated for the acceleration); otherwise q is differentiated
    twice. Samples in runs too short to differentiate (under 9 samples) get NaN.

    Raises
    ------
    InputError
        When time does not increase, or no run of samples is long enough.
    """
    from scipy.signal import savgol_filter

    t = log.t
    dt = np.diff(t)
    if len(log) < 9:
        raise InputError(f"samples: need at least 9 samples to differentiate, got {len(log)}")
    if np.any(~np.isfinite(t)):
        raise InputError(f"t: non-finite time stamp at sample {int(np.argmax(~np.isfinite(t)))}")
    if np.any(dt <= 0):
        raise InputError(f"t: time does not increase at sample {int(np.argmax(dt <= 0)) + 1}")
    qd_out = np.full(log.q.shape, np.nan)
    qdd_out = np.full(log.q.shape, np.nan)
    for run in segments(t, max_gap):
        tt = t[run]
        if tt.size < 9:
            continue
        step = float(np.median(np.diff(tt)))
        grid = tt[0] + step * np.arange(int(np.floor((tt[-1] - tt[0]) / step + 1e-9)) + 1)
        if grid.size < 9:
            continue
        window = min(max(5, int(round(window_s / step)) | 1), grid.size - (1 - grid.size % 2))
        source = log.qd[run] if log.qd is not None else log.q[run]
        finite = np.all(np.isfinite(source), axis=1)
        if finite.sum() < 9:
            continue
        resampled = np.column_stack([np.interp(grid, tt[finite], source[finite, j]) for j in range(log.nq)])
        if log.qd is not None:
            qd_grid = savgol_filter(resampled, window, 2, axis=0)
            qdd_grid = savgol_filter(resampled, window, 2, deriv=1, delta=step, axis=0)
        else:
            qd_grid = savgol_filter(resampled, window, 3, deriv=1, delta=step, axis=0)
            qdd_grid = savgol_filter(resampled, window, 3, deriv=2, delta=step, axis=0)
        inside = np.clip(tt, grid[0], grid[-1])
        qd_out[run] = np.column_stack([np.interp(inside, grid, qd_grid[:, j]) for j in range(log.nq)])
        qdd_out[run] = np.column_stack([np.interp(inside, grid, qdd_grid[:, j]) for j in range(log.nq)])
    if not np.isfinite(qd_out).any():
        raise InputError(f"t: no run of at least 9 samples without a gap over {max_gap} s")
    return qd_out, qdd_out


def torque_noise(log: SampleLog, *, window_s: float = 0.15, max_gap: float = 0.2) -> np.ndarray:
    """Joint-torque sensor noise estimated from the data, (nq,) N·m: the RMS of τ minus its own smoothed
    version (Savitzky–Golay over ``window_s`` s on each run between gaps), corrected for the noise the
    smoother passes. Motion and model error do not enter (they are smooth at this scale)."""
    from scipy.signal import savgol_filter

    residuals = []
    for run in segments(log.t, max_gap):
        tau = log.tau[run]
        tau = tau[np.all(np.isfinite(tau), axis=1)]
        step = float(np.median(np.diff(log.t[run]))) if tau.shape[0] > 1 else 0.0
        if tau.shape[0] < 15 or step <= 0:
            continue
        window = min(max(7, int(round(window_s / step)) | 1), tau.shape[0] - (1 - tau.shape[0] % 2))
        smooth = savgol_filter(tau, window, 2, axis=0)
        passed = 3.0 / window  # fraction of white-noise variance an order-2 smoother keeps
        residuals.append((tau - smooth) / np.sqrt(1.0 - passed))
    if not residuals:
        raise InputError("samples: need a run of at least 15 samples to estimate the torque noise")
    return np.sqrt(np.mean(np.concatenate(residuals) ** 2, axis=0))
