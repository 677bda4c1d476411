"""ROS 1 (rospy): the adapter that moves Baxter's messages to and from the transport-free
:class:`torquewatch.ros.node.MonitorNode` (``torquewatch ros``).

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

import logging
import time
from importlib import resources
from pathlib import Path
import numpy as np

from ..io.bags import REACTION_CALLERID
from ..samples import InputError
from .node import MonitorNode, by_name, install_stop_signals
from .recorder import Ros1BagRecorder

__all__ = ["ros_available", "joint_command_class", "sea_joint_state_class", "Ros1Transport", "run_monitor_node"]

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


def command_topic(arm: str) -> str:
    return f"/robot/limb/{arm}/joint_command"


def gravity_topic(arm: str) -> str:
    """Baxter's gravity compensation: ``baxter_core_msgs/SEAJointState``, ``gravity_model_effort`` per joint."""
    return f"/robot/limb/{arm}/gravity_compensation_torques"


def gate_topic(arm: str) -> str:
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


def require_ros() -> None:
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


def check_master(master_timeout: float) -> None:
    import os

    import rosgraph

    uri = os.environ.get("ROS_MASTER_URI", "http://localhost:11311")
    deadline = time.monotonic() + master_timeout
    while not rosgraph.is_master_online():
        if time.monotonic() >= deadline:
            raise InputError(f"ros: cannot reach the ROS master at {uri} (is roscore running? ROS_MASTER_URI)")
        time.sleep(0.2)


def init_node(name: str) -> None:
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


def _callerid(message) -> str | None:
    return (getattr(message, "_connection_header", None) or {}).get("callerid")


class Ros1Transport:
    """Baxter's topics on rospy for a :class:`MonitorNode` (see the module docstring). Create it after
    ``rospy.init_node``; it subscribes at once and feeds ``node``."""

    def __init__(self, node: MonitorNode, *, arm: str = "left", escalate: bool = False,
                 record: Path | None = None) -> None:
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
        from geometry_msgs.msg import Inertia, Point, WrenchStamped
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Empty, UInt8
        from visualization_msgs.msg import Marker

        self.node = node
        self.arm = arm
        self.topic_joint_states = JOINT_STATES
        self.topic_command = command_topic(arm)
        self.topic_gate = gate_topic(arm)
        self.JointCommand = joint_command_class()
        self._name = rospy.get_name()
        self._rospy = rospy
        self._Bool, self._UInt8, self._JointState, self._Empty = Bool, UInt8, JointState, Empty
        self._WrenchStamped, self._Marker, self._Point, self._Inertia = WrenchStamped, Marker, Point, Inertia
        self._DiagnosticArray, self._DiagnosticStatus = DiagnosticArray, DiagnosticStatus
        self._recorder = Ros1BagRecorder(record) if record is not None else None
        self._pub_collision = rospy.Publisher(COLLISION, Bool, queue_size=10)
        self._pub_level = rospy.Publisher(LEVEL, UInt8, queue_size=10)
        self._pub_external = rospy.Publisher(EXTERNAL_TORQUE, JointState, queue_size=10)
        self._pub_contact = rospy.Publisher(CONTACT, WrenchStamped, queue_size=10, latch=True)
        self._pub_marker = rospy.Publisher(CONTACT_MARKER, Marker, queue_size=10, latch=True)
        self._pub_diagnostics = rospy.Publisher(DIAGNOSTICS, DiagnosticArray, queue_size=10)
        self._pub_command = rospy.Publisher(self.topic_command, self.JointCommand, queue_size=10)
        # not latched: a robot-side node that connects later must not be stopped again
        self._pub_stop = rospy.Publisher(SUPER_STOP, Empty, queue_size=1) if escalate else None
        self._pub_payload_estimate = rospy.Publisher(PAYLOAD_ESTIMATE, Inertia, queue_size=10, latch=True)
        rospy.Subscriber(JOINT_STATES, JointState, self._on_joint_state, queue_size=100, tcp_nodelay=True)
        rospy.Subscriber(self.topic_command, self.JointCommand, self._on_command, queue_size=10)
        if node.gate:
            rospy.Subscriber(self.topic_gate, self.JointCommand, self._on_gated_command, queue_size=10,
                             tcp_nodelay=True)
        rospy.Subscriber(RESET, Empty, self._on_reset, queue_size=10)
        rospy.Subscriber(PAYLOAD, Inertia, self._on_payload, queue_size=10)
        rospy.Subscriber(gravity_topic(arm), sea_joint_state_class(), self._on_gravity, queue_size=1,
                         tcp_nodelay=True)

    # -- recording ---------------------------------------------------------------------------------------------
    def _record(self, topic: str, message, stamp: float | None = None, callerid: str | None = None) -> None:
        if self._recorder is not None:
            self._recorder.write(topic, message, self._rospy.get_time() if stamp is None else stamp, callerid)

    def close(self) -> None:
        if self._recorder is not None:
            self._recorder.close()

    # -- in ------------------------------------------------------------------------------------------------------
    def _position(self, message) -> np.ndarray | None:
        """The arm's commanded joint angles of a position-mode JointCommand (None for other modes or joints)."""
        return by_name(message.names, message.command, self.node.names) if message.mode == POSITION_MODE else None

    def _on_joint_state(self, message) -> None:
        received = time.perf_counter()
        if self.node.stopping:
            return
        stamp = message.header.stamp.to_sec() or self._rospy.get_time()
        self._record(JOINT_STATES, message, stamp)
        self.node.on_joint_state(message.name, message.position, message.velocity, message.effort, stamp, received)

    def _on_command(self, message) -> None:
        """Commands on Baxter's topic (the node's own are not q_cmd: they are its reaction, or forwarded)."""
        caller = _callerid(message)
        if caller == self._name:
            return
        self._record(self.topic_command, message, callerid=caller)
        self.node.on_command(self._position(message))

    def _on_gated_command(self, message) -> None:
        caller = _callerid(message)
        forwarded = self.node.on_gated_command(self._position(message), lambda: self._pub_command.publish(message))
        self._record(self.topic_gate, message, callerid=caller)
        if forwarded:
            self._record(self.topic_command, message, callerid=caller)

    def _on_payload(self, message) -> None:
        if self.node.on_payload(message.m, (message.com.x, message.com.y, message.com.z)):
            self._record(PAYLOAD, message)

    def _on_reset(self, message) -> None:
        self.node.on_reset()
        self._record(RESET, message)

    def _on_gravity(self, message) -> None:
        self.node.on_gravity(by_name(message.name, message.gravity_model_effort, self.node.names))

    # -- out -----------------------------------------------------------------------------------------------------
    def now(self) -> float:
        return self._rospy.get_time()

    def shutdown_requested(self) -> bool:
        return self._rospy.is_shutdown()

    def publish_decision(self, stamp: float, collision: bool, level: int) -> None:
        collision_message, level_message = self._Bool(data=collision), self._UInt8(data=level)
        self._pub_collision.publish(collision_message)
        self._pub_level.publish(level_message)
        self._record(COLLISION, collision_message, stamp)
        self._record(LEVEL, level_message, stamp)

    def publish_external_torque(self, stamp: float, external_torque, names) -> None:
        external = self._JointState()
        external.header.stamp = self._rospy.Time.from_sec(stamp)
        external.name = list(names)
        external.effort = [] if external_torque is None else external_torque.tolist()
        self._pub_external.publish(external)
        self._record(EXTERNAL_TORQUE, external, stamp)

    def publish_command(self, command, stamp: float | None, *, reaction: bool = True) -> None:
        """Position mode 1 or torque mode 3 on Baxter's topic, recorded (the reaction's under its own callerid)."""
        mode = TORQUE_MODE if command.mode == "torque" else POSITION_MODE
        message = self.JointCommand(mode=mode, command=command.values.tolist(), names=list(self.node.names))
        self._pub_command.publish(message)
        self._record(self.topic_command, message, stamp, REACTION_CALLERID if reaction else self._name)

    def publish_contact(self, decision, stamp: float) -> None:
        wrench = self._WrenchStamped()
        wrench.header.stamp = self._rospy.Time.from_sec(stamp)
        wrench.header.frame_id = decision.link
        wrench.wrench.force.x, wrench.wrench.force.y, wrench.wrench.force.z = (float(v) for v in decision.force)
        self._pub_contact.publish(wrench)
        self._record(CONTACT, wrench, stamp)
        Marker = self._Marker
        marker = Marker(type=Marker.ARROW, action=Marker.ADD, ns="torquewatch", id=0)
        marker.header.stamp = wrench.header.stamp
        marker.header.frame_id = BASE_FRAME
        tail, point = contact_arrow(decision)
        marker.points = [self._Point(*tail.tolist()), self._Point(*point.tolist())]
        marker.scale.x, marker.scale.y, marker.scale.z = 0.01, 0.02, 0.03
        marker.color.r, marker.color.a = 1.0, 1.0
        marker.pose.orientation.w = 1.0
        self._pub_marker.publish(marker)

    def publish_diagnostic(self, text: str, level: int) -> None:
        status = self._DiagnosticStatus(level=level, name="torquewatch", message=text,
                                        hardware_id=self.node.robot.name)
        array = self._DiagnosticArray(status=[status])
        self._pub_diagnostics.publish(array)
        self._record(DIAGNOSTICS, array)

    def publish_payload_estimate(self, payload, stamp: float) -> None:
        message = self._Inertia(m=float(payload.mass_kg))
        message.com.x, message.com.y, message.com.z = (float(v) for v in payload.com)
        self._pub_payload_estimate.publish(message)
        self._record(PAYLOAD_ESTIMATE, message, stamp)

    def super_stop(self) -> str | None:
        if self._pub_stop is None:
            return None
        self._pub_stop.publish(self._Empty())
        self._record(SUPER_STOP, self._Empty())
        return f"published {SUPER_STOP} (the arm is disabled)"

    def other_commanders(self) -> list[str]:
        """The nodes other than this one that publish on Baxter's joint-command topic (asks the ROS master)."""
        import rosgraph

        publishers, _, _ = rosgraph.Master(self._name).getSystemState()
        return sorted(node for name, nodes in publishers if name == self.topic_command
                      for node in nodes if node != self._name)


def contact_arrow(decision) -> tuple[np.ndarray, np.ndarray]:
    """The contact's arrow for rviz: (tail, head) in the base frame (m), 1 cm per N, pointing at the contact."""
    point = np.asarray(decision.contact_point, dtype=float)
    return point - 0.01 * np.asarray(decision.force, dtype=float), point


def run_monitor_node(robot, detector, *, arm: str = "left", escalate: bool = False, record: Path | None = None,
                     master_timeout: float = 5.0, **options) -> tuple[dict, MonitorNode]:
    """Start the node (``torquewatch ros``), spin until it stops; returns (summary, node)."""
    require_ros()
    import rospy

    check_master(master_timeout)
    node = MonitorNode(robot, detector, escalate=escalate, record=record, **options)
    init_node("torquewatch")
    install_stop_signals(node.request_stop)
    transport = Ros1Transport(node, arm=arm, escalate=escalate, record=record)
    node.attach(transport)
    try:
        node.spin()
    finally:
        transport.close()
        rospy.signal_shutdown("torquewatch stops")
    summary = node.summary()
    if summary["skipped_messages"]:
        log.warning("skipped %d joint-state messages without the arm's joints (%s)",
                    summary["skipped_messages"], ", ".join(sorted(node.missing_seen)) or "length mismatch")
    return summary, node
