"""ROS 2 over DDS, without rclpy: the ``cyclonedds`` Python package (the DDS that rmw_cyclonedds uses) speaking
what a ROS 2 node speaks, and the adapter that moves a ros2_control arm's messages to and from the transport-free
:class:`torquewatch.ros.node.MonitorNode` (``torquewatch ros2``).

On the wire, as rmw_cyclonedds puts it (DESIGN §6b): topic ``/name`` is the DDS topic ``rt/name``; a type
``pkg/msg/Name`` is ``pkg::msg::dds_::Name_``, final, XCDR1 (:mod:`torquewatch.ros.ros2_msgs`); each endpoint
carries Jazzy's ``typehash=RIHS01_…;`` in its USER_DATA and the participant ``enclave=/;``; the node announces its
readers and writers on ``ros_discovery_info`` (``rmw_dds_common/ParticipantEntitiesInfo``), which is what
``ros2 node list`` and ``ros2 topic info`` read. Humble differs in the GID's length (24 bytes, 16 from Iron on)
and has no type hash: ``distro="humble"``.

QoS: joint states are read best-effort, volatile, keep-last (that matches reliable, best-effort and
transient-local publishers alike); everything the node publishes is reliable, volatile, keep-last 10 (the
rclcpp default), the payload estimate reliable transient-local (latched); commands, resets and payload
announcements are read reliable (as rclcpp's default subscription).

The node's topics: in ``/joint_states`` (``sensor_msgs/JointState``: joints by name, ``effort`` = measured joint
torque), ``/<controller>/joint_trajectory`` (other writers' trajectories: the commanded angles, and who else
commands the arm), ``/torquewatch/reset`` (``std_msgs/Empty``), ``/torquewatch/payload``
(``geometry_msgs/Inertia``) and, with the gate, ``/torquewatch/<controller>/joint_trajectory``; out
``/torquewatch/collision`` (``std_msgs/Bool``), ``/torquewatch/level`` (``std_msgs/UInt8``),
``/torquewatch/external_torque`` (``sensor_msgs/JointState``, effort = τ_ext), on an alarm
``/torquewatch/contact`` (``geometry_msgs/WrenchStamped``) and ``/torquewatch/marker``
(``visualization_msgs/Marker``), ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``),
``/torquewatch/payload_estimate`` (``geometry_msgs/Inertia``), and the reaction the ros2_control way: a
``trajectory_msgs/JointTrajectory`` on ``/<controller>/joint_trajectory``, which the JointTrajectoryController
takes in place of the trajectory it follows (halt: one point at the hold position; retract: the travelled path in
reverse), re-sent while the alarm is latched.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..samples import InputError
from . import ros2_msgs as msg
from .node import MonitorNode

__all__ = ["ros2_available", "Ros2Context", "Ros2Transport", "TrajectoryPlayback", "run_ros2_node",
           "trajectory_topic", "gate_topic", "DISTROS"]

log = logging.getLogger(__name__)

DISTROS = ("jazzy", "humble")
COLLISION = "/torquewatch/collision"
LEVEL = "/torquewatch/level"
EXTERNAL_TORQUE = "/torquewatch/external_torque"
CONTACT = "/torquewatch/contact"
MARKER = "/torquewatch/marker"
DIAGNOSTICS = "/diagnostics"
RESET = "/torquewatch/reset"
PAYLOAD = "/torquewatch/payload"
PAYLOAD_ESTIMATE = "/torquewatch/payload_estimate"
DISCOVERY_INFO = "ros_discovery_info"  # rmw's graph topic: no rt/ prefix
#: a halt's one point is reached this long (s) after the controller takes it (a JointTrajectoryController
#: interpolates from where the arm is; zero would ask a step)
HALT_TIME_FROM_START_S = 0.1
#: a reaction's trajectory is re-sent at most this often (s) while the alarm is latched: the controller keeps
#: the last one it took, re-sending only wins over other writers
RESEND_PERIOD_S = 0.01


def trajectory_topic(controller: str) -> str:
    """The JointTrajectoryController's topic: ``/<controller>/joint_trajectory``."""
    return f"/{controller.strip('/')}/joint_trajectory"


def gate_topic(controller: str) -> str:
    """Where a user's program publishes its trajectories behind ``--gate``."""
    return f"/torquewatch/{controller.strip('/')}/joint_trajectory"


def ros2_available() -> str | None:
    """None when the cyclonedds package imports, else what is missing (one line)."""
    try:
        import cyclonedds.core as _core  # noqa: F401

        del _core
    except ImportError as err:
        return f"ros2: cannot import cyclonedds ({err}): pip install the pinned 'cyclonedds' (make test does)"
    return None


def domain_id_from_env(domain_id: int | None) -> int:
    """``domain_id``, else ``ROS_DOMAIN_ID``, else 0 (checked: 0–232, as ROS 2 allows)."""
    if domain_id is None:
        text = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            domain_id = int(text) if text else 0
        except ValueError:
            raise InputError(f"ROS_DOMAIN_ID: expected an integer, got {text!r}") from None
    if not 0 <= domain_id <= 232:
        raise InputError(f"domain_id: expected 0 to 232, got {domain_id}")
    return domain_id


def _type_hash(cls, distro: str) -> str | None:
    """RIHS01 type hash of a message class (rosbags computes it from the .msg definitions), Jazzy only."""
    if distro != "jazzy" or cls not in msg.ROS_TYPE_NAMES:
        return None
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY).hash_rihs01(msg.ros_type_name(cls))


class Ros2Context:
    """One DDS participant as one ROS 2 node: topics named as rmw names them, QoS, USER_DATA, the graph
    (``ros_discovery_info``), and one thread that takes every reader's samples and calls its callback.

    Parameters
    ----------
    node_name, namespace : the ROS 2 node's name (``ros2 node list`` shows ``namespace/node_name``)
    domain_id : DDS domain (``ROS_DOMAIN_ID``)
    distro : "jazzy" (16-byte GIDs, type hashes) or "humble" (24-byte GIDs)
    """

    def __init__(self, node_name: str, *, namespace: str = "/", domain_id: int = 0, distro: str = "jazzy") -> None:
        problem = ros2_available()
        if problem:
            raise InputError(problem)
        if distro not in DISTROS:
            raise InputError(f"distro: expected one of {', '.join(DISTROS)}, got {distro!r}")
        from cyclonedds.core import Policy, Qos, WaitSet
        from cyclonedds.domain import DomainParticipant

        self.node_name, self.namespace, self.distro = node_name, namespace, distro
        self._Policy, self._Qos = Policy, Qos
        self.participant = DomainParticipant(domain_id, qos=Qos(Policy.Userdata(b"enclave=/;")))
        self._topics: dict[str, object] = {}
        self._readers: list[tuple[object, object, Callable]] = []
        self._reader_gids: list[bytes] = []
        self._writer_gids: list[bytes] = []
        self._waitset = WaitSet(self.participant)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._graph: dict[bytes, str] = {}  # endpoint GID (16 bytes) -> "namespace/node" from others' discovery info
        self._logged: set = set()          # the kinds of callback failure logged once
        info = msg.ParticipantEntitiesInfo if distro == "jazzy" else msg.ParticipantEntitiesInfoHumble
        self._Info = info
        self._info_writer = self._writer_raw(DISCOVERY_INFO, info, self.qos("latched", depth=1), track=False)
        # every participant's info is one keyless instance: a deep history keeps each until it is taken, and the
        # node's own are not read back
        self.reader(DISCOVERY_INFO, info, self._on_discovery_info, qos="latched", depth=100, raw_name=True,
                    track=False, ignore_local=True)
        from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsParticipant, BuiltinTopicDcpsPublication

        self._publications = BuiltinDataReader(self.participant, BuiltinTopicDcpsPublication)
        # a participant that joins later and reads ros_discovery_info volatile (as RustDDS's ros2-client does)
        # only learns of this node from an announcement made after it joined: one is made for each newcomer
        self._participants = BuiltinDataReader(self.participant, BuiltinTopicDcpsParticipant)
        self._participants_seen: set[bytes] = set()
        self._known_writers: dict[bytes, tuple[str, bytes]] = {}  # writer GUID -> (topic, participant GUID)
        self.errors = 0

    # -- QoS and entities ---------------------------------------------------------------------------------------
    def qos(self, profile: str, depth: int = 10, type_hash: str | None = None, ignore_local: bool = False):
        """``sensor`` (best-effort, volatile, keep-last ``depth``), ``default`` (reliable, volatile, keep-last
        ``depth``) or ``latched`` (reliable, transient-local, keep-last ``depth``: 1 for writers); all XCDR1; ``ignore_local``: a reader
        that does not see this participant's own writers."""
        from cyclonedds.util import duration

        Policy = self._Policy
        policies = [Policy.DataRepresentation(use_cdrv0_representation=True)]
        if profile == "sensor":
            policies += [Policy.Reliability.BestEffort, Policy.Durability.Volatile, Policy.History.KeepLast(depth)]
        elif profile == "default":
            policies += [Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.Volatile,
                         Policy.History.KeepLast(depth)]
        elif profile == "latched":
            policies += [Policy.Reliability.Reliable(duration(milliseconds=100)), Policy.Durability.TransientLocal,
                         Policy.History.KeepLast(depth)]
        else:
            raise ValueError(profile)
        if type_hash is not None:
            policies.append(Policy.Userdata(f"typehash={type_hash};".encode()))
        if ignore_local:
            policies.append(Policy.IgnoreLocal.Participant)
        return self._Qos(*policies)

    def _topic(self, name: str, cls, raw_name: bool = False):
        from cyclonedds.topic import Topic

        dds_name = name if raw_name else "rt" + (name if name.startswith("/") else "/" + name)
        topic = self._topics.get(dds_name)
        if topic is None:
            topic = Topic(self.participant, dds_name, cls)
            self._topics[dds_name] = topic
        return topic

    def _writer_raw(self, name: str, cls, qos, *, raw_name: bool = True, track: bool = True):
        from cyclonedds.pub import DataWriter

        writer = DataWriter(self.participant, self._topic(name, cls, raw_name), qos=qos)
        if track:
            self._writer_gids.append(writer.guid.bytes)
        return writer

    def writer(self, name: str, cls, qos: str = "default", depth: int = 10):
        """A writer on ROS 2 topic ``name`` (``/a/b``) of message class ``cls``."""
        writer = self._writer_raw(name, cls, self.qos(qos, depth, _type_hash(cls, self.distro)), raw_name=False)
        self.announce()
        return writer

    def reader(self, name: str, cls, callback: Callable, qos: str = "default", depth: int = 10, *,
               raw_name: bool = False, track: bool = True, ignore_local: bool = True):
        """A reader on ROS 2 topic ``name``; ``callback(message)`` is called from the context's thread for every
        sample taken (:meth:`start`)."""
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState
        from cyclonedds.sub import DataReader

        reader = DataReader(self.participant, self._topic(name, cls, raw_name),
                            qos=self.qos(qos, depth, _type_hash(cls, self.distro), ignore_local=ignore_local))
        condition = ReadCondition(reader, SampleState.NotRead | ViewState.Any | InstanceState.Alive)
        self._waitset.attach(condition)
        self._readers.append((reader, condition, callback))
        if track:
            self._reader_gids.append(reader.guid.bytes)
            self.announce()
        return reader

    @property
    def gid(self) -> bytes:
        return self.participant.guid.bytes

    def _gid(self, guid16: bytes):
        if self.distro == "jazzy":
            return msg.Gid(data=list(guid16))
        return msg.GidHumble(data=list(guid16) + [0] * 8)

    def announce(self) -> None:
        """Publish this node's readers and writers on ``ros_discovery_info`` (latched)."""
        entity = (msg.NodeEntitiesInfo if self.distro == "jazzy" else msg.NodeEntitiesInfoHumble)(
            node_namespace=self.namespace, node_name=self.node_name,
            reader_gid_seq=[self._gid(g) for g in self._reader_gids],
            writer_gid_seq=[self._gid(g) for g in self._writer_gids])
        self._info_writer.write(self._Info(gid=self._gid(self.gid), node_entities_info_seq=[entity]))

    def _on_discovery_info(self, info) -> None:
        graph = {}
        for node in info.node_entities_info_seq:
            name = node.node_namespace.rstrip("/") + "/" + node.node_name
            for gid in list(node.writer_gid_seq) + list(node.reader_gid_seq):
                graph[bytes(gid.data[:16])] = name
        with self._lock:
            self._graph.update(graph)

    def writers_of(self, name: str) -> list[tuple[bytes, str | None]]:
        """Other participants' writers on ROS 2 topic ``name``: (GUID, node name from their discovery info or
        None)."""
        from cyclonedds.core import DDSException

        dds_name = "rt" + name
        try:
            from cyclonedds.core import InstanceState

            for publication in self._publications.take(N=256):
                info = getattr(publication, "sample_info", None)
                if info is not None and info.instance_state != InstanceState.Alive:
                    self._known_writers.pop(publication.key.bytes, None)  # the writer is gone
                    continue
                self._known_writers[publication.key.bytes] = (publication.topic_name,
                                                              publication.participant_key.bytes)
        except DDSException:  # pragma: no cover - the participant is closing
            pass
        own = self.gid[:12]
        with self._lock:
            return sorted((guid, self._graph.get(guid)) for guid, (topic, participant) in self._known_writers.items()
                          if topic == dds_name and participant[:12] != own)

    # -- the thread that takes samples ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"ros2:{self.node_name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from cyclonedds.util import duration

        timeout = duration(milliseconds=50)
        next_check = 0.0
        while not self._stop.is_set():
            self._waitset.wait(timeout)
            if time.monotonic() >= next_check:
                next_check = time.monotonic() + 0.25
                self._greet_newcomers()
            for reader, condition, callback in self._readers:
                if self._stop.is_set():
                    return
                for sample in reader.take(N=64, condition=condition):
                    try:
                        callback(sample)
                    except Exception as err:  # one bad message must not end the node: counted, logged once per kind
                        self.errors += 1
                        kind = (id(reader), type(err).__name__)
                        if kind not in self._logged:
                            self._logged.add(kind)
                            log.exception("ros2: a callback failed (%s; further ones of this kind only counted)", err)

    def _greet_newcomers(self) -> None:
        from cyclonedds.core import DDSException

        try:
            joined = {p.key.bytes for p in self._participants.take(N=64)} - self._participants_seen - {self.gid}
        except DDSException:  # pragma: no cover - the participant is closing
            return
        if joined:
            self._participants_seen |= joined
            self.announce()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)


class TrajectoryPlayback:
    """A JointTrajectoryController's way with ``trajectory_msgs/JointTrajectory``: each new trajectory replaces the
    one followed; it starts at its header stamp (zero: when it is received) from where the arm was then, passes
    its points at their ``time_from_start`` (linear in between), and holds at the last point."""

    def __init__(self, joint_names: tuple[str, ...]) -> None:
        self.joint_names = tuple(joint_names)
        self._start: float | None = None
        self._times = np.zeros(0)
        self._points = np.zeros((0, len(joint_names)))

    @property
    def active(self) -> bool:
        return self._start is not None

    def take(self, trajectory, now: float, position: np.ndarray | None) -> bool:
        """Take ``trajectory`` (a :class:`msg.JointTrajectory`) at ``now`` (s) with the arm at ``position`` (rad);
        False when it is not for this arm's joints or malformed (the controller rejects it too)."""
        names = list(trajectory.joint_names)
        if not set(self.joint_names) <= set(names) or not trajectory.points:
            return False
        index = [names.index(n) for n in self.joint_names]
        times, points = [], []
        for point in trajectory.points:
            if len(point.positions) != len(names):
                return False
            times.append(point.time_from_start.to_sec())
            points.append([point.positions[i] for i in index])
        times, points = np.array(times), np.array(points, dtype=float)
        if np.any(np.diff(times) <= 0) or times[0] < 0 or not np.all(np.isfinite(points)):
            return False
        stamp = trajectory.header.stamp.to_sec()
        start = stamp if stamp > 0 else now
        if position is not None and times[0] > 0:  # from where the arm is, to the first point
            times, points = np.append(0.0, times), np.vstack([position, points])
        self._start, self._times, self._points = start, times, points
        return True

    def at(self, now: float) -> np.ndarray | None:
        """The commanded joint angles at ``now`` (rad, (nq,)), None before any trajectory."""
        if self._start is None:
            return None
        since = now - self._start
        times, points = self._times, self._points
        if since <= times[0]:
            return points[0].copy()
        if since >= times[-1]:
            return points[-1].copy()
        return np.array([np.interp(since, times, points[:, j]) for j in range(points.shape[1])])

    @property
    def end(self) -> np.ndarray | None:
        return None if self._start is None else self._points[-1].copy()


def joint_trajectory(names: tuple[str, ...], times: np.ndarray, points: np.ndarray) -> "msg.JointTrajectory":
    """A JointTrajectory that starts on receipt (stamp 0): ``points`` (rad, (k, nq)) at ``times`` (s from now)."""
    return msg.JointTrajectory(header=msg.Header(), joint_names=list(names), points=[
        msg.JointTrajectoryPoint(positions=[float(v) for v in point], time_from_start=msg.Duration.from_sec(float(t)))
        for t, point in zip(times, points)])


class Ros2Transport:
    """A ros2_control arm's topics over DDS for a :class:`MonitorNode` (see the module docstring)."""

    def __init__(self, node: MonitorNode, context: Ros2Context, *, joint_states: str = "/joint_states",
                 controller: str = "joint_trajectory_controller", record: Path | None = None,
                 base_frame: str | None = None) -> None:
        from .recorder import Ros2BagRecorder

        self.node = node
        self.context = context
        self.topic_joint_states = joint_states
        self.topic_command = trajectory_topic(controller)
        self.topic_gate = gate_topic(controller)
        self.base_frame = base_frame or node.robot.base_link or "base"
        self._recorder = Ros2BagRecorder(record, context.distro) if record is not None else None
        self._collision = context.writer(COLLISION, msg.Bool)
        self._level = context.writer(LEVEL, msg.UInt8)
        self._external = context.writer(EXTERNAL_TORQUE, msg.JointState)
        self._contact = context.writer(CONTACT, msg.WrenchStamped)
        self._marker = context.writer(MARKER, msg.Marker)
        self._diagnostics = context.writer(DIAGNOSTICS, msg.DiagnosticArray)
        self._payload_estimate = context.writer(PAYLOAD_ESTIMATE, msg.Inertia, qos="latched", depth=1)
        self._command = context.writer(self.topic_command, msg.JointTrajectory)
        self._own_writer = self._command.guid.bytes
        self._playback = TrajectoryPlayback(node.names)
        context.reader(joint_states, msg.JointState, self._on_joint_state, qos="sensor", depth=100)
        context.reader(self.topic_command, msg.JointTrajectory, self._on_command)
        if node.gate:
            context.reader(self.topic_gate, msg.JointTrajectory, self._on_gated)
        context.reader(RESET, msg.Empty, self._on_reset)
        context.reader(PAYLOAD, msg.Inertia, self._on_payload)

    # -- recording ---------------------------------------------------------------------------------------------
    def _record(self, topic: str, message, stamp: float | None = None) -> None:
        if self._recorder is not None:
            self._recorder.write(topic, msg.ros_type_name(type(message)), message.serialize(),
                                 time.time() if stamp is None else stamp)

    def close(self) -> None:
        if self._recorder is not None:
            self._recorder.close()

    # -- in ------------------------------------------------------------------------------------------------------
    def _on_joint_state(self, message) -> None:
        received = time.perf_counter()
        if self.node.stopping:
            return
        stamp = message.header.stamp.to_sec() or time.time()
        if self._playback.active:  # the trajectory's clock is this machine's (it was taken at its receipt)
            self.node.set_commanded(self._playback.at(time.time()))
        if self.node.on_joint_state(message.name, message.position, message.velocity, message.effort, stamp,
                                    received) or not self.node.stopping:
            self._record(self.topic_joint_states, message, stamp)  # the bag holds what the node counted

    def _on_command(self, message) -> None:
        """Another writer's trajectories on the controller's topic (the node's own reader ignores its own writer):
        the commanded angles, followed as the controller follows them."""
        self._record(self.topic_command, message)
        if not self.node.gate:
            self._playback.take(message, time.time(), self.node.last_position)

    def _on_gated(self, message) -> None:
        now = time.time()
        playback = TrajectoryPlayback(self.node.names)
        valid = playback.take(message, now, self.node.last_position)

        def forward() -> None:
            self._command.write(message)
            if valid:
                self._playback = playback

        forwarded = self.node.on_gated_command(None, forward)
        self._record(self.topic_gate, message)
        if forwarded:
            self._record(self.topic_command, message)

    def _on_reset(self, message) -> None:
        self.node.on_reset()
        self._record(RESET, message)

    def _on_payload(self, message) -> None:
        if self.node.on_payload(message.m, (message.com.x, message.com.y, message.com.z)):
            self._record(PAYLOAD, message)

    # -- out -----------------------------------------------------------------------------------------------------
    def now(self) -> float:
        return time.time()

    def shutdown_requested(self) -> bool:
        return False

    def publish_decision(self, stamp: float, collision: bool, level: int) -> None:
        collision_message, level_message = msg.Bool(data=collision), msg.UInt8(data=level)
        self._collision.write(collision_message)
        self._level.write(level_message)
        self._record(COLLISION, collision_message, stamp)
        self._record(LEVEL, level_message, stamp)

    def publish_external_torque(self, stamp: float, external_torque, names) -> None:
        message = msg.JointState(header=msg.Header(stamp=msg.Time.from_sec(stamp)), name=list(names),
                                 effort=[] if external_torque is None else [float(v) for v in external_torque])
        self._external.write(message)
        self._record(EXTERNAL_TORQUE, message, stamp)

    def publish_command(self, command, stamp: float | None, *, reaction: bool = True) -> None:
        """The reaction as the JointTrajectoryController takes it: halt, one point at the hold position; retract,
        the rest of the travelled path in reverse (``command.ahead``)."""
        if command.mode != "position":
            raise InputError("reaction: a JointTrajectoryController takes positions: use halt or retract")
        if command.ahead is not None:
            times, points = command.ahead
            times = np.append(HALT_TIME_FROM_START_S, times + HALT_TIME_FROM_START_S)
            points = np.vstack([command.values, points])
        else:
            times, points = np.array([HALT_TIME_FROM_START_S]), command.values[None, :]
        trajectory = joint_trajectory(self.node.names, times, points)
        self._command.write(trajectory)
        self._record(self.topic_command, trajectory, stamp)

    def publish_contact(self, decision, stamp: float) -> None:
        from .ros1 import contact_arrow

        header = msg.Header(stamp=msg.Time.from_sec(stamp), frame_id=decision.link)
        force = msg.Vector3(*(float(v) for v in decision.force))
        wrench = msg.WrenchStamped(header=header, wrench=msg.Wrench(force=force))
        self._contact.write(wrench)
        self._record(CONTACT, wrench, stamp)
        tail, point = contact_arrow(decision)
        marker = msg.Marker(header=msg.Header(stamp=header.stamp, frame_id=self.base_frame), ns="torquewatch",
                            id=0, type=msg.Marker.ARROW, action=msg.Marker.ADD,
                            points=[msg.Point(*(float(v) for v in tail)), msg.Point(*(float(v) for v in point))],
                            scale=msg.Vector3(0.01, 0.02, 0.03), color=msg.ColorRGBA(1.0, 0.0, 0.0, 1.0))
        self._marker.write(marker)
        self._record(MARKER, marker, stamp)

    def publish_diagnostic(self, text: str, level: int) -> None:
        now = time.time()
        array = msg.DiagnosticArray(header=msg.Header(stamp=msg.Time.from_sec(now)), status=[
            msg.DiagnosticStatus(level=level, name="torquewatch: monitor", message=text,
                                 hardware_id=self.node.robot.name)])
        self._diagnostics.write(array)
        self._record(DIAGNOSTICS, array, now)

    def publish_payload_estimate(self, payload, stamp: float) -> None:
        message = msg.Inertia(m=float(payload.mass_kg), com=msg.Vector3(*(float(v) for v in payload.com)))
        self._payload_estimate.write(message)
        self._record(PAYLOAD_ESTIMATE, message, stamp)

    def super_stop(self) -> str | None:
        return None

    def other_commanders(self) -> list[str]:
        """Other writers of the controller's topic, by node name (from their ros_discovery_info; a writer whose
        node has not announced itself within 2 s is named by its GUID)."""
        deadline = time.monotonic() + 2.0
        while True:
            writers = [(guid, name) for guid, name in self.context.writers_of(self.topic_command)
                       if guid != self._own_writer]
            if all(name is not None for _, name in writers) or time.monotonic() >= deadline:
                return sorted({name or f"writer {guid.hex()}" for guid, name in writers})
            time.sleep(0.1)


def run_ros2_node(robot, detector, *, joint_states: str = "/joint_states",
                  controller: str = "joint_trajectory_controller", domain_id: int | None = None,
                  distro: str = "jazzy", record: Path | None = None, node_name: str = "torquewatch",
                  **options) -> tuple[dict, MonitorNode]:
    """Start ``torquewatch ros2``, spin until it stops; returns (summary, node)."""
    from .node import install_stop_signals

    if options.get("reaction") is not None and options["reaction"].kind == "comply":
        raise InputError("reaction: comply needs a torque interface; on ROS 2 use halt or retract")
    context = Ros2Context(node_name, domain_id=domain_id_from_env(domain_id), distro=distro)
    node = MonitorNode(robot, detector, record=record, resend_period_s=RESEND_PERIOD_S, **options)
    transport = Ros2Transport(node, context, joint_states=joint_states, controller=controller, record=record)
    node.attach(transport)
    install_stop_signals(node.request_stop)
    context.start()
    try:
        node.spin()
    finally:
        context.close()
        transport.close()
    summary = node.summary()
    summary["callback_errors"] = context.errors
    if summary["skipped_messages"]:
        log.warning("skipped %d joint-state messages without the arm's joints (%s)",
                    summary["skipped_messages"], ", ".join(sorted(node.missing_seen)) or "length mismatch")
    return summary, node
