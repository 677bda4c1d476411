"""Samples of proprioception, input validation and the library's error type.

Validation happens once, at the public boundary: the checkers here return clean ``float64``
C-contiguous arrays or raise :class:`InputError` naming the offending field. Kernels trust their
inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["InputError", "UnreadableFileError", "Sample", "SampleLog", "PayloadAnnouncement", "as_joint_array", "as_joint_vector"]


_FLOAT64 = np.dtype(np.float64)  # numpy's native float64 descriptor (an array's dtype is usually this object)


def _is_joint_vector(value: Any, nq: int) -> bool:
    """A plain ndarray of native float64 and shape (nq,): what a checked sample holds, used as it is."""
    return (type(value) is np.ndarray and (value.dtype is _FLOAT64 or value.dtype == _FLOAT64)
            and value.shape == (nq,))


class InputError(ValueError):
    """Bad input to a torquewatch function: the message names the field (or file) at fault.
    On the command line it exits with ``exit_code`` (1)."""

    exit_code = 1


class UnreadableFileError(InputError):
    """A file that is not what it should be (a garbage bag or log): exit code 2 on the command line."""

    exit_code = 2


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
        """Return the sample with float64 arrays of shape ``(nq,)``: itself when its fields already are, else a
        converted copy.

        Shapes and types are checked (:class:`InputError`); values are not: NaN/inf samples are a
        sensor fault that detectors report in their Decision.
        """
        qd, q_cmd = self.qd, self.q_cmd
        # the common case first (every sample of a stream): float64 arrays of the right shape, nothing to convert
        if (type(self.t) is float and _is_joint_vector(self.q, nq) and _is_joint_vector(self.tau, nq)
                and (qd is None or _is_joint_vector(qd, nq)) and (q_cmd is None or _is_joint_vector(q_cmd, nq))):
            return self
        try:
            t = float(self.t)
        except (TypeError, ValueError) as err:
            raise InputError(f"t: expected a number (s), got {type(self.t).__name__}") from err
        fields = {}
        converted = type(self.t) is not float
        for name in ("q", "tau", "qd", "q_cmd"):
            value = getattr(self, name)
            if value is None:
                if name in ("q", "tau"):
                    raise InputError(f"{name}: required")
                fields[name] = None
            elif _is_joint_vector(value, nq):
                fields[name] = value  # already what we need
            else:
                fields[name] = as_joint_vector(value, name, nq, check_finite=False)
                converted = True
        return Sample(t=t, **fields) if converted else self

    def fault(self) -> str | None:
        """Name the first non-finite field of a checked sample, or None when all are finite."""
        if not math.isfinite(self.t):
            return "t: non-finite time stamp"
        # a sum is finite when every term is (NaN and inf propagate); for 7-element arrays plain Python
        # over tolist() is several times faster than numpy calls, and this runs on every sample
        qd, q_cmd = self.qd, self.q_cmd
        total = sum(self.q.tolist()) + sum(self.tau.tolist())
        if qd is not None:
            total += sum(qd.tolist())
        if q_cmd is not None:
            total += sum(q_cmd.tolist())
        if math.isfinite(total):
            return None
        fields = (("q", self.q), ("tau", self.tau), ("qd", qd), ("q_cmd", q_cmd))
        for name, value in fields:
            if value is not None and not np.all(np.isfinite(value)):
                return f"{name}: non-finite value (NaN or inf)"
        return None  # the sum overflowed; every value is finite


@dataclass(frozen=True)
class PayloadAnnouncement:
    """At time ``t`` (s) the hand carries ``mass_kg`` kg (0: nothing; NaN: a load of unknown mass, to estimate) at
    ``com`` (3,) m in the last link's frame (None: the tool point): ``geometry_msgs/Inertia`` on
    ``/torquewatch/payload``, ``Detector.set_payload``."""

    t: float
    mass_kg: float
    com: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.t)):
            raise InputError(f"announcement t: expected a finite time (s), got {self.t!r}")
        mass = float(self.mass_kg)
        if not (math.isnan(mass) or (math.isfinite(mass) and mass >= 0.0)):
            raise InputError(f"announcement mass_kg: expected >= 0 kg or NaN (unknown), got {self.mass_kg!r}")
        if self.com is not None:
            com = tuple(float(v) for v in self.com)
            if len(com) != 3 or not all(math.isfinite(v) for v in com):
                raise InputError(f"announcement com: expected 3 finite coordinates (m), got {self.com!r}")
            object.__setattr__(self, "com", com)

    @property
    def unknown(self) -> bool:
        return math.isnan(float(self.mass_kg))


@dataclass(frozen=True)
class SampleLog:
    """A stream of samples as named arrays (the ``.npz`` log format), with optional ground truth.

    Attributes
    ----------
    t : (T,) s;  q : (T, nq) rad;  qd : (T, nq) rad/s or None;  tau : (T, nq) N·m;
    q_cmd : (T, nq) rad or None (a NaN row: no command known at that sample; its Sample has q_cmd None)
    contact : (T,) bool or None — ground truth: a contact acts on the arm
    link : (T,) int or None — index of the contact link (-1 when none)
    force : (T, 3) N or None — contact force, world frame
    point : (T, 3) m or None — contact point, world frame
    joint_names : tuple[str, ...]
    payload_kg : (T,) kg or None — ground truth: the mass of the load in the hand
    announcements : what the user's program said about the load, in time order (``/torquewatch/payload``;
        :class:`PayloadAnnouncement`)
    """

    t: np.ndarray
    q: np.ndarray
    tau: np.ndarray
    qd: np.ndarray | None = None
    q_cmd: np.ndarray | None = None
    contact: np.ndarray | None = None
    link: np.ndarray | None = None
    force: np.ndarray | None = None
    point: np.ndarray | None = None
    joint_names: tuple[str, ...] = ()
    payload_kg: np.ndarray | None = None
    announcements: tuple["PayloadAnnouncement", ...] = ()

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1:
            raise InputError(f"t: expected shape (T,), got {t.shape}")
        n = t.shape[0]
        q = np.asarray(self.q, dtype=float)
        if q.ndim != 2 or q.shape[0] != n:
            raise InputError(f"q: expected shape ({n}, nq), got {q.shape}")
        nq = q.shape[1]
        if self.joint_names and len(self.joint_names) != nq:
            raise InputError(f"joint_names: {len(self.joint_names)} names for {nq} joints")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", q)
        for name in ("tau", "qd", "q_cmd"):
            value = getattr(self, name)
            if value is None:
                if name == "tau":
                    raise InputError("tau: required")
                continue
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n, nq):
                raise InputError(f"{name}: expected shape ({n}, {nq}), got {arr.shape}")
            object.__setattr__(self, name, arr)
        for name, shape, dtype in (("contact", (n,), bool), ("link", (n,), int), ("force", (n, 3), float),
                                   ("point", (n, 3), float), ("payload_kg", (n,), float)):
            value = getattr(self, name)
            if value is not None:
                arr = np.asarray(value, dtype=dtype)
                if arr.shape != shape:
                    raise InputError(f"{name}: expected shape {shape}, got {arr.shape}")
                object.__setattr__(self, name, arr)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        announcements = tuple(self.announcements)
        for a in announcements:
            if not isinstance(a, PayloadAnnouncement):
                raise InputError(f"announcements: expected PayloadAnnouncement, got {type(a).__name__}")
        if any(b.t < a.t for a, b in zip(announcements, announcements[1:])):
            raise InputError("announcements: expected in time order")
        object.__setattr__(self, "announcements", announcements)

    @property
    def nq(self) -> int:
        return self.q.shape[1]

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def duration(self) -> float:
        """Time from the first to the last sample (s)."""
        return float(self.t[-1] - self.t[0]) if len(self) > 1 else 0.0

    def sample(self, i: int) -> Sample:
        """Sample ``i`` (arrays are views)."""
        q_cmd = None if self.q_cmd is None else self.q_cmd[i]
        if q_cmd is not None and np.isnan(q_cmd).any():  # no command known yet (e.g. before the first one)
            q_cmd = None
        return Sample(t=float(self.t[i]), q=self.q[i], tau=self.tau[i],
                      qd=None if self.qd is None else self.qd[i], q_cmd=q_cmd)

    def samples(self):
        """Iterate over the samples in order."""
        for i in range(len(self)):
            yield self.sample(i)

    def select(self, index) -> "SampleLog":
        """A new log with the rows ``index`` (slice, mask or indices)."""
        def take(arr):
            return None if arr is None else arr[index]
        t = self.t[index]
        if len(t) and self.announcements:  # those up to the last selected sample (earlier ones still hold)
            kept = tuple(a for a in self.announcements if a.t <= t[-1])
        else:
            kept = ()
        return SampleLog(t=t, q=self.q[index], tau=self.tau[index], qd=take(self.qd),
                         q_cmd=take(self.q_cmd), contact=take(self.contact), link=take(self.link),
                         force=take(self.force), point=take(self.point), joint_names=self.joint_names,
                         payload_kg=take(self.payload_kg), announcements=kept)

    @classmethod
    def from_samples(cls, samples, nq: int) -> "SampleLog":
        """Stack an iterable of :class:`Sample` (all with or all without qd / q_cmd)."""
        rows = [s.checked(nq) for s in samples]
        if not rows:
            raise InputError("samples: empty")

        def stack(name):
            values = [getattr(r, name) for r in rows]
            if all(v is None for v in values):
                return None
            if any(v is None for v in values):
                raise InputError(f"{name}: given for some samples and not others")
            return np.stack(values)

        return cls(t=np.array([r.t for r in rows]), q=stack("q"), tau=stack("tau"), qd=stack("qd"),
                   q_cmd=stack("q_cmd"))
