"""What the arm is told to do after an alarm: ``halt``, ``retract`` or ``comply`` (DESIGN §4).

One policy (:class:`Reaction`, immutable) and its per-alarm state (:class:`ReactionState`, from
:meth:`Reaction.begin`), the same for the simulated runs (``demo``, ``evaluate``), the live node and the
Python API. Each sample while the alarm is latched, the state gives one :class:`ReactionCommand`, to be
sent at the sample rate (Baxter's controller obeys the last command and holds after its command timeout):

* ``halt``: hold the measured position at the alarm (Baxter SDK's stop);
* ``retract``: go back along the path the arm just travelled, in reverse at the speed it came, to where it
  was ``retract_s`` before the alarm, then hold there;
* ``comply``: Baxter's zero-g: torque mode on top of the controller's own gravity compensation, so that
  whatever holds or clamps the arm can push it away; after ``comply_s`` (None: until reset) hold the position
  measured then. The commanded torque is zero, or — when the caller knows the controller's gravity model
  (``zero_g_torque``) — the difference between the calibrated model's static torque and the controller's, so
  that the arm floats on the model identified on it rather than sagging on its nominal URDF onto what it hit.

A reaction is judged by the contact force it leaves (``force_after_alarm_n`` in ``demo`` and ``evaluate``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .samples import InputError

__all__ = ["REACTIONS", "Reaction", "ReactionCommand", "ReactionState", "PathHistory"]

REACTIONS = ("halt", "retract", "comply")
#: the spacing (s) of the points of a retract's path handed to a trajectory controller (ReactionCommand.ahead)
RETRACT_STEP_S = 0.02


@dataclass(frozen=True)
class ReactionCommand:
    """One command to the arm: ``mode`` ``"position"`` (``values``: joint angles, rad, (nq,)) or ``"torque"``
    (``values``: joint torques, N·m, (nq,), on top of the controller's own gravity compensation). ``ahead``: for
    controllers that take whole trajectories, where the same reaction goes next: (s from now, (k,); rad, (k, nq)),
    ending where it holds (None: it holds at ``values``)."""

    mode: str
    values: np.ndarray
    ahead: tuple[np.ndarray, np.ndarray] | None = None


class PathHistory:
    """The measured path of the last ``span_s`` seconds: (t s, q rad (nq,)) pairs, bounded in memory."""

    def __init__(self, span_s: float) -> None:
        self.span_s = float(span_s)
        self._points: deque[tuple[float, np.ndarray]] = deque()

    def add(self, t: float, q: np.ndarray) -> None:
        points = self._points
        points.append((float(t), np.array(q, dtype=float)))
        while len(points) > 2 and points[1][0] <= t - self.span_s:
            points.popleft()

    def clear(self) -> None:
        self._points.clear()

    def __iter__(self):
        """The (t, q) pairs, oldest first."""
        return iter(self._points)

    @property
    def oldest(self) -> tuple[float, np.ndarray]:
        """The oldest (t, q) kept (IndexError when empty)."""
        return self._points[0]

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (T,) s, joint angles (T, nq) rad), oldest first."""
        if not self._points:
            return np.zeros(0), np.zeros((0, 0))
        times = np.array([t for t, _ in self._points])
        return times, np.stack([q for _, q in self._points])

    def __len__(self) -> int:
        return len(self._points)


@dataclass(frozen=True)
class Reaction:
    """The policy after an alarm (see the module docstring).

    Parameters
    ----------
    kind : "halt", "retract" or "comply"
    retract_s : s, how far back in time ``retract`` goes along the travelled path (> 0)
    comply_s : s, how long ``comply`` floats the arm before holding again (None: until reset)
    """

    kind: str = "halt"
    retract_s: float = 0.3
    comply_s: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in REACTIONS:
            raise InputError(f"reaction: expected one of {', '.join(REACTIONS)}, got {self.kind!r}")
        if not (self.retract_s > 0 and math.isfinite(self.retract_s)):
            raise InputError(f"retract_s: expected a positive duration (s), got {self.retract_s!r}")
        if self.comply_s is not None and not (self.comply_s > 0 and math.isfinite(self.comply_s)):
            raise InputError(f"comply_s: expected a positive duration (s) or none, got {self.comply_s!r}")

    @property
    def history_s(self) -> float:
        """How much of the measured path (s) the caller must keep for :meth:`begin`."""
        return self.retract_s + 0.05 if self.kind == "retract" else 0.0

    def begin(self, t: float, position: np.ndarray, path: PathHistory | None = None,
              zero_g_torque: Callable[[np.ndarray], np.ndarray] | None = None) -> "ReactionState":
        """The state of this reaction for an alarm at ``t`` s with the arm measured at ``position`` (rad, (nq,));
        ``path``: the measured path up to the alarm (needed by ``retract``); ``zero_g_torque``: q (rad, (nq,)) ->
        the torque (N·m) ``comply`` commands on top of the controller's compensation (default: zero)."""
        return ReactionState(self, float(t), np.array(position, dtype=float), path, zero_g_torque)


class ReactionState:
    """One alarm's reaction: :meth:`command` for each sample until reset."""

    def __init__(self, policy: Reaction, t_alarm: float, position: np.ndarray, path: PathHistory | None,
                 zero_g_torque: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        self.policy = policy
        self._zero_g_torque = zero_g_torque
        self.t_alarm = t_alarm
        self.alarm_position = position
        self._hold: np.ndarray | None = None
        times, points = (path.snapshot() if path is not None else (np.zeros(0), np.zeros((0, 0))))
        keep = times <= t_alarm + 1e-9
        self._times, self._points = times[keep], points[keep]
        if policy.kind == "retract":
            if len(self._times) == 0 or self._times[-1] < t_alarm - 1e-9:  # the alarm's sample ends the path
                self._times = np.append(self._times, t_alarm)
                self._points = np.vstack([self._points.reshape(-1, position.size), position])
            self.retract_target = self._path_at(t_alarm - policy.retract_s)
        else:
            self.retract_target = None
        self._zero = np.zeros_like(position)

    def _path_at(self, t: float) -> np.ndarray:
        """The measured path at time t (linear between samples; its oldest point before it)."""
        times, points = self._times, self._points
        if t <= times[0]:
            return points[0].copy()
        return np.array([np.interp(t, times, points[:, j]) for j in range(points.shape[1])])

    @property
    def complying(self) -> bool:
        """True while ``comply`` floats the arm (torque mode)."""
        return self.policy.kind == "comply" and self._hold is None

    def command(self, t: float, q: np.ndarray) -> ReactionCommand:
        """What to command at time ``t`` s, the arm measured at ``q`` (rad, (nq,))."""
        policy = self.policy
        if policy.kind == "halt":
            return ReactionCommand("position", self.alarm_position)
        since = t - self.t_alarm
        if policy.kind == "retract":  # the path in reverse, at the speed it was travelled, to retract_target
            back = min(max(since, 0.0), policy.retract_s)
            ahead = None
            if back < policy.retract_s:
                steps = np.append(np.arange(back, policy.retract_s, RETRACT_STEP_S)[1:], policy.retract_s)
                ahead = (steps - back, np.array([self._path_at(self.t_alarm - s) for s in steps]))
            return ReactionCommand("position", self._path_at(self.t_alarm - back), ahead)
        if self._hold is None and policy.comply_s is not None and since >= policy.comply_s:
            self._hold = np.array(q, dtype=float)
        if self._hold is not None:
            return ReactionCommand("position", self._hold)
        if self._zero_g_torque is not None and np.all(np.isfinite(q)):
            return ReactionCommand("torque", np.asarray(self._zero_g_torque(np.asarray(q, dtype=float)), dtype=float))
        return ReactionCommand("torque", self._zero)

    def expected_position(self, t: float) -> np.ndarray | None:
        """Where the command holds the arm at ``t`` (rad), or None while it floats it (``comply``)."""
        if self.policy.kind == "comply":  # its hold starts at the first command after comply_s
            return self._hold
        return self.command(t, self.alarm_position).values
