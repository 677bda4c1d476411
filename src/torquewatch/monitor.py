"""The monitor loop: detector → latch → reaction, the same for every source of samples.

A sample walks the same way whether it comes from a simulated arm (``demo``, ``evaluate``), a recorded
log (``replay``) or a live ROS topic (``torquewatch ros``)::

    monitor = Monitor(detector, reaction=Reaction("retract"))
    step = monitor.step(sample)        # the detector decides; the first collision-level alarm latches
    if step.command is not None:       # while latched: the reaction's command, to send at every sample
        send(step.command.mode, step.command.values)
    monitor.reset()                    # an operator cleared the alarm: detector, latch and reaction restart

``Detector.update`` decides for one sample and does not latch (DESIGN §2); latching and reacting are the
monitor's. Only the collision level latches and triggers the reaction; the contact level is reported
(``MonitorStep.contact_onset``). A sensor fault (``Decision.fault``) latches too when the detector is
fail-safe (it sets ``collision``). The default reaction, ``halt``, commands the measured position at the alarm,
as Baxter's SDK does (:mod:`torquewatch.reaction`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .detect import Decision, Detector
from .reaction import PathHistory, Reaction, ReactionCommand, ReactionState
from .samples import Sample

__all__ = ["Monitor", "MonitorStep", "Alarm", "LatencyStats"]


@dataclass(frozen=True)
class Alarm:
    """The first alarm since the last reset: the sample's time (s), the decision, the measured joint angles
    the arm is halted at (rad, (nq,); the last finite ones when a sensor fault brought the alarm, None when none
    was ever measured) and the index of the sample in this monitor's stream."""

    t: float
    decision: Decision
    position: np.ndarray
    index: int


class MonitorStep(NamedTuple):
    """What one sample led to: the detector's decision; whether this sample raised the latched alarm
    (``new_alarm``); whether it starts an alarm episode (``onset``: collision now, not at the sample before —
    every episode, latched or not, as ``replay`` lists them); whether it starts a contact-level episode
    (``contact_onset``: level contact or collision now, none at the sample before); and the reaction's command
    while the monitor reacts to a latched alarm (None otherwise)."""

    decision: Decision
    new_alarm: bool
    onset: bool
    command: ReactionCommand | None
    contact_onset: bool = False


class Monitor:
    """Runs a detector on a stream of samples, latches its first alarm and holds the halt until reset.

    Parameters
    ----------
    detector : Detector, reset when the monitor is built and on :meth:`reset`
    halt : bool, react to the alarm until reset (False: only monitor, never command)
    reaction : Reaction, what to command after the alarm (default: ``halt``)
    controller_gravity : q (rad, (nq,)) -> the arm controller's own gravity compensation (N·m; None while unknown),
        e.g. Baxter's ``gravity_model_effort``: then ``comply`` floats the arm on the detector's calibrated model
        (see :mod:`torquewatch.reaction`)
    keep_decisions : bool, keep every decision (``decisions``) — for offline runs; a live node keeps none

    Attributes (read-only)
    ----------------------
    alarm : Alarm or None, the latched alarm
    reaction_state : ReactionState or None, the reaction to the latched alarm
    samples : int, samples seen since the monitor was built
    decisions : list of Decision (with ``keep_decisions``)
    latency, stamp_latency : LatencyStats of the live path (constant memory)
    """

    def __init__(self, detector: Detector, *, halt: bool = True, reaction: Reaction | None = None,
                 keep_decisions: bool = False, controller_gravity=None) -> None:
        self.detector = detector
        self.halt = halt
        self.reaction = reaction or Reaction()
        self.decisions: list[Decision] | None = [] if keep_decisions else None
        self.samples = 0
        self._previous_collision = False
        self._previous_contact = False
        self._path = PathHistory(self.reaction.history_s) if self.reaction.history_s > 0 else None
        self.latency = LatencyStats()
        self.stamp_latency = LatencyStats()
        self.alarm: Alarm | None = None
        self.reaction_state: ReactionState | None = None
        self._last_finite_q: np.ndarray | None = None
        self.controller_gravity = controller_gravity
        detector.reset()

    def _zero_g_torque(self, q: np.ndarray) -> np.ndarray:
        """The calibrated model's static actuator torque (gravity less parallel springs) less the controller's
        compensation (zero while that is unknown, and for an uncalibrated detector: the URDF knows no better than
        the controller, and knows nothing of its springs)."""
        controller = self.controller_gravity(q)
        if controller is None or self.detector.calibration is None:
            return np.zeros_like(q)
        robot = self.detector.robot
        return robot.gravity(q) - robot.spring_torque(q) - controller

    @property
    def latched(self) -> bool:
        return self.alarm is not None

    def step(self, sample: Sample) -> MonitorStep:
        """Decide for ``sample``; latch the first collision-level alarm; return what to command."""
        decision = self.detector.update(sample)
        if self.decisions is not None:
            self.decisions.append(decision)
        q = sample.q
        finite = q is not None and bool(np.all(np.isfinite(q)))
        if finite:
            self._last_finite_q = q
        if self._path is not None and self.alarm is None and decision.fault is None:
            self._path.add(sample.t, q)
        new_alarm = False
        if decision.collision and self.alarm is None:
            # a sensor fault may bring the alarm with NaN angles: the arm is held where it was last measured
            held = q if finite else self._last_finite_q
            position = None if held is None else np.array(held, dtype=float)
            self.alarm = Alarm(t=decision.t, decision=decision, position=position, index=self.samples)
            if position is not None:  # nothing measured yet: nothing to hold (the caller's watchdog speaks)
                self.reaction_state = self.reaction.begin(
                    decision.t, position, self._path,
                    None if self.controller_gravity is None else self._zero_g_torque)
            new_alarm = True
        onset = decision.collision and not self._previous_collision
        in_contact = decision.level != "none"
        contact_onset = in_contact and not self._previous_contact
        self._previous_collision = decision.collision
        self._previous_contact = in_contact
        self.samples += 1
        command = None
        if self.reaction_state is not None and self.halt:
            command = self.reaction_state.command(sample.t, q if finite else self.alarm.position)
        return MonitorStep(decision, new_alarm, onset, command, contact_onset)

    def reset(self) -> None:
        """Clear the latched alarm and its reaction and restart the detector (an operator's reset)."""
        self.alarm = None
        self.reaction_state = None
        self._previous_collision = False
        self._previous_contact = False
        if self._path is not None:
            self._path.clear()
        self.detector.reset()

    # -- latency: from a sample's receipt (or its header stamp) to its decision being published -----------
    def record_latency(self, received: float, published: float | None = None) -> float:
        """Record the time (s, ``time.perf_counter``) from receipt to publication; returns it in ms."""
        published = time.perf_counter() if published is None else published
        ms = 1000.0 * (published - received)
        self.latency.add(ms)
        return ms

    def latency_ms(self) -> dict[str, float | None]:
        """``{"median", "p99"}`` of the recorded latencies (ms; None when none was recorded)."""
        return self.latency.summary()

    def __repr__(self) -> str:
        state = f"alarm at t = {self.alarm.t:.3f} s" if self.alarm else "no alarm"
        return (f"Monitor({self.detector.kind}, halt={self.halt}, reaction={self.reaction.kind}, {self.samples} "
                f"samples, {state})")


class LatencyStats:
    """Latency statistics in constant memory: a fixed histogram of 0.01 ms bins up to ``max_ms`` (beyond: one
    overflow bin, reported as the largest value seen; below 0, e.g. a robot clock ahead of this one: the first
    bin). A quantile is the centre of the bin of the sample at its rank (nearest-rank), so within half a bin
    (0.005 ms) of that sample below ``max_ms``; against an interpolated quantile the difference is that plus the
    gap between neighbouring samples (on a few samples, e.g. [1, 3], it can be large)."""

    BIN_MS = 0.01

    def __init__(self, max_ms: float = 1000.0) -> None:
        self._bins = np.zeros(int(round(max_ms / self.BIN_MS)) + 1, dtype=np.int64)
        self.count = 0
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        if not math.isfinite(ms):
            return
        index = min(max(int(ms / self.BIN_MS), 0), len(self._bins) - 1)
        self._bins[index] += 1
        self.count += 1
        self.max_ms = max(self.max_ms, ms)

    def quantile(self, p: float) -> float | None:
        """The p-quantile (ms; the centre of its bin), None when empty."""
        if not self.count:
            return None
        rank = max(1, int(math.ceil(p * self.count)))
        index = int(np.searchsorted(np.cumsum(self._bins), rank))
        if index >= len(self._bins) - 1:
            return self.max_ms
        return min((index + 0.5) * self.BIN_MS, self.max_ms)

    def summary(self) -> dict[str, float | None]:
        """``{"median", "p99"}`` (ms; None when nothing was recorded)."""
        return {"median": self.quantile(0.5), "p99": self.quantile(0.99)}

