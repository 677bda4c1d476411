"""Sample logs as ``.npz`` files.

Named arrays (T samples, nq joints): ``t`` (T,) s; ``q`` (T, nq) rad; ``qd`` (T, nq) rad/s; ``tau`` (T, nq) N·m;
``q_cmd`` (T, nq) rad; ground truth ``contact`` (T,) bool, ``link`` (T,) int (-1: none), ``force`` (T, 3) N and
``point`` (T, 3) m in the world frame, ``payload_kg`` (T,) kg the load in the hand; ``announcements`` (K, 5): t s,
mass kg (NaN: unknown), com (3,) m (NaN: the tool point), what the user's program said of the load;
``joint_names`` (nq,) str; ``meta`` a JSON string (robot, scenario, settings). Optional arrays may be absent.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from ..samples import InputError, PayloadAnnouncement, SampleLog, UnreadableFileError

__all__ = ["write_log", "read_log", "match_joints"]

_ARRAYS = ("t", "q", "qd", "tau", "q_cmd", "contact", "link", "force", "point", "payload_kg")


def write_log(path: str | Path, log: SampleLog, *, meta: dict | None = None) -> Path:
    """Write ``log`` (and ``meta``) to ``path`` (.npz, compressed)."""
    path = Path(path)
    arrays = {name: getattr(log, name) for name in _ARRAYS if getattr(log, name) is not None}
    arrays["joint_names"] = np.array(log.joint_names, dtype=str)
    if log.announcements:
        arrays["announcements"] = np.array([[a.t, a.mass_kg, *(a.com if a.com is not None else (np.nan,) * 3)]
                                            for a in log.announcements], dtype=float)
    arrays["meta"] = np.array(json.dumps(meta or {}))
    try:
        with path.open("wb") as handle:
            np.savez_compressed(handle, **arrays)
    except OSError as err:
        raise InputError(f"out: cannot write {str(path)!r}: {err.strerror}") from err
    return path


def read_log(path: str | Path) -> tuple[SampleLog, dict]:
    """Read a log written by :func:`write_log`: (SampleLog, meta).

    Raises
    ------
    InputError
        Unreadable file, not an npz log, missing ``t``/``q``/``tau``, inconsistent shapes, or time not
        increasing (the message names the file and field).
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise InputError(f"log: no such file {str(path)!r}") from None
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise UnreadableFileError(f"log: {str(path)!r} is not a readable .npz log ({err})") from err
    for name in ("t", "q", "tau"):
        if name not in arrays:
            raise InputError(f"log: {str(path)!r} has no array {name!r}")
    names = tuple(str(n) for n in arrays.get("joint_names", np.array([], dtype=str)))
    try:
        announced = np.asarray(arrays.get("announcements", np.zeros((0, 5))), dtype=float).reshape(-1, 5)
        announcements = tuple(PayloadAnnouncement(row[0], row[1], None if np.isnan(row[2:]).any() else tuple(row[2:]))
                              for row in announced)
        log = SampleLog(**{name: arrays[name] for name in _ARRAYS if name in arrays}, joint_names=names,
                        announcements=announcements)
    except (InputError, ValueError) as err:
        raise InputError(f"log: {str(path)!r}: {err}") from err
    if len(log) > 1 and np.any(np.diff(log.t) <= 0):
        bad = int(np.argmax(np.diff(log.t) <= 0)) + 1
        raise InputError(f"log: {str(path)!r}: t does not increase at sample {bad}")
    meta = json.loads(str(arrays["meta"])) if "meta" in arrays else {}
    return log, meta


def match_joints(log: SampleLog, joint_names: tuple[str, ...]) -> SampleLog:
    """``log`` with its joint columns in ``joint_names`` order (matched by name; a log without names must
    already have the right number of joints).

    Raises
    ------
    InputError
        When joints the robot needs are missing from the log, or the count differs without names.
    """
    if not log.joint_names:
        if log.nq != len(joint_names):
            raise InputError(f"log: {log.nq} joints and no joint_names, the robot has {len(joint_names)}")
        return log
    if log.joint_names == tuple(joint_names):
        return log
    missing = [name for name in joint_names if name not in log.joint_names]
    if missing:
        raise InputError(f"joint_names: the log lacks {', '.join(missing)} (it has {', '.join(log.joint_names)})")
    order = [log.joint_names.index(name) for name in joint_names]

    def pick(arr):
        return None if arr is None else arr[:, order]

    return SampleLog(t=log.t, q=pick(log.q), tau=pick(log.tau), qd=pick(log.qd), q_cmd=pick(log.q_cmd),
                     contact=log.contact, link=log.link, force=log.force, point=log.point,
                     joint_names=tuple(joint_names), payload_kg=log.payload_kg, announcements=log.announcements)
