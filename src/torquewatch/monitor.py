"""The monitor loop: detector → latch → halt, the same for every source of samples.

A sample walks the same way whether it comes from a simulated arm (``demo``, ``evaluate``), a recorded
log (``replay``) or a live ROS topic (``torquewatch ros``)::

    monitor = Monitor(detector, halt=True)
    step = monitor.step(sample)        # the detector decides; the first alarm latches
    if step.halt_position is not None: # while latched (and halting): command the arm to stay here
        command(step.halt_position)
    monitor.reset()                    # an operator cleared the alarm: detector and latch restart

``Detector.update`` decides for one sample and does not latch (DESIGN §2); latching and halting are the
monitor's. A sensor fault (``Decision.fault``) latches too when the detector is fail-safe (it sets
``collision``). Halting means commanding the measured position at the alarm, as Baxter's SDK does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .detect import Decision, Detector
from .samples import Sample

__all__ = ["Monitor", "MonitorStep", "Alarm"]


@dataclass(frozen=True)
class Alarm:
    """The first alarm since the last reset: the sample's time (s), the decision, the measured joint angles
    the arm is halted at (rad, (nq,)) and the index of the sample in this monitor's stream."""

    t: float
    decision: Decision
    position: np.ndarray
    index: int


class MonitorStep(NamedTuple):
    """What one sample led to: the detector's decision; whether this sample raised the latched alarm
    (``new_alarm``); whether it starts an alarm episode (``onset``: collision now, not at the sample before —
    every episode, latched or not, as ``replay`` lists them); and the position to command (rad, (nq,)) while
    the monitor holds the arm (None otherwise)."""

    decision: Decision
    new_alarm: bool
    onset: bool
    halt_position: np.ndarray | None


class Monitor:
    """Runs a detector on a stream of samples, latches its first alarm and holds the halt until reset.

    Parameters
    ----------
    detector : Detector, reset when the monitor is built and on :meth:`reset`
    halt : bool, command the measured position at the alarm until reset (False: only monitor)
    keep_decisions : bool, keep every decision (``decisions``) — for offline runs; a live node keeps none

    Attributes (read-only)
    ----------------------
    alarm : Alarm or None, the latched alarm
    samples : int, samples seen since the monitor was built
    decisions : list of Decision (with ``keep_decisions``)
    """

    def __init__(self, detector: Detector, *, halt: bool = True, keep_decisions: bool = False) -> None:
        self.detector = detector
        self.halt = halt
        self.decisions: list[Decision] | None = [] if keep_decisions else None
        self.samples = 0
        self._previous_collision = False
        self._latencies: list[float] = []
        self.alarm: Alarm | None = None
        detector.reset()

    @property
    def latched(self) -> bool:
        return self.alarm is not None

    def step(self, sample: Sample) -> MonitorStep:
        """Decide for ``sample``; latch the first alarm; return what to command."""
        decision = self.detector.update(sample)
        if self.decisions is not None:
            self.decisions.append(decision)
        new_alarm = False
        if decision.collision and self.alarm is None:
            self.alarm = Alarm(t=decision.t, decision=decision, position=np.array(sample.q, dtype=float),
                               index=self.samples)
            new_alarm = True
        onset = decision.collision and not self._previous_collision
        self._previous_collision = decision.collision
        self.samples += 1
        halt_position = self.alarm.position if (self.alarm is not None and self.halt) else None
        return MonitorStep(decision, new_alarm, onset, halt_position)

    def reset(self) -> None:
        """Clear the latched alarm and restart the detector (an operator's reset)."""
        self.alarm = None
        self._previous_collision = False
        self.detector.reset()

    # -- latency: from a sample's receipt to its decision being published --------------------------------
    def record_latency(self, received: float, published: float | None = None) -> float:
        """Record the time (s, ``time.perf_counter``) from receipt to publication; returns it in ms."""
        published = time.perf_counter() if published is None else published
        ms = 1000.0 * (published - received)
        self._latencies.append(ms)
        return ms

    def latency_ms(self) -> dict[str, float | None]:
        """``{"median", "p99"}`` of the recorded latencies (ms; None when none was recorded)."""
        if not self._latencies:
            return {"median": None, "p99": None}
        values = np.array(self._latencies)
        return {"median": float(np.median(values)), "p99": float(np.quantile(values, 0.99))}

    def __repr__(self) -> str:
        state = f"alarm at t = {self.alarm.t:.3f} s" if self.alarm else "no alarm"
        return f"Monitor({self.detector.kind}, halt={self.halt}, {self.samples} samples, {state})"

