"""The live monitor's logic, free of any transport: joint states in → :class:`torquewatch.monitor.Monitor` →
decision, reaction and diagnostics out, through a :class:`Transport` that only moves messages (ROS 1:
:mod:`torquewatch.ros.ros1`, ROS 2 over DDS: :mod:`torquewatch.ros.ros2`).

What lives here, for both: matching joints by name, the gate (the user's commands forwarded while no alarm is
latched, dropped from the alarm until reset), other commanders of the arm, an overridden halt (and the
escalation), waiting for the robot, the stall watchdog (fail safe), latency (receipt → publish and header stamp →
publish), gaps in the joint-state stream, the load in the hand (announcements, estimates, an alarm's cause), the
seed's driven experiment and the summary.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np

from ..detect.base import LEVELS
from ..samples import InputError, Sample

__all__ = ["MonitorNode", "NodeSummary", "Transport", "StampGaps", "by_name", "LEVEL_CODES"]

log = logging.getLogger(__name__)

LEVEL_CODES = {level: code for code, level in enumerate(LEVELS)}
# after an alarm, the arm this far (rad, any joint) from where the reaction holds it: another program commands it
OVERRIDE_RAD = 0.05
# the reaction has this long (s) to bring the arm where it holds it before a deviation is an override
OVERRIDE_AFTER_S = 1.0
# from this long (s) after an alarm on, the largest deviation from the reaction's position is kept (summary)
SETTLE_S = 2.0
# other commanders are looked for this long (s) after the start (discovery settles), and again at each alarm
COMMANDERS_SETTLE_S = 1.0
# a move of the driven experiment is completed within this of its target (rad, every joint)
ARRIVAL_RAD = 0.02


def by_name(names: Sequence[str], values: Sequence[float], wanted: Sequence[str]) -> np.ndarray | None:
    """``values`` (one per name of ``names``) in the order of ``wanted``; None when a wanted name is missing or
    the lengths differ."""
    names = list(names)
    if len(values) != len(names) or not set(wanted) <= set(names):
        return None
    return np.array([values[names.index(n)] for n in wanted], dtype=float)


def install_stop_signals(stop: Callable[[str], None]) -> None:
    """SIGINT and SIGTERM call ``stop(name of the signal)`` (the node ends its loop and writes its summary)."""
    def handler(signum, _frame):
        stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


class Transport(Protocol):
    """What the node needs of a middleware: it moves messages, it decides nothing. Every ``publish_*`` also
    records what it sends when the transport records."""

    topic_joint_states: str   # where the joint states come from (for messages to the user)
    topic_command: str        # the arm's command topic (the reaction's, the gate's output)
    topic_gate: str           # where the user's program publishes behind the gate

    def now(self) -> float:
        """The middleware's clock (s)."""

    def shutdown_requested(self) -> bool:
        """True when the middleware itself is going down."""

    def publish_decision(self, stamp: float, collision: bool, level: int) -> None:
        """The decision at every sample: collision, level (0 none, 1 contact, 2 collision)."""

    def publish_external_torque(self, stamp: float, external_torque: np.ndarray | None,
                                names: tuple[str, ...]) -> None:
        """τ_ext (N·m, (nq,); None: no estimate) at every sample, after the decision."""

    def publish_command(self, command, stamp: float | None, *, reaction: bool = True) -> None:
        """A :class:`torquewatch.reaction.ReactionCommand` to the arm (``reaction`` False: the node's own driven
        experiment); ``stamp`` s, the sample it answers."""

    def publish_contact(self, decision, stamp: float) -> None:
        """On an alarm with a located contact: the wrench and the marker."""

    def publish_diagnostic(self, text: str, level: int) -> None:
        """A diagnostic (level 0 ok, 1 warning, 2 error)."""

    def publish_payload_estimate(self, payload, stamp: float) -> None:
        """A load estimate the detector adopted."""

    def super_stop(self) -> str | None:
        """The robot's own stop (``--escalate``); returns what was done (for the diagnostic), None if unsupported."""

    def other_commanders(self) -> list[str]:
        """Other writers of the arm's command topic (node names)."""


class StampGaps:
    """Gaps in a stream of header stamps: the nominal period is the median of the first ``learn`` intervals; a
    later interval longer than 1.5 periods counts round(interval / period) − 1 dropped samples."""

    def __init__(self, learn: int = 200) -> None:
        self._learn = learn
        self._intervals: list[float] = []
        self.period: float | None = None
        self.dropped = 0
        self.gaps = 0
        self.max_interval: float | None = None
        self._last: float | None = None

    def add(self, stamp: float) -> None:
        last, self._last = self._last, stamp
        if last is None:
            return
        interval = stamp - last
        if self.period is None:
            if interval > 0:
                self._intervals.append(interval)
            if len(self._intervals) >= self._learn:
                self.period = float(np.median(self._intervals))
                self._intervals = []
            return
        self.max_interval = interval if self.max_interval is None else max(self.max_interval, interval)
        if interval > 1.5 * self.period:
            self.gaps += 1
            self.dropped += int(round(interval / self.period)) - 1

    def summary(self) -> dict:
        return {"rate_hz": None if self.period is None else 1.0 / self.period, "dropped_samples": self.dropped,
                "gaps": self.gaps,
                "max_interval_ms": None if self.max_interval is None else 1000.0 * self.max_interval}


@dataclass
class _Moves:
    """The seed's experiment driven from the node: N targets, one every ``move_time`` s."""

    targets: np.ndarray
    move_time: float
    rest_before: float
    start_wall: float | None = None
    commanded: int = 0
    completed: int = 0
    reached_current: bool = False
    stopped: bool = False

    def due(self, now: float) -> int:
        """How many moves should have been commanded by wall time ``now``."""
        if self.start_wall is None:
            return 0
        return min(len(self.targets), max(0, int(math.floor((now - self.start_wall - self.rest_before)
                                                             / self.move_time)) + 1))

    def end_wall(self) -> float:
        return self.start_wall + self.rest_before + len(self.targets) * self.move_time


@dataclass
class NodeSummary:
    detector: str
    reaction: str = "halt"
    moves_commanded: int = 0
    moves_completed: int = 0
    collision_detected: bool = False
    detected_during_move: int | None = None
    halted: bool = False
    detection_stamp: float | None = None
    samples: int = 0
    skipped_messages: int = 0
    stalls: int = 0
    alarms: int = 0
    alarm_stamps: list = field(default_factory=list)
    resets: int = 0
    gated_commands: int = 0
    forwarded_commands: int = 0
    other_commanders: list = field(default_factory=list)
    halt_overridden: bool = False
    max_deviation_after_alarm_rad: float | None = None
    escalated: bool = False
    contact_episodes: int = 0
    fault: str | None = None
    payload_announcements: int = 0
    payload_estimate: dict | None = None
    alarm_cause: str | None = None


class MonitorNode:
    """The live monitor: build it with a transport, let the transport's callbacks call ``on_*``, call
    :meth:`spin` (returns on stop, at the end of the driven experiment, after ``duration`` s, or raises
    :class:`InputError` after ``wait_s`` without the robot), then :meth:`summary`.

    Parameters
    ----------
    robot : Robot (its joints are matched by name in the joint states)
    detector : Detector (calibrated, or not)
    transport : Transport (set before :meth:`spin`, or with :meth:`attach`)
    halt : react to an alarm (``reaction``) until reset (False: only monitor)
    reaction : Reaction (default: halt)
    gate : be the arm's command gate: forward the user's commands while no alarm is latched, drop them from the
        alarm until reset
    escalate : when the halt is overridden (the arm moves > 0.05 rad from where the reaction holds it), also ask
        the robot's own stop (:meth:`Transport.super_stop`)
    moves, seed : drive the seed's experiment (``moves`` random targets ±0.3 rad around neutral, as ``demo``)
    wait_s : seconds to wait for the first joint state carrying the arm's joints (None: as long as it runs)
    duration : stop after this many seconds (None: until stopped)
    resend_period_s : the reaction's command is re-sent at every sample, at most once per this many seconds (0:
        every sample, as Baxter's command timeout needs)
    """

    def __init__(self, robot, detector, *, transport: Transport | None = None, halt: bool = True, reaction=None,
                 gate: bool = False, escalate: bool = False, moves: int = 0, seed: int = 0,
                 record: Path | None = None, move_time: float = 4.0, rest_before: float = 1.0,
                 after_halt: float = 2.0, wait_s: float | None = None, duration: float | None = None,
                 resend_period_s: float = 0.0) -> None:
        from ..model import random_targets
        from ..monitor import Monitor
        from ..reaction import Reaction

        self.robot = robot
        self.detector = detector
        self.transport = transport
        self.reaction = reaction or Reaction()
        self.controller_gravity: np.ndarray | None = None  # the controller's own gravity model, the latest
        self.monitor = Monitor(detector, halt=halt, reaction=self.reaction,
                               controller_gravity=lambda _q: self.controller_gravity)
        self.halt = halt
        self.gate = gate
        self.escalate = escalate
        self.names = tuple(robot.joint_names)
        start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
        self.moves = _Moves(random_targets(robot, np.random.default_rng([seed, 10]), moves, start=start,
                                           amplitude=0.3), move_time, rest_before) if moves > 0 else None
        self.after_halt = after_halt
        self.wait_s = wait_s
        self.duration = duration
        self.record_path = record
        self.resend_period_s = float(resend_period_s)
        self._last_resend: float | None = None
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._reset_pending = False
        self._q_cmd: np.ndarray | None = None
        self._index_cache: tuple[tuple[str, ...], list[int] | None] = ((), None)
        self._last_q: np.ndarray | None = None
        self._last_receipt: float | None = None
        self._stalled = False
        self._halt_wall: float | None = None
        self._first_wall: float | None = None
        self._summary = NodeSummary(detector=detector.kind, reaction=self.reaction.kind)
        self.missing_seen: set[str] = set()
        self._commanders_pending = True   # look for other commanders (at start and at every alarm)
        self._overridden_pending = False  # an override to report from the spin loop
        self._override_reported = False   # this alarm's override was reported
        self._last_estimate = None    # the payload estimate last published
        self._diagnosed_cause = None  # the cause last diagnosed of the alarm under way
        self.gaps = StampGaps()
        self.stop_reason: str | None = None

    def attach(self, transport: Transport) -> None:
        self.transport = transport

    # -- inputs (the transport's callback threads) --------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def last_position(self) -> np.ndarray | None:
        """The arm's last finite measured joint angles (rad, (nq,)), None before the first."""
        return self._last_q

    def arm_index(self, names: tuple[str, ...]) -> list[int] | None:
        """Where the arm's joints are in a message's ``names`` (cached per name list); None when some are missing."""
        cached_names, index = self._index_cache
        if names != cached_names:
            missing = [n for n in self.names if n not in names]
            if missing:
                self.missing_seen.update(missing)
                index = None
            else:
                index = [names.index(n) for n in self.names]
            self._index_cache = (names, index)
        return index

    def on_gravity(self, gravity: np.ndarray | None) -> None:
        """The controller's own gravity compensation (N·m, (nq,)), for comply's zero-g on the calibrated model."""
        if gravity is not None:
            self.controller_gravity = gravity

    def on_command(self, position: np.ndarray | None) -> None:
        """Another node's position command on the arm's topic (rad, (nq,)): the commanded angles the detector is
        given (without the gate; behind it, the forwarded commands are)."""
        if position is not None and not self.gate:
            with self.lock:
                self._q_cmd = position

    def set_commanded(self, position: np.ndarray | None) -> None:
        """The commanded joint angles now (rad, (nq,)), from what the arm's controller follows (ROS 2: the
        trajectory it took, played back), gate or not."""
        if position is not None:
            with self.lock:
                self._q_cmd = position

    def on_gated_command(self, position: np.ndarray | None, forward: Callable[[], None]) -> bool:
        """The user's program behind the gate: ``forward()`` is called (under the node's lock: no user command
        after the reaction's first) while no alarm is latched; dropped from the alarm until reset. Returns whether
        it was forwarded."""
        with self.lock:
            # only a node that reacts drops commands (--no-halt only monitors: the gate stays open)
            latched = self.halt and (self.monitor.alarm is not None or self._stalled)
            if latched:
                self._summary.gated_commands += 1
                return False
            self._summary.forwarded_commands += 1
            if position is not None:
                self._q_cmd = position
            forward()
            return True

    def on_payload(self, mass_kg: float, com: Sequence[float]) -> bool:
        """The user's program announces the load in the hand (kg, NaN: unknown, estimate it; ``com`` m in the last
        link's frame, NaN: the tool point). It takes effect at the next joint state. Returns whether it was
        accepted (a refused one is a diagnostic)."""
        com = tuple(float(c) for c in com)
        try:
            with self.lock:
                self.detector.set_payload(None if not np.isfinite(mass_kg) else float(mass_kg),
                                          np.array(com) if np.all(np.isfinite(com)) else None)
                self._summary.payload_announcements += 1
        except InputError as err:
            log.warning("payload: %s", err)
            self.transport.publish_diagnostic(f"payload announcement refused: {err}", 1)
            return False
        log.info("payload announced: %s", "unknown mass (estimating)" if not np.isfinite(mass_kg)
                 else f"{mass_kg:g} kg")
        return True

    def on_reset(self) -> None:
        with self.lock:
            self._reset_pending = True
        log.info("reset: the alarm is cleared and the detector restarts")

    def on_joint_state(self, names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
                       effort: Sequence[float], stamp: float, received: float) -> bool:
        """One joint state (joints by name; ``stamp`` s, its header's; ``received`` time.perf_counter() at
        receipt). Returns False when it was skipped (the arm's joints missing, lengths that differ)."""
        if self._stop.is_set():  # shutting down: the publishers may be closed
            return False
        transport = self.transport
        index = self.arm_index(tuple(names))
        n = len(names)
        if index is None or len(position) != n or len(effort) != n:
            with self.lock:
                self._summary.skipped_messages += 1
            return False
        q = np.array([position[i] for i in index], dtype=float)
        tau = np.array([effort[i] for i in index], dtype=float)
        qd = np.array([velocity[i] for i in index], dtype=float) if len(velocity) == n else None
        with self.lock:
            if self._reset_pending:
                self.monitor.reset()
                self._halt_wall = None
                self._reset_pending = False
                self._override_reported = False  # a new alarm's override is reported (and escalated) again
                self._last_resend = None
                self._summary.resets += 1
            sample = Sample(t=stamp, q=q, qd=qd, tau=tau, q_cmd=self._q_cmd)
            step = self.monitor.step(sample)
            decision = step.decision
            if np.all(np.isfinite(q)):  # the watchdog holds the last finite measurement, never NaN
                self._last_q = q
            self._last_receipt = time.monotonic()
            if self._first_wall is None:
                self._first_wall = self._last_receipt
                if self.moves is not None:
                    self.moves.start_wall = self._first_wall
            self._stalled = False
            self._summary.samples += 1
            self._summary.contact_episodes += step.contact_onset
            self.gaps.add(stamp)
            self._track_moves(q)
            if step.new_alarm:
                self._on_alarm(step, stamp)
            self._check_override(stamp, q)
            command = step.command
            if command is not None and not step.new_alarm and self.resend_period_s > 0 and \
                    self._last_resend is not None and stamp - self._last_resend < self.resend_period_s:
                command = None  # re-sent at most once per resend_period_s
            if command is not None:
                self._last_resend = stamp
        transport.publish_decision(stamp, bool(decision.collision), LEVEL_CODES[decision.level])
        if command is not None:
            transport.publish_command(command, stamp)
        with self.lock:  # a transport may run one callback thread per publisher
            self.monitor.record_latency(received)
            self.monitor.stamp_latency.add(1000.0 * (transport.now() - stamp))
        transport.publish_external_torque(stamp, decision.external_torque, self.names)
        if step.new_alarm and decision.force is not None and decision.contact_point is not None:
            transport.publish_contact(decision, stamp)
        if decision.fault:
            transport.publish_diagnostic(decision.fault, 2)
        estimate = self.detector.last_estimate
        if estimate is not None and estimate is not self._last_estimate:
            self._last_estimate = estimate
            transport.publish_payload_estimate(estimate, stamp)
            with self.lock:
                self._summary.payload_estimate = estimate.as_dict()
            log.info("payload estimated: %s", estimate.describe())
        if decision.collision and decision.cause in ("payload", "model_mismatch") \
                and decision.cause != self._diagnosed_cause:
            from ..detect.payload import explain_cause

            self._diagnosed_cause = decision.cause
            self._summary.alarm_cause = decision.cause
            transport.publish_diagnostic(explain_cause(decision.cause, decision.payload), 1)
        elif not decision.collision:
            self._diagnosed_cause = None
        return True

    # -- helpers (called with the lock held) --------------------------------------------------------------------
    def _track_moves(self, q: np.ndarray) -> None:
        moves = self.moves
        if moves is None or moves.commanded == 0 or moves.reached_current:
            return
        if np.max(np.abs(q - moves.targets[moves.commanded - 1])) <= ARRIVAL_RAD:
            moves.reached_current = True
            moves.completed += 1

    def _check_override(self, stamp: float, q: np.ndarray) -> None:
        """After an alarm: the arm more than OVERRIDE_RAD from where the reaction holds it (from OVERRIDE_AFTER_S on)
        is an overridden halt; from SETTLE_S on, the largest distance from it is kept
        (``max_deviation_after_alarm_rad``)."""
        state = self.monitor.reaction_state
        if state is None or not self.halt:
            return
        expected = state.expected_position(stamp)
        if expected is None:
            return
        deviation = float(np.max(np.abs(q - expected)))
        since = stamp - state.t_alarm
        if since >= SETTLE_S:
            summary = self._summary
            summary.max_deviation_after_alarm_rad = max(summary.max_deviation_after_alarm_rad or 0.0, deviation)
        if since >= OVERRIDE_AFTER_S and deviation > OVERRIDE_RAD and not self._override_reported:
            self._override_reported = True
            self._summary.halt_overridden = True
            self._overridden_pending = True

    def _on_alarm(self, step, stamp: float) -> None:
        decision = step.decision
        summary = self._summary
        summary.alarms += 1
        summary.alarm_stamps.append(float(stamp))
        self._commanders_pending = True
        if not summary.collision_detected:  # the summary describes the first alarm (a reset may bring others)
            summary.collision_detected = True
            summary.detection_stamp = float(stamp)
            summary.fault = decision.fault
            if self.moves is not None:
                summary.detected_during_move = self.moves.commanded if self.moves.commanded > 0 else None
        if self.moves is not None:
            self.moves.stopped = self.moves.stopped or self.halt  # only monitoring (--no-halt): it goes on
        if self.halt:
            summary.halted = True
            self._halt_wall = time.monotonic()
        where = f"{decision.link}, |F| = {np.linalg.norm(decision.force):.1f} N" if decision.force is not None else \
            (decision.fault or "no estimate")
        log.warning("collision at %.3f s: %s%s", stamp, where,
                    f"; reaction: {self.reaction.kind}" if self.halt else "")

    # -- the main loop: driver, watchdog, end ---------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    def _check_commanders(self) -> None:
        transport = self.transport
        try:
            others = transport.other_commanders()
        except Exception as err:  # the graph is gone: the stall watchdog speaks for the robot
            log.warning("could not look for other commanders (%s)", err)
            return
        with self.lock:
            known = set(self._summary.other_commanders)
            self._summary.other_commanders = sorted(known | set(others))
        new = sorted(set(others) - known)
        if new:
            text = (f"other commanders of {transport.topic_command}: {', '.join(new)}: "
                    + ("they bypass the gate (remap them to " + transport.topic_gate + ")" if self.gate else
                       "the halt cannot be guaranteed; run behind --gate and remap them to " + transport.topic_gate))
            log.warning(text)
            transport.publish_diagnostic(text, 1)

    def _report_override(self) -> None:
        text = (f"the halt was overridden: the arm moved more than {OVERRIDE_RAD} rad from where the reaction "
                f"holds it; another program commands it"
                + (f" ({', '.join(self._summary.other_commanders)})" if self._summary.other_commanders else ""))
        if self.escalate:
            done = self.transport.super_stop()
            if done:
                with self.lock:
                    self._summary.escalated = True
                text += f"; {done}"
            else:
                text += "; this transport has no robot stop to escalate to"
        log.error(text)
        self.transport.publish_diagnostic(text, 2)

    def spin(self, period: float = 0.01) -> None:
        """Run until stopped (signal, end of the driven experiment, ``duration``); waits for the robot, drives the
        moves and watches for stalls at ``period`` s."""
        transport = self.transport
        started = time.monotonic()
        max_gap = float(self.detector.params["max_gap"])
        next_wait_notice = started
        while not self._stop.is_set() and not transport.shutdown_requested():
            now = time.monotonic()
            with self.lock:
                first, last, last_q = self._first_wall, self._last_receipt, self._last_q
            if self._commanders_pending and now - started >= COMMANDERS_SETTLE_S:
                self._commanders_pending = False
                self._check_commanders()
            if self._overridden_pending:
                self._overridden_pending = False
                self._report_override()
            if first is None:
                if self.wait_s is not None and now - started > self.wait_s:
                    missing = sorted(self.missing_seen)
                    raise InputError(
                        f"joint_names: no message on {transport.topic_joint_states} carried the arm's joints within "
                        f"{self.wait_s:.0f} s" + (f" (missing {', '.join(missing)})" if missing else
                                                  " (no joint states at all)"))
                if now >= next_wait_notice:
                    next_wait_notice = now + 1.0
                    self._waiting_notice(now - started)
            else:
                self._drive(now)
                self._watch(now, last, last_q, max_gap)
                if self._finished(now):
                    self.request_stop("the experiment is over")
            if self.duration is not None and now - started >= self.duration:
                self.request_stop(f"--duration {self.duration:g} s")
            self._stop.wait(period)

    def _waiting_notice(self, waited: float) -> None:
        missing = sorted(self.missing_seen)
        text = f"waiting for {self.transport.topic_joint_states}" + (
            f" with the arm's joints (messages lack {', '.join(missing)})" if missing else "") + f": {waited:.0f} s"
        if waited < 0.5 or int(waited) % 10 == 0:
            log.warning(text)
        self.transport.publish_diagnostic(text, 1)

    def _drive(self, now: float) -> None:
        from ..reaction import ReactionCommand

        moves = self.moves
        if moves is None:
            return
        with self.lock:
            if moves.stopped:
                return
            due = moves.due(now)
            if due > moves.commanded:
                moves.commanded = due
                moves.reached_current = False
                log.info("move %d of %d", due, len(moves.targets))
            target = moves.targets[moves.commanded - 1] if moves.commanded else None
        if target is not None:  # re-sent while driving, as Baxter's SDK streams commands
            with self.lock:  # not after an alarm that came in the meantime
                if moves.stopped:
                    return
                self.transport.publish_command(ReactionCommand("position", target), None, reaction=False)
                self._q_cmd = target.copy()

    def _watch(self, now: float, last: float, last_q: np.ndarray, max_gap: float) -> None:
        if now - last <= max_gap:
            return
        transport = self.transport
        with self.lock:
            newly = not self._stalled
            self._stalled = True
            self._summary.stalls += newly
            if newly and self.monitor.alarm is None:
                self._summary.collision_detected = True
                self._summary.fault = f"stall: no joint state for more than {max_gap} s"
                self._summary.halted = self.halt
                if self.moves is not None:
                    self.moves.stopped = self.halt
        # fail safe: report the fault and keep the arm at its last measured position
        transport.publish_decision(transport.now(), True, LEVEL_CODES["collision"])
        if newly:
            text = f"stall: no joint state on {transport.topic_joint_states} for {now - last:.3f} s " \
                   f"(max_gap {max_gap} s)"
            log.warning(text)
            transport.publish_diagnostic(text, 2)
        if self.halt and last_q is not None:
            from ..reaction import ReactionCommand

            transport.publish_command(ReactionCommand("position", last_q), None)

    def _finished(self, now: float) -> bool:
        with self.lock:
            if self._halt_wall is not None and self.moves is not None and now - self._halt_wall >= self.after_halt:
                return True
            moves = self.moves
            return moves is not None and now >= moves.end_wall() + moves.move_time * 0.5

    def summary(self) -> dict:
        s = self._summary
        if self.moves is not None:
            s.moves_commanded, s.moves_completed = self.moves.commanded, self.moves.completed
        result = {"detector": s.detector, "reaction": s.reaction, "moves_commanded": s.moves_commanded,
                  "moves_completed": s.moves_completed, "collision_detected": s.collision_detected,
                  "detected_during_move": s.detected_during_move, "halted": s.halted,
                  "detection_stamp": s.detection_stamp, "alarm_stamps": list(s.alarm_stamps),
                  "latency_ms": self.monitor.latency_ms(),
                  "stamp_latency_ms": self.monitor.stamp_latency.summary(), "samples": s.samples,
                  **self.gaps.summary(),
                  "skipped_messages": s.skipped_messages, "stalls": s.stalls, "alarms": s.alarms, "resets": s.resets,
                  "contact_episodes": s.contact_episodes, "gate": self.gate, "gated_commands": s.gated_commands,
                  "forwarded_commands": s.forwarded_commands, "other_commanders": list(s.other_commanders),
                  "halt_overridden": s.halt_overridden, "escalated": s.escalated,
                  "max_deviation_after_alarm_rad": s.max_deviation_after_alarm_rad,
                  "payload_announcements": s.payload_announcements, "payload_estimate": s.payload_estimate,
                  "payload": None if self.detector.payload is None else self.detector.payload.as_dict(),
                  "alarm_cause": s.alarm_cause}
        if s.fault:
            result["fault"] = s.fault
        if self.record_path is not None:
            result["record"] = str(self.record_path)
        return result
