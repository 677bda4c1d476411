"""ROS 1 live: the monitor node that stops Baxter (``torquewatch ros``) and a simulated Baxter behind the same
topics (``torquewatch ros-sim``). Thin adapters: samples walk topic → :class:`torquewatch.monitor.Monitor` →
reaction command, as they do from a bag or the simulator.

ROS comes from Debian's packages (``rospy``, ``python3-sensor-msgs`` …; ``scripts/install-system-deps.sh
--ros``). ``baxter_core_msgs`` is not packaged by Debian: its ``JointCommand`` class is generated at run time
from the shipped ``.msg`` file (``genpy.dynamic``; the md5 equals Baxter's own).

Topics (DESIGN §6): in ``/robot/joint_states`` (``sensor_msgs/JointState``, matched by name),
``/robot/limb/<arm>/joint_command`` (``baxter_core_msgs/JointCommand``: ``q_cmd``, other nodes' only),
``/torquewatch/reset`` (``std_msgs/Empty``) and, with the gate, the user's commands on
``/torquewatch/limb/<arm>/joint_command`` (forwarded to Baxter's topic while no alarm is latched, dropped from the
alarm until reset); out ``/torquewatch/collision`` (``std_msgs/Bool``) and ``/torquewatch/level``
(``std_msgs/UInt8``: 0 none, 1 contact, 2 collision) at every sample, ``/torquewatch/external_torque``
(``sensor_msgs/JointState``, effort = τ_ext), on an alarm ``/torquewatch/contact`` (``geometry_msgs/WrenchStamped``,
base frame, frame_id = the link) and ``/torquewatch/contact_marker`` (``visualization_msgs/Marker``, an arrow),
``/torquewatch/diagnostics`` (``diagnostic_msgs/DiagnosticArray``: waiting, faults, stalls, other commanders, an
overridden halt), the reaction on ``/robot/limb/<arm>/joint_command`` (position mode 1 or torque mode 3, re-sent
at the sample rate until reset) and, with ``escalate``, Baxter's stop ``/robot/set_super_stop`` when the halt is
overridden. The load in the hand: in ``/torquewatch/payload`` (``geometry_msgs/Inertia``: ``m`` kg, NaN for a load of
unknown mass to estimate; ``com`` m in the last link's frame, NaN for the tool point), which the user's program
publishes at a grasp and a release; out ``/torquewatch/payload_estimate`` (``geometry_msgs/Inertia``, latched) when
an estimate is adopted, and a diagnostic when an alarm looks like an unannounced load or a model that does not fit.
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

from ..detect.base import LEVELS
from ..reaction import PathHistory
from ..samples import InputError, Sample
from .bags import REACTION_CALLERID

__all__ = ["ros_available", "joint_command_class", "MonitorNode", "SimNode", "run_monitor_node", "run_sim_node"]

log = logging.getLogger(__name__)

JOINT_STATES = "/robot/joint_states"
COLLISION = "/torquewatch/collision"
EXTERNAL_TORQUE = "/torquewatch/external_torque"
CONTACT = "/torquewatch/contact"
CONTACT_MARKER = "/torquewatch/contact_marker"
RESET = "/torquewatch/reset"
DIAGNOSTICS = "/torquewatch/diagnostics"
LEVEL = "/torquewatch/level"
PAYLOAD = "/torquewatch/payload"                    # in: geometry_msgs/Inertia (m NaN: unknown, estimate it)
PAYLOAD_ESTIMATE = "/torquewatch/payload_estimate"  # out: geometry_msgs/Inertia, each estimate adopted
SUPER_STOP = "/robot/set_super_stop"
POSITION_MODE = 1
TORQUE_MODE = 3
BASE_FRAME = "base"
#: ``/torquewatch/level``'s codes (std_msgs/UInt8): 0 none, 1 contact, 2 collision
LEVEL_CODES = {level: code for code, level in enumerate(LEVELS)}
#: After an alarm, the arm this far (rad, any joint) from where the reaction holds it: the halt is overridden.
OVERRIDE_RAD = 0.05
#: Baxter's controller holds the arm where it is when its last command is older than this (s).
COMMAND_TIMEOUT_S = 0.2
#: ros-sim: a target is reached within this distance (rad, every joint).
ARRIVAL_RAD = 0.02
#: ros-sim: a command has come to rest when it moves slower than this (rad/s, every joint) — a program that
#: filters its command towards the target as baxter_interface does comes to rest within a few cm of it.
RESTING_RAD_S = 0.1
#: ros-sim's hold scenario: the hand grips after the arm stayed this long (s) at its third target.
HOLD_AFTER_STAY_S = 0.3
#: The arm is judged overridden only from this long (s) after the alarm on: until then the contact itself may
#: still deflect the servo (a 40 N push moves Baxter's shoulder by ~0.04 rad), and the reaction stops its momentum.
OVERRIDE_AFTER_S = 1.0
#: The arm's largest distance from where the reaction holds it is reported from this long (s) after the alarm on
#: (the quasi-static phase, as the force at +2 s).
SETTLE_S = 2.0
#: The node asks the master for other commanders this long (s) after it starts (publishers register late).
COMMANDERS_SETTLE_S = 1.0


def _by_name(names, values, wanted) -> np.ndarray | None:
    """``values`` (one per name of ``names``) in the order of ``wanted``; None when a wanted name is missing or
    the lengths differ."""
    names = list(names)
    if len(values) != len(names) or not set(wanted) <= set(names):
        return None
    return np.array([values[names.index(n)] for n in wanted], dtype=float)


def _command_topic(arm: str) -> str:
    return f"/robot/limb/{arm}/joint_command"


def _gravity_topic(arm: str) -> str:
    """Baxter's gravity compensation: ``baxter_core_msgs/SEAJointState``, ``gravity_model_effort`` per joint."""
    return f"/robot/limb/{arm}/gravity_compensation_torques"


def _gate_topic(arm: str) -> str:
    """Where a user's program publishes its commands behind ``--gate`` (remapped from Baxter's topic)."""
    return f"/torquewatch/limb/{arm}/joint_command"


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


_HEADER_DEFINITION = "uint32 seq\ntime stamp\nstring frame_id\n"


def sea_joint_state_class():
    """``baxter_core_msgs/SEAJointState`` (``/robot/limb/<arm>/gravity_compensation_torques``: Baxter's own
    gravity model, ``gravity_model_effort``) generated from the shipped definition (genpy.dynamic)."""
    import genpy.dynamic

    text = (resources.files("torquewatch") / "data" / "msgs" / "SEAJointState.msg").read_text()
    text += "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n" + _HEADER_DEFINITION
    return genpy.dynamic.generate_dynamic("baxter_core_msgs/SEAJointState", text)["baxter_core_msgs/SEAJointState"]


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

    def write(self, topic: str, message, stamp_s: float, callerid: str | None = None) -> None:
        with self._lock:
            if self._writer is None:
                return
            connection = self._connections.get((topic, callerid))
            if connection is None:
                package, name = message._type.split("/")
                connection = self._writer.add_connection(topic, f"{package}/msg/{name}", msgdef=message._full_text,
                                                         md5sum=message._md5sum, callerid=callerid)
                self._connections[(topic, callerid)] = connection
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
    """The live monitor (see the module docstring). Build it, call :meth:`spin` (returns on stop, at the end
    of the driven experiment, or after ``wait_s`` without the robot), then :meth:`summary`.

    Parameters
    ----------
    robot : Robot (its joints are matched by name in ``/robot/joint_states``)
    detector : Detector (calibrated, or not)
    arm : "left" or "right" (Baxter's limb topic names)
    halt : react to an alarm (``reaction``) until ``/torquewatch/reset`` (False: only monitor)
    reaction : Reaction (default: halt)
    gate : be the arm's command gate: forward ``/torquewatch/limb/<arm>/joint_command`` to Baxter's topic while no
        alarm is latched, drop it from the alarm until reset
    escalate : when the halt is overridden (the arm moves > 0.05 rad from where the reaction holds it), also
        publish Baxter's stop ``/robot/set_super_stop``
    moves, seed : drive the seed's experiment (``moves`` random targets ±0.3 rad around neutral, as ``demo``)
    record : bag to write what the node receives, decides and commands
    wait_s : seconds to wait for the first joint state carrying the arm's joints (None: as long as it runs)
    """

    def __init__(self, robot, detector, *, arm: str = "left", halt: bool = True, reaction=None, gate: bool = False,
                 escalate: bool = False, moves: int = 0, seed: int = 0, record: Path | None = None,
                 move_time: float = 4.0, rest_before: float = 1.0, after_halt: float = 2.0,
                 wait_s: float | None = None, duration: float | None = None) -> None:
        from ..model import random_targets
        from ..monitor import Monitor
        from ..reaction import Reaction

        self.robot = robot
        self.detector = detector
        self.arm = arm
        self.reaction = reaction or Reaction()
        self._controller_gravity: np.ndarray | None = None  # Baxter's gravity_model_effort, the latest
        self.monitor = Monitor(detector, halt=halt, reaction=self.reaction,
                               controller_gravity=lambda _q: self._controller_gravity)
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
        self._summary = NodeSummary(detector=detector.kind, reaction=self.reaction.kind)
        self._missing_seen: set[str] = set()
        self._commanders_pending = True   # ask the master for other commanders (at start and at every alarm)
        self._overridden_pending = False  # an override to report from the spin loop
        self._override_reported = False   # this alarm's override was reported
        self._previous_level = "none"
        self._last_estimate = None    # the payload estimate last published
        self._diagnosed_cause = None  # the cause last diagnosed of the alarm under way
        self.stop_reason: str | None = None

    # -- set-up ------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import WrenchStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Empty, UInt8
        from visualization_msgs.msg import Marker

        self.JointCommand = joint_command_class()
        self._name = rospy.get_name()
        self._pub_collision = rospy.Publisher(COLLISION, Bool, queue_size=10)
        self._pub_level = rospy.Publisher(LEVEL, UInt8, queue_size=10)
        self._pub_external = rospy.Publisher(EXTERNAL_TORQUE, JointState, queue_size=10)
        self._pub_contact = rospy.Publisher(CONTACT, WrenchStamped, queue_size=10, latch=True)
        self._pub_marker = rospy.Publisher(CONTACT_MARKER, Marker, queue_size=10, latch=True)
        self._pub_diagnostics = rospy.Publisher(DIAGNOSTICS, DiagnosticArray, queue_size=10)
        self._pub_command = rospy.Publisher(_command_topic(self.arm), self.JointCommand, queue_size=10)
        # not latched: a robot-side node that connects later must not be stopped again
        self._pub_stop = rospy.Publisher(SUPER_STOP, Empty, queue_size=1) if self.escalate else None
        self._msg = {"Bool": Bool, "UInt8": UInt8, "JointState": JointState, "WrenchStamped": WrenchStamped,
                     "Marker": Marker, "DiagnosticArray": DiagnosticArray, "Empty": Empty}
        if self.record_path is not None:
            self._recorder = _BagRecorder(self.record_path)
        rospy.Subscriber(JOINT_STATES, JointState, self._on_joint_state, queue_size=100, tcp_nodelay=True)
        rospy.Subscriber(_command_topic(self.arm), self.JointCommand, self._on_command, queue_size=10)
        if self.gate:
            rospy.Subscriber(_gate_topic(self.arm), self.JointCommand, self._on_gated_command, queue_size=10,
                             tcp_nodelay=True)
        rospy.Subscriber(RESET, Empty, self._on_reset, queue_size=10)
        from geometry_msgs.msg import Inertia

        self._msg["Inertia"] = Inertia
        rospy.Subscriber(PAYLOAD, Inertia, self._on_payload, queue_size=10)
        self._pub_payload_estimate = rospy.Publisher(PAYLOAD_ESTIMATE, Inertia, queue_size=10, latch=True)
        rospy.Subscriber(_gravity_topic(self.arm), sea_joint_state_class(), self._on_gravity, queue_size=1,
                         tcp_nodelay=True)

    def _on_gravity(self, message) -> None:
        """Baxter's own gravity compensation, for comply's zero-g on the calibrated model (see the Monitor)."""
        gravity = _by_name(message.name, message.gravity_model_effort, self.names)
        if gravity is not None:
            self._controller_gravity = gravity

    def _record(self, topic: str, message, stamp: float | None = None, callerid: str | None = None) -> None:
        if self._recorder is not None:
            import rospy

            self._recorder.write(topic, message, rospy.get_time() if stamp is None else stamp, callerid)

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

    def _command_position(self, message) -> np.ndarray | None:
        """The arm's commanded joint angles of a position-mode JointCommand (None for other modes or joints)."""
        return _by_name(message.names, message.command, self.names) if message.mode == POSITION_MODE else None

    def _on_command(self, message) -> None:
        """Commands on Baxter's topic (the node's own are not q_cmd: they are its reaction, or forwarded)."""
        header = getattr(message, "_connection_header", None) or {}
        if header.get("callerid") == self._name:
            return
        self._record(_command_topic(self.arm), message, callerid=header.get("callerid"))
        position = self._command_position(message)
        if position is not None and not self.gate:
            with self._lock:
                self._q_cmd = position

    def _on_gated_command(self, message) -> None:
        """The user's program behind the gate: forwarded while no alarm is latched, dropped from the alarm."""
        position = self._command_position(message)
        caller = (getattr(message, "_connection_header", None) or {}).get("callerid")
        with self._lock:  # decided and published under the lock: no user command after the reaction's first
            # only a node that reacts drops commands (--no-halt only monitors: the gate stays open)
            latched = self.halt and (self.monitor.alarm is not None or self._stalled)
            if latched:
                self._summary.gated_commands += 1
            else:
                self._summary.forwarded_commands += 1
                if position is not None:
                    self._q_cmd = position
                self._pub_command.publish(message)
        self._record(_gate_topic(self.arm), message, callerid=caller)
        if not latched:
            self._record(_command_topic(self.arm), message, callerid=caller)

    def _on_payload(self, message) -> None:
        """The user's program announces the load in the hand (at a grasp, a release): it takes effect at the next
        joint state (a NaN mass: a load of unknown mass, estimated)."""
        com = (message.com.x, message.com.y, message.com.z)
        try:
            with self._lock:
                self.detector.set_payload(None if not np.isfinite(message.m) else float(message.m),
                                          np.array(com) if np.all(np.isfinite(com)) else None)
                self._summary.payload_announcements += 1
        except InputError as err:
            log.warning("payload: %s", err)
            self._publish_diagnostic(f"payload announcement refused: {err}", level=1)
            return
        self._record(PAYLOAD, message)
        log.info("payload announced: %s", "unknown mass (estimating)" if not np.isfinite(message.m)
                 else f"{message.m:g} kg")

    def _on_reset(self, _message) -> None:
        with self._lock:
            self._reset_pending = True
        self._record(RESET, _message)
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
                self._override_reported = False  # a new alarm's override is reported (and escalated) again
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
            self._track_moves(q)
            if step.new_alarm:
                self._on_alarm(step, stamp)
            self._check_override(stamp, q)
        collision = self._msg["Bool"](data=bool(decision.collision))
        self._pub_collision.publish(collision)
        level = self._msg["UInt8"](data=LEVEL_CODES[decision.level])
        self._pub_level.publish(level)
        if step.command is not None:
            self._publish_command(step.command, stamp)
        with self._lock:  # rospy runs one callback thread per publisher
            self.monitor.record_latency(received)
            self.monitor.stamp_latency.add(1000.0 * (rospy.get_time() - stamp))
        external = self._msg["JointState"]()
        external.header.stamp = message.header.stamp
        external.name = list(self.names)
        external.effort = [] if decision.external_torque is None else decision.external_torque.tolist()
        self._pub_external.publish(external)
        if decision.fault:
            self._publish_diagnostic(decision.fault, level=2)
        payload = decision.payload
        estimate = self.detector.last_estimate
        if estimate is not None and estimate is not self._last_estimate:
            self._last_estimate = estimate
            self._publish_payload_estimate(estimate, stamp)
        if decision.collision and decision.cause in ("payload", "model_mismatch") \
                and decision.cause != self._diagnosed_cause:
            from ..detect.payload import explain_cause

            self._diagnosed_cause = decision.cause
            self._summary.alarm_cause = decision.cause
            self._publish_diagnostic(explain_cause(decision.cause, payload), level=1)
        elif not decision.collision:
            self._diagnosed_cause = None
        if self._recorder is not None:
            self._record(JOINT_STATES, message, stamp)
            self._record(COLLISION, collision, stamp)
            self._record(LEVEL, level, stamp)
            self._record(EXTERNAL_TORQUE, external, stamp)

    # -- helpers (called with the lock held, except the publishers) ------------------------------------------
    def _track_moves(self, q: np.ndarray) -> None:
        moves = self.moves
        if moves is None or moves.commanded == 0 or moves.reached_current:
            return
        if np.max(np.abs(q - moves.targets[moves.commanded - 1])) <= 0.02:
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
        if decision.force is not None and decision.contact_point is not None:
            self._publish_contact(decision, stamp)

    def _publish_contact(self, decision, stamp: float) -> None:
        import rospy

        wrench = self._msg["WrenchStamped"]()
        wrench.header.stamp = rospy.Time.from_sec(stamp)
        wrench.header.frame_id = decision.link
        wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z = (float(v) for v in decision.force)
        self._pub_contact.publish(wrench)
        self._record(CONTACT, wrench, stamp)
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

    def _publish_command(self, command, stamp: float | None = None) -> None:
        """The reaction's command on Baxter's topic (position mode 1 or torque mode 3), recorded."""
        mode = TORQUE_MODE if command.mode == "torque" else POSITION_MODE
        message = self.JointCommand(mode=mode, command=command.values.tolist(), names=list(self.names))
        self._pub_command.publish(message)
        self._record(_command_topic(self.arm), message, stamp, REACTION_CALLERID)

    def _publish_payload_estimate(self, payload, stamp: float) -> None:
        message = self._msg["Inertia"](m=float(payload.mass_kg))
        message.com.x, message.com.y, message.com.z = (float(v) for v in payload.com)
        self._pub_payload_estimate.publish(message)
        self._record(PAYLOAD_ESTIMATE, message, stamp)
        with self._lock:
            self._summary.payload_estimate = payload.as_dict()
        log.info("payload estimated: %s", payload.describe())

    def _publish_diagnostic(self, text: str, *, level: int) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        status = DiagnosticStatus(level=level, name="torquewatch", message=text, hardware_id=self.robot.name)
        array = self._msg["DiagnosticArray"](status=[status])
        self._pub_diagnostics.publish(array)
        self._record(DIAGNOSTICS, array)

    # -- the main loop: driver, watchdog, end ---------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason
        self._stop.set()

    def other_commanders(self) -> list[str]:
        """The nodes other than this one that publish on Baxter's joint-command topic (asks the ROS master)."""
        import rosgraph

        publishers, _, _ = rosgraph.Master(self._name).getSystemState()
        topic = _command_topic(self.arm)
        return sorted(node for name, nodes in publishers if name == topic for node in nodes if node != self._name)

    def _check_commanders(self) -> None:
        try:
            others = self.other_commanders()
        except Exception as err:  # the master is gone: the stall watchdog speaks for the robot
            log.warning("could not ask the ROS master for other commanders (%s)", err)
            return
        with self._lock:
            known = set(self._summary.other_commanders)
            self._summary.other_commanders = sorted(known | set(others))
        new = sorted(set(others) - known)
        if new:
            text = (f"other commanders of {_command_topic(self.arm)}: {', '.join(new)}: "
                    + ("they bypass the gate (remap them to " + _gate_topic(self.arm) + ")" if self.gate else
                       "the halt cannot be guaranteed; run behind --gate and remap them to " + _gate_topic(self.arm)))
            log.warning(text)
            self._publish_diagnostic(text, level=1)

    def _report_override(self) -> None:
        text = (f"the halt was overridden: the arm moved more than {OVERRIDE_RAD} rad from where the reaction "
                f"holds it; another program commands it"
                + (f" ({', '.join(self._summary.other_commanders)})" if self._summary.other_commanders else ""))
        if self.escalate:
            self._pub_stop.publish(self._msg["Empty"]())
            self._record(SUPER_STOP, self._msg["Empty"]())
            with self._lock:
                self._summary.escalated = True
            text += f"; published {SUPER_STOP} (the arm is disabled)"
        log.error(text)
        self._publish_diagnostic(text, level=2)

    def spin(self, period: float = 0.01) -> None:
        """Run until stopped (signal, end of the driven experiment, ``duration``); waits for the robot, drives the
        moves and watches for stalls at ``period`` s."""
        import rospy

        self._connect()
        started = time.monotonic()
        max_gap = float(self.detector.params["max_gap"])
        next_wait_notice = started
        try:
            while not self._stop.is_set() and not rospy.is_shutdown():
                now = time.monotonic()
                with self._lock:
                    first, last, last_q = self._first_wall, self._last_receipt, self._last_q
                if self._commanders_pending and now - started >= COMMANDERS_SETTLE_S:
                    self._commanders_pending = False
                    self._check_commanders()
                if self._overridden_pending:
                    self._overridden_pending = False
                    self._report_override()
                if first is None:
                    if self.wait_s is not None and now - started > self.wait_s:
                        missing = sorted(self._missing_seen)
                        raise InputError(
                            f"joint_names: no message on {JOINT_STATES} carried the arm's joints within "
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
        finally:
            if self._recorder is not None:
                self._recorder.close()

    def _waiting_notice(self, waited: float) -> None:
        missing = sorted(self._missing_seen)
        text = f"waiting for {JOINT_STATES}" + (f" with the arm's joints (messages lack {', '.join(missing)})"
                                                 if missing else "") + f": {waited:.0f} s"
        if waited < 0.5 or int(waited) % 10 == 0:
            log.warning(text)
        self._publish_diagnostic(text, level=1)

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
            message = self.JointCommand(mode=POSITION_MODE, command=target.tolist(), names=list(self.names))
            with self._lock:  # not after an alarm that came in the meantime
                if moves.stopped:
                    return
                self._pub_command.publish(message)
                self._q_cmd = target.copy()
            self._record(_command_topic(self.arm), message, callerid=self._name)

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
        self._pub_level.publish(self._msg["UInt8"](data=LEVEL_CODES["collision"]))
        if newly:
            text = f"stall: no joint state on {JOINT_STATES} for {now - last:.3f} s (max_gap {max_gap} s)"
            log.warning(text)
            self._publish_diagnostic(text, level=2)
        if self.halt and last_q is not None:
            from ..reaction import ReactionCommand

            self._publish_command(ReactionCommand("position", last_q))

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
        result = {"detector": s.detector, "reaction": s.reaction, "moves_commanded": s.moves_commanded,
                  "moves_completed": s.moves_completed, "collision_detected": s.collision_detected,
                  "detected_during_move": s.detected_during_move, "halted": s.halted,
                  "detection_stamp": s.detection_stamp, "latency_ms": self.monitor.latency_ms(),
                  "stamp_latency_ms": self.monitor.stamp_latency.summary(), "samples": s.samples,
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
    torque) and obeys ``/robot/limb/<arm>/joint_command`` as Baxter's controller does: at each control tick the
    last command received wins; a position target (mode 1) is tracked at Baxter's joint speed limit; torque mode
    (mode 3) applies the commanded torques on top of the controller's gravity compensation (nominal model); a
    command older than :data:`COMMAND_TIMEOUT_S` makes the arm hold where it is; ``/robot/set_super_stop``
    disables the motors for good (a real Baxter needs ``/robot/set_super_enable`` and a person; ros-sim has no
    enable: restart it).

    ``scenario``: ``free``; ``hold_after_move_3`` (a hand grips the forearm once the arm has reached its third
    target — within 0.02 rad of a command that has come to rest — and stayed there 0.3 s, or at once when the
    command moves on before that, however the commands come); ``push`` (a 0.3 s push of 15–40 N on a random
    link from ``push_start`` s on, every ``push_every`` s)."""

    SCENARIOS = ("free", "hold_after_move_3", "push")

    def __init__(self, robot, *, scenario: str = "free", seed: int = 0, arm_seed: int = 0,
                 still_speed: float = 0.05, push_every: float = 3.0, push_start: float = 2.0,
                 rate_hz: float = 100.0) -> None:
        from ..sim import ArmSimulator, SimConfig, default_hold
        from .bags import BAXTER_JOINT_ORDER

        if scenario not in self.SCENARIOS:
            raise InputError(f"scenario: expected one of {', '.join(self.SCENARIOS)}, got {scenario!r}")
        if not set(robot.joint_names) <= set(BAXTER_JOINT_ORDER):
            raise InputError(f"robot: ros-sim simulates a Baxter arm, got {robot.name}")
        self.robot = robot
        self.scenario = scenario
        self.sim = ArmSimulator(robot, SimConfig(seed=seed, arm_seed=arm_seed, rate_hz=rate_hz))
        self.all_joints = BAXTER_JOINT_ORDER
        self._arm_index = [BAXTER_JOINT_ORDER.index(n) for n in robot.joint_names]
        self._hold = default_hold(robot)
        self._rng = np.random.default_rng([seed, 3])
        self._lock = threading.Lock()
        self._pending: tuple[str, np.ndarray, float] | None = None
        self._command: tuple[str, np.ndarray] | None = None
        self._command_wall: float | None = None
        self._timed_out = True
        self._disable_pending = False
        self.disabled_stamp: float | None = None
        self.commands = {"position": 0, "torque": 0, "ignored": 0}
        self.commands_by_caller: dict[str, int] = {}
        self.last_command_stamp_by_caller: dict[str, float] = {}
        self.timeouts = 0
        self.targets_reached = 0
        self._reached: list[np.ndarray] = []
        self.reached_stamps: list[float] = []
        self._departed = False
        self._command_history = PathHistory(0.1)   # the position commands of the last 0.1 s
        self._last_command: np.ndarray | None = None
        self._hold_command: np.ndarray | None = None
        self._recent_path = PathHistory(0.5)       # the arm's measured path of the last 0.5 s
        self._held = False
        self.grip_stamp: float | None = None
        self._third_since: float | None = None
        self._next_push = float(push_start)
        if not push_every > 0:
            raise InputError(f"push_every: expected > 0 s, got {push_every}")
        self.push_every = push_every
        self.still_speed = still_speed
        self.contact_onset_stamp: float | None = None
        self.contact_force_n = 0.0
        self.max_contact_force_n = 0.0
        self._still_from: float | None = None
        self.end_stamp: float | None = None
        self._stop = threading.Event()

    def request_stop(self, _reason: str = "") -> None:
        self._stop.set()

    def _on_command(self, message) -> None:
        values = _by_name(message.names, message.command, self.robot.joint_names) \
            if message.mode in (POSITION_MODE, TORQUE_MODE) else None
        if values is None or not np.all(np.isfinite(values)):
            with self._lock:
                self.commands["ignored"] += 1
            return
        mode = "position" if message.mode == POSITION_MODE else "torque"
        caller = (getattr(message, "_connection_header", None) or {}).get("callerid", "?")
        import rospy

        with self._lock:
            self._pending = (mode, values, time.monotonic())
            self.commands[mode] += 1
            self.commands_by_caller[caller] = self.commands_by_caller.get(caller, 0) + 1
            self.last_command_stamp_by_caller[caller] = rospy.get_time()

    def _on_super_stop(self, _message) -> None:
        with self._lock:
            self._disable_pending = True

    def _control_tick(self, now: float) -> None:
        """Baxter's controller at one tick: the last command wins; a stale one holds the arm where it is."""
        with self._lock:
            pending, self._pending = self._pending, None
            disable, self._disable_pending = self._disable_pending, False
        sim = self.sim
        if disable and sim.mode != "disabled":
            sim.disable()
            self.disabled_stamp = sim.t
            log.warning("ros-sim: %s received: the arm's motors are disabled", SUPER_STOP)
        if sim.mode == "disabled":
            return
        if pending is not None:
            mode, values, wall = pending
            self._command_wall = wall
            self._timed_out = False
            if mode == "torque":
                sim.torque_mode(values)
            elif self._command is None or self._command[0] != "position" or \
                    not np.array_equal(values, self._command[1]) or sim.mode != "position":
                sim.track(values)
            self._command = (mode, values)
        elif not self._timed_out and self._command_wall is not None and \
                now - self._command_wall > COMMAND_TIMEOUT_S:
            self._timed_out = True
            self.timeouts += 1
            self._command = None
            sim.halt(sim.data.qpos.copy())  # Baxter holds where the arm is

    def _scenario_step(self, stamp: float) -> None:
        sim = self.sim
        if self.scenario == "hold_after_move_3" and not self._held and self.targets_reached >= 3:
            third = self._reached[2]
            command = self._command[1] if self._command is not None and self._command[0] == "position" else None
            moved_on = command is not None and float(np.max(np.abs(command - third))) > ARRIVAL_RAD
            stayed = self._third_since is not None and stamp - self._third_since >= HOLD_AFTER_STAY_S
            if stayed or moved_on:  # a hand takes hold where the arm is: 0.3 s at its third target, or as it leaves
                sim.start_hold(self._hold.link, self._hold.point)
                self._held = True
                self.grip_stamp = stamp
        elif self.scenario == "push" and sim.t >= self._next_push:
            from ..sim.scenarios import _random_push

            spec = _random_push(self.robot, self._rng, sim.t)
            rotation, _ = sim.true_robot.link_pose(sim.data.qpos.copy(), self.robot.link_names[spec.link])
            sim.push(spec.link, spec.point, rotation @ spec.force, spec.duration)
            self._next_push += self.push_every

    def spin(self) -> None:
        import rospy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Empty

        JointCommand = joint_command_class()
        SEAJointState = sea_joint_state_class()
        publisher = rospy.Publisher(JOINT_STATES, JointState, queue_size=10, tcp_nodelay=True)
        arm = self.robot.joint_names[0].split("_", 1)[0]
        gravity_publisher = rospy.Publisher(_gravity_topic(arm), SEAJointState, queue_size=1, tcp_nodelay=True)
        gravity = SEAJointState(name=list(self.robot.joint_names))
        rospy.Subscriber(_command_topic(arm), JointCommand, self._on_command, queue_size=10, tcp_nodelay=True)
        rospy.Subscriber(SUPER_STOP, Empty, self._on_super_stop, queue_size=1)
        period = 1.0 / self.sim.config.rate_hz
        n_all = len(self.all_joints)
        message = JointState(name=list(self.all_joints))
        start = time.monotonic()
        k = 0
        while not self._stop.is_set() and not rospy.is_shutdown():
            self._control_tick(time.monotonic())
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
            gravity.header.stamp = stamp
            gravity.actual_position, gravity.actual_effort = sample.q.tolist(), sample.tau.tolist()
            gravity.gravity_model_effort = self.sim.feedforward_torque(self.sim.data.qpos).tolist()
            gravity_publisher.publish(gravity)
            self._account(sample, truth, stamp.to_sec())
            self._scenario_step(stamp.to_sec())

    def _account(self, sample, truth, stamp: float) -> None:
        """Targets reached: the arm within ARRIVAL_RAD of a position command that has come to rest (it moved less
        than RESTING_RAD_S over the last 0.1 s), after having been away from it, and not the target reached last.
        A command that jumps to where the arm has just been (a halt, a retract: a point of its last 0.5 s of path) is
        a hold, no target."""
        command = self._command[1] if self._command is not None and self._command[0] == "position" else None
        history = self._command_history
        recent = self._recent_path
        recent.add(stamp, sample.q)
        if command is not None:
            previous = self._last_command
            if previous is not None and not np.array_equal(command, previous):
                jump = float(np.max(np.abs(command - previous))) > ARRIVAL_RAD
                on_path = jump and min(float(np.max(np.abs(command - q)))
                                       for _, q in recent) <= ARRIVAL_RAD
                if on_path:
                    self._hold_command, self._departed = command.copy(), False
                elif self._hold_command is not None and \
                        float(np.max(np.abs(command - self._hold_command))) > ARRIVAL_RAD:
                    self._hold_command = None
            self._last_command = command
            history.add(stamp, command)
            error = float(np.max(np.abs(sample.q - command)))
            if error > ARRIVAL_RAD and self._hold_command is None:
                self._departed = True
            since, before = history.oldest
            resting = stamp - since >= 0.05 and \
                float(np.max(np.abs(command - before))) <= RESTING_RAD_S * (stamp - since)
            new = not self._reached or float(np.max(np.abs(command - self._reached[-1]))) > ARRIVAL_RAD
            if self._departed and resting and error <= ARRIVAL_RAD and new:
                self._reached.append(command.copy())
                self.reached_stamps.append(stamp)
                self.targets_reached += 1
                self._departed = False
        else:
            history.clear()
        if self.targets_reached >= 3 and self._third_since is None and \
                float(np.max(np.abs(sample.q - self._reached[2]))) <= ARRIVAL_RAD:
            self._third_since = stamp
        elif self._third_since is not None and not self._held and \
                float(np.max(np.abs(sample.q - self._reached[2]))) > ARRIVAL_RAD:
            self._third_since = None
        if truth.contact and self.contact_onset_stamp is None:
            self.contact_onset_stamp = stamp
        self.contact_force_n = float(np.linalg.norm(truth.force))
        self.max_contact_force_n = max(self.max_contact_force_n, self.contact_force_n)
        speed = float(np.max(np.abs(self.sim.data.qvel)))
        if speed >= self.still_speed:
            self._still_from = None
        elif self._still_from is None:
            self._still_from = stamp
        self.end_stamp = stamp

    def summary(self) -> dict:
        return {"scenario": self.scenario, "targets_reached": self.targets_reached,
                "targets_reached_stamps": list(self.reached_stamps), "grip_stamp": self.grip_stamp,
                "contact_onset_stamp": self.contact_onset_stamp, "contact_force_n": self.contact_force_n,
                "max_contact_force_n": self.max_contact_force_n, "still_from_stamp": self._still_from,
                "end_stamp": self.end_stamp, "commands": dict(self.commands),
                "commands_by_caller": dict(self.commands_by_caller),
                "last_command_stamp_by_caller": dict(self.last_command_stamp_by_caller), "timeouts": self.timeouts,
                "disabled_stamp": self.disabled_stamp}


def run_sim_node(robot, *, summary_path: Path | None = None, master_timeout: float = 5.0,
                 **options) -> dict:
    """Start ``torquewatch ros-sim`` and spin until SIGINT/SIGTERM; write the summary JSON; return it."""
    _require_ros()
    import rospy

    node = SimNode(robot, **options)  # bad options fail before the master is asked for
    _check_master(master_timeout)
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
