"""ROS 1 live: the monitor node that halts Baxter (``torquewatch ros``) and a simulated Baxter behind the same
topics (``torquewatch ros-sim``). Thin adapters: samples walk topic → :class:`torquewatch.monitor.Monitor` →
halt command, as they do from a bag or the simulator.

ROS comes from Debian's packages (``rospy``, ``python3-sensor-msgs`` …; ``scripts/install-system-deps.sh
--ros``). ``baxter_core_msgs`` is not packaged by Debian: its ``JointCommand`` class is generated at run time
from the shipped ``.msg`` file (``genpy.dynamic``; the md5 equals Baxter's own).

Topics (DESIGN §6): in ``/robot/joint_states`` (``sensor_msgs/JointState``, matched by name),
``/robot/limb/<arm>/joint_command`` (``baxter_core_msgs/JointCommand``: ``q_cmd``), ``/torquewatch/reset``
(``std_msgs/Empty``); out ``/torquewatch/collision`` (``std_msgs/Bool``, every sample),
``/torquewatch/external_torque`` (``sensor_msgs/JointState``, effort = τ_ext), on an alarm
``/torquewatch/contact`` (``geometry_msgs/WrenchStamped``, base frame, frame_id = the link) and
``/torquewatch/contact_marker`` (``visualization_msgs/Marker``, an arrow), ``/torquewatch/diagnostics``
(``diagnostic_msgs/DiagnosticArray``: faults and stalls), and the halt on ``/robot/limb/<arm>/joint_command``
(position mode, the measured position at the alarm, re-sent at the sample rate until reset).
"""

from __future__ import annotations

import io
import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..samples import InputError, Sample

__all__ = ["ros_available", "joint_command_class", "MonitorNode", "SimNode", "run_monitor_node", "run_sim_node"]

log = logging.getLogger(__name__)

JOINT_STATES = "/robot/joint_states"
COLLISION = "/torquewatch/collision"
EXTERNAL_TORQUE = "/torquewatch/external_torque"
CONTACT = "/torquewatch/contact"
CONTACT_MARKER = "/torquewatch/contact_marker"
RESET = "/torquewatch/reset"
DIAGNOSTICS = "/torquewatch/diagnostics"
POSITION_MODE = 1
BASE_FRAME = "base"


def _command_topic(arm: str) -> str:
    return f"/robot/limb/{arm}/joint_command"


def ros_available() -> str | None:
    """None when rospy and the message packages import, else what is missing (one line)."""
    missing = []
    for module in ("rospy", "rosgraph", "genpy", "std_msgs.msg", "sensor_msgs.msg", "geometry_msgs.msg",
                   "visualization_msgs.msg", "diagnostic_msgs.msg"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module.split(".")[0])
    if missing:
        return (f"ros: cannot import {', '.join(missing)}: install ROS 1 from Debian's packages "
                "(bash scripts/install-system-deps.sh --ros) and run `make ros-path`")
    return None


def _require_ros() -> None:
    problem = ros_available()
    if problem:
        raise InputError(problem)


def joint_command_class():
    """``baxter_core_msgs/JointCommand`` generated from the shipped definition (genpy.dynamic)."""
    import genpy.dynamic

    text = (resources.files("torquewatch") / "data" / "msgs" / "JointCommand.msg").read_text()
    return genpy.dynamic.generate_dynamic("baxter_core_msgs/JointCommand", text)["baxter_core_msgs/JointCommand"]


def _check_master(master_timeout: float) -> None:
    import os

    import rosgraph

    uri = os.environ.get("ROS_MASTER_URI", "http://localhost:11311")
    deadline = time.monotonic() + master_timeout
    while not rosgraph.is_master_online():
        if time.monotonic() >= deadline:
            raise InputError(f"ros: cannot reach the ROS master at {uri} (is roscore running? ROS_MASTER_URI)")
        time.sleep(0.2)


def _init_node(name: str) -> None:
    """rospy.init_node without losing the caller's logging: rospy replaces the root handlers with its own
    log file; ours (the terminal) are put back, and rospy's chatter kept at warnings."""
    import rospy

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    rospy.init_node(name, anonymous=False, disable_signals=True)
    for handler in handlers:
        if handler not in root.handlers:
            root.addHandler(handler)
    root.setLevel(level)
    for noisy in ("rospy", "rosout", "rosgraph"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _serialize(message) -> bytes:
    buffer = io.BytesIO()
    message.serialize(buffer)
    return buffer.getvalue()


class _BagRecorder:
    """Writes raw ROS 1 messages to a bag as they come, in small chunks flushed to disk (an interrupted
    recording keeps what was written; the index is written on close)."""

    def __init__(self, path: Path, chunk_bytes: int = 64 * 1024) -> None:
        from rosbags.rosbag1 import Writer

        self.path = Path(path)
        if self.path.exists():
            self.path.unlink()
        self._writer = Writer(self.path)
        self._writer.chunk_threshold = chunk_bytes
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.messages = 0

    def write(self, topic: str, message, stamp_s: float) -> None:
        with self._lock:
            if self._writer is None:
                return
            connection = self._connections.get(topic)
            if connection is None:
                package, name = message._type.split("/")
                connection = self._writer.add_connection(topic, f"{package}/msg/{name}", msgdef=message._full_text,
                                                         md5sum=message._md5sum)
                self._connections[topic] = connection
            chunks_before = len(self._writer.chunks)
            self._writer.write(connection, int(round(stamp_s * 1e9)), _serialize(message))
            if len(self._writer.chunks) != chunks_before:
                self._writer.bio.flush()
            self.messages += 1

    def close(self) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None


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
    moves_commanded: int = 0
    moves_completed: int = 0
    collision_detected: bool = False
    detected_during_move: int | None = None
    halted: bool = False
    detection_stamp: float | None = None
    latency_ms: dict = field(default_factory=lambda: {"median": None, "p99": None})
    samples: int = 0
    skipped_messages: int = 0
    stalls: int = 0
    alarms: int = 0
    resets: int = 0
    fault: str | None = None


class MonitorNode:
    """The live monitor (see the module docstring). Build it, call :meth:`spin` (returns on stop, at the end
    of the driven experiment, or on a stall that never recovers), then :meth:`summary`.

    Parameters
    ----------
    robot : Robot (its joints are matched by name in ``/robot/joint_states``)
    detector : Detector (calibrated, or not)
    arm : "left" or "right" (Baxter's limb topic names)
    halt : hold the arm at the measured position on an alarm until ``/torquewatch/reset``
    moves, seed : drive the seed's experiment (``moves`` random targets ±0.3 rad around neutral, as ``demo``)
    record : bag to write what the node receives and decides
    wait_s : seconds to wait for the first joint state carrying the arm's joints
    """

    def __init__(self, robot, detector, *, arm: str = "left", halt: bool = True, moves: int = 0, seed: int = 0,
                 record: Path | None = None, move_time: float = 4.0, rest_before: float = 1.0,
                 after_halt: float = 2.0, wait_s: float = 10.0, duration: float | None = None) -> None:
        from ..model import random_targets
        from ..monitor import Monitor

        self.robot = robot
        self.detector = detector
        self.arm = arm
        self.monitor = Monitor(detector, halt=halt)
        self.halt = halt
        self.names = tuple(robot.joint_names)
        start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
        self.moves = _Moves(random_targets(robot, np.random.default_rng([seed, 10]), moves, start=start,
                                           amplitude=0.3), move_time, rest_before) if moves > 0 else None
        self.after_halt = after_halt
        self.wait_s = wait_s
        self.duration = duration
        self.record_path = record
        self._recorder: _BagRecorder | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._reset_pending = False
        self._q_cmd: np.ndarray | None = None
        self._index_cache: tuple[tuple[str, ...], list[int] | None] = ((), None)
        self._last_q: np.ndarray | None = None
        self._last_receipt: float | None = None
        self._stalled = False
        self._halt_wall: float | None = None
        self._first_wall: float | None = None
        self._summary = NodeSummary(detector=detector.kind)
        self._missing_seen: set[str] = set()
        self.stop_reason: str | None = None

    # -- set-up ------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Empty
        from visualization_msgs.msg import Marker

        self.JointCommand = joint_command_class()
        self._pub_collision = rospy.Publisher(COLLISION, Bool, queue_size=10)
        self._pub_external = rospy.Publisher(EXTERNAL_TORQUE, JointState, queue_size=10)
        self._pub_contact = rospy.Publisher(CONTACT, WrenchStamped, queue_size=10, latch=True)
        self._pub_marker = rospy.Publisher(CONTACT_MARKER, Marker, queue_size=10, latch=True)
        self._pub_diagnostics = rospy.Publisher(DIAGNOSTICS, DiagnosticArray, queue_size=10)
        self._pub_command = rospy.Publisher(_command_topic(self.arm), self.JointCommand, queue_size=10)
        self._msg = {"Bool": Bool, "JointState": JointState, "WrenchStamped": WrenchStamped, "Marker": Marker,
                     "DiagnosticArray": DiagnosticArray}
        if self.record_path is not None:
            self._recorder = _BagRecorder(self.record_path)
        rospy.Subscriber(JOINT_STATES, JointState, self._on_joint_state, queue_size=100, tcp_nodelay=True)
        rospy.Subscriber(_command_topic(self.arm), self.JointCommand, self._on_command, queue_size=10)
        rospy.Subscriber(RESET, Empty, self._on_reset, queue_size=10)

    # -- callbacks (rospy threads) -------------------------------------------------------------------------
    def _arm_index(self, names: tuple[str, ...]) -> list[int] | None:
        cached_names, index = self._index_cache
        if names != cached_names:
            missing = [n for n in self.names if n not in names]
            if missing:
                self._missing_seen.update(missing)
                index = None
            else:
                index = [names.index(n) for n in self.names]
            self._index_cache = (names, index)
        return index

    def _on_command(self, message) -> None:
        if message.mode != POSITION_MODE or not set(self.names) <= set(message.names):
            return
        names = list(message.names)
        with self._lock:
            self._q_cmd = np.array([message.command[names.index(n)] for n in self.names])

    def _on_reset(self, _message) -> None:
        with self._lock:
            self._reset_pending = True
        log.info("reset: the alarm is cleared and the detector restarts")

    def _on_joint_state(self, message) -> None:
        received = time.perf_counter()
        if self._stop.is_set():  # shutting down: the publishers may be closed
            return
        import rospy

        index = self._arm_index(tuple(message.name))
        if index is None:
            with self._lock:
                self._summary.skipped_messages += 1
            return
        if len(message.position) != len(message.name) or len(message.effort) != len(message.name):
            with self._lock:
                self._summary.skipped_messages += 1
            return
        stamp = message.header.stamp.to_sec() or rospy.get_time()
        q = np.array([message.position[i] for i in index])
        tau = np.array([message.effort[i] for i in index])
        qd = np.array([message.velocity[i] for i in index]) if len(message.velocity) == len(message.name) else None
        with self._lock:
            if self._reset_pending:
                self.monitor.reset()
                self._halt_wall = None
                self._reset_pending = False
                self._summary.resets += 1
            sample = Sample(t=stamp, q=q, qd=qd, tau=tau, q_cmd=self._q_cmd)
            step = self.monitor.step(sample)
            decision = step.decision
            self._last_q = q
            self._last_receipt = time.monotonic()
            if self._first_wall is None:
                self._first_wall = self._last_receipt
                if self.moves is not None:
                    self.moves.start_wall = self._first_wall
            self._stalled = False
            self._summary.samples += 1
            self._track_moves(q)
            if step.new_alarm:
                self._on_alarm(step, stamp)
        self._pub_collision.publish(self._msg["Bool"](data=bool(decision.collision)))
        if step.halt_position is not None:
            self._publish_halt(step.halt_position)
        self.monitor.record_latency(received)
        external = self._msg["JointState"]()
        external.header.stamp = message.header.stamp
        external.name = list(self.names)
        external.effort = [] if decision.external_torque is None else decision.external_torque.tolist()
        self._pub_external.publish(external)
        if decision.fault:
            self._publish_diagnostic(decision.fault, level=2)
        if self._recorder is not None:
            self._recorder.write(JOINT_STATES, message, stamp)
            self._recorder.write(COLLISION, self._msg["Bool"](data=bool(decision.collision)), stamp)
            self._recorder.write(EXTERNAL_TORQUE, external, stamp)

    # -- helpers (called with the lock held, except the publishers) ------------------------------------------
    def _track_moves(self, q: np.ndarray) -> None:
        moves = self.moves
        if moves is None or moves.commanded == 0 or moves.reached_current:
            return
        if np.max(np.abs(q - moves.targets[moves.commanded - 1])) <= 0.02:
            moves.reached_current = True
            moves.completed += 1

    def _on_alarm(self, step, stamp: float) -> None:
        decision = step.decision
        summary = self._summary
        summary.alarms += 1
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
        log.warning("collision at %.3f s: %s%s", stamp, where, "; halting the arm" if self.halt else "")
        if decision.force is not None and decision.contact_point is not None:
            self._publish_contact(decision, stamp)

    def _publish_contact(self, decision, stamp: float) -> None:
        import rospy

        wrench = self._msg["WrenchStamped"]()
        wrench.header.stamp = rospy.Time.from_sec(stamp)
        wrench.header.frame_id = decision.link
        wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z = (float(v) for v in decision.force)
        self._pub_contact.publish(wrench)
        Marker = self._msg["Marker"]
        marker = Marker(type=Marker.ARROW, action=Marker.ADD, ns="torquewatch", id=0)
        marker.header.stamp = wrench.header.stamp
        marker.header.frame_id = BASE_FRAME
        from geometry_msgs.msg import Point

        point = np.asarray(decision.contact_point, dtype=float)
        tail = point - 0.01 * np.asarray(decision.force, dtype=float)  # 1 cm per N, pointing at the contact
        marker.points = [Point(*tail.tolist()), Point(*point.tolist())]
        marker.scale.x, marker.scale.y, marker.scale.z = 0.01, 0.02, 0.03
        marker.color.r, marker.color.a = 1.0, 1.0
        marker.pose.orientation.w = 1.0
        self._pub_marker.publish(marker)

    def _publish_halt(self, position: np.ndarray) -> None:
        self._pub_command.publish(self.JointCommand(mode=POSITION_MODE, command=position.tolist(),
                                                    names=list(self.names)))

    def _publish_diagnostic(self, text: str, *, level: int) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        status = DiagnosticStatus(level=level, name="torquewatch", message=text, hardware_id=self.robot.name)
        array = self._msg["DiagnosticArray"](status=[status])
        self._pub_diagnostics.publish(array)

    # -- the main loop: driver, watchdog, end ---------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    def spin(self, period: float = 0.01) -> None:
        """Run until stopped (signal, end of the driven experiment, ``duration``); drives the moves and watches
        for stalls at ``period`` s."""
        import rospy

        self._connect()
        started = time.monotonic()
        max_gap = float(self.detector.params["max_gap"])
        try:
            while not self._stop.is_set() and not rospy.is_shutdown():
                now = time.monotonic()
                with self._lock:
                    first, last, last_q = self._first_wall, self._last_receipt, self._last_q
                if first is None:
                    if now - started > self.wait_s:
                        missing = sorted(self._missing_seen)
                        raise InputError(
                            f"joint_names: no message on {JOINT_STATES} carried the arm's joints within "
                            f"{self.wait_s:.0f} s" + (f" (missing {', '.join(missing)})" if missing else
                                                      " (no joint states at all)"))
                else:
                    self._drive(now)
                    self._watch(now, last, last_q, max_gap)
                    if self._finished(now):
                        self.request_stop("the experiment is over")
                if self.duration is not None and now - started >= self.duration:
                    self.request_stop(f"--duration {self.duration:g} s")
                self._stop.wait(period)
        finally:
            if self._recorder is not None:
                self._recorder.close()

    def _drive(self, now: float) -> None:
        moves = self.moves
        if moves is None:
            return
        with self._lock:
            if moves.stopped:
                return
            due = moves.due(now)
            if due > moves.commanded:
                moves.commanded = due
                moves.reached_current = False
                log.info("move %d of %d", due, len(moves.targets))
            target = moves.targets[moves.commanded - 1] if moves.commanded else None
        if target is not None:  # re-sent while driving, as Baxter's SDK streams commands
            self._pub_command.publish(self.JointCommand(mode=POSITION_MODE, command=target.tolist(),
                                                        names=list(self.names)))

    def _watch(self, now: float, last: float, last_q: np.ndarray, max_gap: float) -> None:
        if now - last <= max_gap:
            return
        with self._lock:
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
        self._pub_collision.publish(self._msg["Bool"](data=True))
        if newly:
            text = f"stall: no joint state on {JOINT_STATES} for {now - last:.3f} s (max_gap {max_gap} s)"
            log.warning(text)
            self._publish_diagnostic(text, level=2)
        if self.halt and last_q is not None:
            self._publish_halt(last_q)

    def _finished(self, now: float) -> bool:
        with self._lock:
            if self._halt_wall is not None and self.moves is not None and now - self._halt_wall >= self.after_halt:
                return True
            moves = self.moves
            return moves is not None and now >= moves.end_wall() + moves.move_time * 0.5

    def summary(self) -> dict:
        s = self._summary
        if self.moves is not None:
            s.moves_commanded, s.moves_completed = self.moves.commanded, self.moves.completed
        s.latency_ms = self.monitor.latency_ms()
        result = {"detector": s.detector, "moves_commanded": s.moves_commanded, "moves_completed": s.moves_completed,
                  "collision_detected": s.collision_detected, "detected_during_move": s.detected_during_move,
                  "halted": s.halted, "detection_stamp": s.detection_stamp, "latency_ms": s.latency_ms,
                  "samples": s.samples, "skipped_messages": s.skipped_messages, "stalls": s.stalls,
                  "alarms": s.alarms, "resets": s.resets}
        if s.fault:
            result["fault"] = s.fault
        if self._recorder is not None or self.record_path is not None:
            result["record"] = str(self.record_path)
        return result


def _install_stop_signals(stop: Callable[[str], None]) -> None:
    def handler(signum, _frame):
        stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def run_monitor_node(robot, detector, *, master_timeout: float = 5.0, **options) -> tuple[dict, MonitorNode]:
    """Start the node (``torquewatch ros``), spin until it stops; returns (summary, node)."""
    _require_ros()
    import rospy

    _check_master(master_timeout)
    node = MonitorNode(robot, detector, **options)
    _init_node("torquewatch")
    _install_stop_signals(node.request_stop)
    try:
        node.spin()
    finally:
        rospy.signal_shutdown("torquewatch stops")
    if node.summary()["skipped_messages"]:
        log.warning("skipped %d joint-state messages without the arm's joints (%s)",
                    node.summary()["skipped_messages"], ", ".join(sorted(node._missing_seen)) or "length mismatch")
    return node.summary(), node


# -- the simulated Baxter behind its topics --------------------------------------------------------------------
class SimNode:
    """The MuJoCo arm behind Baxter's topics in real time (``torquewatch ros-sim``): publishes
    ``/robot/joint_states`` at the sample rate (all 17 of Baxter's joints, alphabetical, effort = measured
    torque), obeys position-mode joint commands like Baxter's controller (a new target is a new move), and runs
    ``scenario``: ``free``; ``hold_after_move_3`` (the hand grips once the arm has reached its third commanded
    target); ``push`` (a 0.3 s push of 15–40 N on a random link every 3 s)."""

    SCENARIOS = ("free", "hold_after_move_3", "push")

    def __init__(self, robot, *, scenario: str = "free", seed: int = 0, arm_seed: int = 0,
                 still_speed: float = 0.05) -> None:
        from ..sim import ArmSimulator, SimConfig, default_hold
        from .bags import BAXTER_JOINT_ORDER

        if scenario not in self.SCENARIOS:
            raise InputError(f"scenario: expected one of {', '.join(self.SCENARIOS)}, got {scenario!r}")
        if not set(robot.joint_names) <= set(BAXTER_JOINT_ORDER):
            raise InputError(f"robot: ros-sim simulates a Baxter arm, got {robot.name}")
        self.robot = robot
        self.scenario = scenario
        self.sim = ArmSimulator(robot, SimConfig(seed=seed, arm_seed=arm_seed))
        self.all_joints = BAXTER_JOINT_ORDER
        self._arm_index = [BAXTER_JOINT_ORDER.index(n) for n in robot.joint_names]
        self._hold = default_hold(robot)
        self._rng = np.random.default_rng([seed, 3])
        self._lock = threading.Lock()
        self._pending: np.ndarray | None = None
        self._target: np.ndarray | None = None
        self.targets_commanded = 0
        self.targets_reached = 0
        self._reached_current = True
        self._held = False
        self._next_push = 2.0
        self.still_speed = still_speed
        self.contact_onset_stamp: float | None = None
        self._last_fast_stamp: float | None = None
        self._still_from: float | None = None
        self._settled_for = 0.0
        self.end_stamp: float | None = None
        self._stop = threading.Event()

    def request_stop(self, _reason: str = "") -> None:
        self._stop.set()

    def _on_command(self, message) -> None:
        if message.mode != POSITION_MODE or not set(self.robot.joint_names) <= set(message.names):
            return
        names = list(message.names)
        target = np.array([message.command[names.index(n)] for n in self.robot.joint_names])
        with self._lock:
            self._pending = target

    def _apply_command(self) -> None:
        with self._lock:
            target, self._pending = self._pending, None
        if target is None or (self._target is not None and np.allclose(target, self._target, atol=1e-6)):
            return
        self._target = target
        if np.max(np.abs(target - self.sim.data.qpos)) > 0.02:  # a move
            self.sim.command(target)
            self.targets_commanded += 1
            self._reached_current = False
        else:  # a target the arm is already at (a halt: its measured position) stops it there, and is no move
            self.sim.halt(target)
            self._reached_current = True

    def _scenario_step(self) -> None:
        sim = self.sim
        if self.scenario == "hold_after_move_3" and not self._held and self.targets_reached >= 3 \
                and self._settled_for >= 0.5:  # reached, and settled: a hand takes hold of a still arm
            sim.start_hold(self._hold.link, self._hold.point)
            self._held = True
        elif self.scenario == "push" and sim.t >= self._next_push:
            from ..sim.scenarios import _random_push

            spec = _random_push(self.robot, self._rng, sim.t)
            rotation, _ = sim.true_robot.link_pose(sim.data.qpos.copy(), self.robot.link_names[spec.link])
            sim.push(spec.link, spec.point, rotation @ spec.force, spec.duration)
            self._next_push += 3.0

    def spin(self) -> None:
        import rospy
        from sensor_msgs.msg import JointState

        JointCommand = joint_command_class()
        publisher = rospy.Publisher(JOINT_STATES, JointState, queue_size=10, tcp_nodelay=True)
        rospy.Subscriber(_command_topic(self.robot.joint_names[0].split("_", 1)[0]), JointCommand,
                         self._on_command, queue_size=10)
        period = 1.0 / self.sim.config.rate_hz
        n_all = len(self.all_joints)
        message = JointState(name=list(self.all_joints))
        start = time.monotonic()
        k = 0
        while not self._stop.is_set() and not rospy.is_shutdown():
            self._apply_command()
            self._scenario_step()
            sample, truth = self.sim.advance()
            k += 1
            position, velocity, effort = [0.0] * n_all, [0.0] * n_all, [0.0] * n_all
            for j, i in enumerate(self._arm_index):
                position[i], velocity[i], effort[i] = float(sample.q[j]), float(sample.qd[j]), float(sample.tau[j])
            delay = start + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            stamp = rospy.Time.now()
            message.header.seq = k
            message.header.stamp = stamp
            message.position, message.velocity, message.effort = position, velocity, effort
            publisher.publish(message)
            self._account(sample, truth, stamp.to_sec())

    def _account(self, sample, truth, stamp: float) -> None:
        if self._target is not None and not self._reached_current and not self.sim.moving and \
                np.max(np.abs(sample.q - self._target)) <= 0.02:
            self._reached_current = True
            self.targets_reached += 1
        if truth.contact and self.contact_onset_stamp is None:
            self.contact_onset_stamp = stamp
        speed = float(np.max(np.abs(self.sim.data.qvel)))
        settled = not self.sim.moving and speed < 0.01
        self._settled_for = self._settled_for + 1.0 / self.sim.config.rate_hz if settled else 0.0
        if speed >= self.still_speed:
            self._last_fast_stamp = stamp
            self._still_from = None
        elif self._still_from is None:
            self._still_from = stamp
        self.end_stamp = stamp

    def summary(self) -> dict:
        return {"scenario": self.scenario, "targets_commanded": self.targets_commanded,
                "targets_reached": self.targets_reached, "contact_onset_stamp": self.contact_onset_stamp,
                "still_from_stamp": self._still_from, "end_stamp": self.end_stamp}


def run_sim_node(robot, *, summary_path: Path | None = None, master_timeout: float = 5.0,
                 **options) -> dict:
    """Start ``torquewatch ros-sim`` and spin until SIGINT/SIGTERM; write the summary JSON; return it."""
    _require_ros()
    import rospy

    _check_master(master_timeout)
    node = SimNode(robot, **options)
    _init_node("torquewatch_sim")
    _install_stop_signals(node.request_stop)
    try:
        node.spin()
    finally:
        rospy.signal_shutdown("torquewatch ros-sim stops")
        summary = node.summary()
        if summary_path is not None:
            Path(summary_path).write_text(json.dumps(summary, indent=2) + "\n")
    return summary
