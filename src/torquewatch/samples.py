"""Samples of proprioception, input validation and the library's error type.

Validation happens once, at the public boundary: the checkers here return clean ``float64``
C-contiguous arrays or raise :class:`InputError` naming the offending field. Kernels trust their
inputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["InputError", "Sample", "as_joint_array", "as_joint_vector"]


class InputError(ValueError):
    """Bad input to a torquewatch function: the message names the field (or file) at fault."""


def as_joint_array(value: Any, field: str, nq: int, *, allow_single: bool = True,
                   check_finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float64 array of shape ``(nq,)`` or ``(N, nq)``.

    Raises
    ------
    InputError
        If it is not numeric, has the wrong shape or (with ``check_finite``) holds NaN or inf.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InputError(f"{field}: expected an array of numbers, got {type(value).__name__}") from err
    if arr.ndim == 1 and allow_single:
        if arr.shape[0] != nq:
            raise InputError(f"{field}: expected {nq} joint values, got {arr.shape[0]}")
    elif arr.ndim == 2:
        if arr.shape[1] != nq:
            raise InputError(f"{field}: expected shape (N, {nq}), got {arr.shape}")
    else:
        expected = f"({nq},) or (N, {nq})" if allow_single else f"(N, {nq})"
        raise InputError(f"{field}: expected shape {expected}, got {arr.shape}")
    if check_finite and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(np.atleast_2d(arr)))[0]
        raise InputError(f"{field}: non-finite value (NaN or inf) at index {tuple(int(i) for i in bad)}")
    return np.ascontiguousarray(arr)


def as_joint_vector(value: Any, field: str, nq: int, *, check_finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float64 array of shape ``(nq,)``; see :func:`as_joint_array`."""
    arr = as_joint_array(value, field, nq, check_finite=check_finite)
    if arr.ndim != 1:
        raise InputError(f"{field}: expected shape ({nq},), got {arr.shape}")
    return arr


@dataclass(frozen=True)
class Sample:
    """One proprioceptive sample, arrays in the robot's ``joint_names`` order.

    Attributes
    ----------
    t : float
        Time stamp (s).
    q : (nq,) array
        Measured joint angles (rad).
    qd : (nq,) array or None
        Measured joint velocities (rad/s); detectors differentiate ``q`` when it is None.
    tau : (nq,) array
        Measured joint torques (N·m), sign convention M q̈ + C q̇ + g = τ + τ_ext.
    q_cmd : (nq,) array or None
        Commanded joint angles (rad), when known.
    """

    t: float
    q: Any
    tau: Any
    qd: Any = None
    q_cmd: Any = None

    def checked(self, nq: int) -> "Sample":
        """Return a copy with float64 arrays of shape ``(nq,)``.

        Shapes and types are checked (:class:`InputError`); values are not: NaN/inf samples are a
        sensor fault that detectors report in their Decision.
        """
        try:
            t = float(self.t)
        except (TypeError, ValueError) as err:
            raise InputError(f"t: expected a number (s), got {type(self.t).__name__}") from err
        fields = {}
        for name in ("q", "tau", "qd", "q_cmd"):
            value = getattr(self, name)
            if value is None:
                if name in ("q", "tau"):
                    raise InputError(f"{name}: required")
                fields[name] = None
            else:
                fields[name] = as_joint_vector(value, name, nq, check_finite=False)
        return Sample(t=t, **fields)

    def fault(self) -> str | None:
        """Name the first non-finite field of a checked sample, or None when all are finite."""
        if not np.isfinite(self.t):
            return "t: non-finite time stamp"
        for name in ("q", "tau", "qd", "q_cmd"):
            value = getattr(self, name)
            if value is not None and not np.all(np.isfinite(value)):
                return f"{name}: non-finite value (NaN or inf)"
        return None
