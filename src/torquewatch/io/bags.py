"""ROS 1 bags with Baxter's topics (via ``rosbags``; no ROS installation needed).

- ``/robot/joint_states`` (``sensor_msgs/JointState``): every joint of the robot, not in kinematic order;
  ``effort`` is the measured torque (N·m). Matched to the robot by name.
- ``/robot/limb/left/joint_command`` (``baxter_core_msgs/JointCommand``, ``mode`` 1 = position): the
  commanded angles; each sample takes the latest command at or before its time.

Message definitions for ``baxter_core_msgs`` ship in ``torquewatch/data/msgs`` (BSD-3, Rethink Robotics).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from ..samples import InputError, SampleLog

__all__ = ["JOINT_STATES", "JOINT_COMMAND", "BAXTER_JOINT_ORDER", "command_topic", "typestore", "write_bag",
           "read_bag"]

JOINT_STATES = "/robot/joint_states"
JOINT_COMMAND = "/robot/limb/left/joint_command"
POSITION_MODE = 1
# the order in which Baxter publishes /robot/joint_states (both arms, head, torso)
BAXTER_JOINT_ORDER = ("head_nod", "head_pan", "left_e0", "left_e1", "left_s0", "left_s1", "left_w0", "left_w1",
                      "left_w2", "right_e0", "right_e1", "right_s0", "right_s1", "right_w0", "right_w1", "right_w2",
                      "torso_t0")


def command_topic(joint_names: tuple[str, ...]) -> str:
    """Baxter's joint-command topic of the arm whose joints are ``joint_names`` (``right_*``: the right limb);
    other robots use the left limb's topic name."""
    arms = {name.split("_", 1)[0] for name in joint_names}
    return "/robot/limb/right/joint_command" if arms == {"right"} else JOINT_COMMAND


def typestore():
    """ROS 1 Noetic message types plus ``baxter_core_msgs/JointCommand`` and ``SEAJointState``."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    for name in ("JointCommand", "SEAJointState"):
        text = (resources.files("torquewatch") / "data" / "msgs" / f"{name}.msg").read_text()
        types.update(get_types_from_msg(text, f"baxter_core_msgs/msg/{name}"))
    store.register(types)
    return store


def _stamp(store, t: float):
    sec = int(np.floor(t))
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def write_bag(path: str | Path, log: SampleLog, *, joint_names: tuple[str, ...], t0: float = 1_700_000_000.0,
              all_joints: tuple[str, ...] | None = None) -> Path:
    """Write ``log`` as Baxter would publish it: ``/robot/joint_states`` with ``all_joints`` (default: Baxter's
    17 joints for a Baxter arm, else the arm's joints sorted by name; joints not in the log read 0) and the
    commands on ``/robot/limb/left/joint_command``. Header stamps are ``t0 + t`` (s)."""
    from rosbags.rosbag1 import Writer

    path = Path(path)
    if path.exists():
        path.unlink()
    if all_joints is None:
        all_joints = BAXTER_JOINT_ORDER if set(joint_names) <= set(BAXTER_JOINT_ORDER) else tuple(sorted(joint_names))
    index = {name: all_joints.index(name) for name in joint_names}
    store = typestore()
    JointState = store.types["sensor_msgs/msg/JointState"]
    Header = store.types["std_msgs/msg/Header"]
    JointCommand = store.types["baxter_core_msgs/msg/JointCommand"]
    n_all = len(all_joints)
    try:
        with Writer(path) as writer:
            states = writer.add_connection(JOINT_STATES, JointState.__msgtype__, typestore=store)
            commands = writer.add_connection(command_topic(joint_names), JointCommand.__msgtype__, typestore=store) \
                if log.q_cmd is not None else None
            for i in range(len(log)):
                stamp_s = t0 + float(log.t[i])
                position, velocity, effort = np.zeros(n_all), np.zeros(n_all), np.zeros(n_all)
                for j, name in enumerate(joint_names):
                    position[index[name]] = log.q[i, j]
                    effort[index[name]] = log.tau[i, j]
                    if log.qd is not None:
                        velocity[index[name]] = log.qd[i, j]
                message = JointState(header=Header(seq=i, stamp=_stamp(store, stamp_s), frame_id=""),
                                     name=list(all_joints), position=position,
                                     velocity=velocity if log.qd is not None else np.zeros(0), effort=effort)
                nanoseconds = int(round(stamp_s * 1e9))
                writer.write(states, nanoseconds, store.serialize_ros1(message, JointState.__msgtype__))
                if commands is not None:
                    command = JointCommand(mode=POSITION_MODE, command=np.asarray(log.q_cmd[i], dtype=float),
                                           names=list(joint_names))
                    writer.write(commands, nanoseconds, store.serialize_ros1(command, JointCommand.__msgtype__))
    except OSError as err:
        raise InputError(f"bag: cannot write {str(path)!r}: {err}") from err
    return path


def read_bag(path: str | Path, joint_names: tuple[str, ...], *, states_topic: str = JOINT_STATES,
             command_topic: str | None = JOINT_COMMAND) -> SampleLog:
    """The samples of ``joint_names`` in a ROS 1 bag: t = header stamp (or the bag time when the header has
    none), q, qd (None when the messages carry no velocity), tau = effort, q_cmd from the command topic.

    Raises
    ------
    InputError
        Unreadable file, no such topic (the message lists the bag's topics), joints missing from the
        messages, or messages of inconsistent length.
    """
    from rosbags.rosbag1 import Reader, ReaderError

    path = Path(path)
    if not path.is_file():
        raise InputError(f"bag: no such file {str(path)!r}")
    store = typestore()
    rows_t, rows_q, rows_qd, rows_tau, commands = [], [], [], [], []
    try:
        with Reader(path) as reader:
            topics = {c.topic for c in reader.connections}
            if states_topic not in topics:
                raise InputError(f"bag: {str(path)!r} has no topic {states_topic} (topics: {', '.join(sorted(topics))})")
            wanted = [c for c in reader.connections if c.topic == states_topic or c.topic == command_topic]
            for connection, timestamp, raw in reader.messages(connections=wanted):
                message = store.deserialize_ros1(raw, connection.msgtype)
                if connection.topic == states_topic:
                    stamp = message.header.stamp.sec + 1e-9 * message.header.stamp.nanosec
                    t = stamp if stamp > 0 else timestamp * 1e-9
                    names = list(message.name)
                    missing = [name for name in joint_names if name not in names]
                    if missing:
                        raise InputError(f"joint_names: {states_topic} lacks {', '.join(missing)} "
                                         f"(it has {', '.join(names)})")
                    order = [names.index(name) for name in joint_names]
                    for field in ("position", "effort"):
                        if len(getattr(message, field)) != len(names):
                            raise InputError(f"{field}: {len(getattr(message, field))} values for {len(names)} "
                                             f"names in {states_topic} at t = {t:.3f} s")
                    rows_t.append(t)
                    rows_q.append(np.asarray(message.position)[order])
                    rows_tau.append(np.asarray(message.effort)[order])
                    velocity = np.asarray(message.velocity)
                    rows_qd.append(velocity[order] if len(velocity) == len(names) else None)
                elif message.mode == POSITION_MODE and set(joint_names) <= set(message.names):
                    names = list(message.names)
                    t = timestamp * 1e-9
                    commands.append((t, np.asarray(message.command)[[names.index(n) for n in joint_names]]))
    except ReaderError as err:
        raise InputError(f"bag: {str(path)!r} is not a readable ROS 1 bag ({err})") from err
    if not rows_t:
        raise InputError(f"bag: {str(path)!r} has no message on {states_topic}")
    qd = None if any(v is None for v in rows_qd) else np.array(rows_qd)
    q_cmd = None
    if commands:
        command_t = np.array([c[0] for c in commands])
        values = np.array([c[1] for c in commands])
        receive_t = np.array(rows_t)
        latest = np.searchsorted(command_t, receive_t + 1e-6, side="right") - 1
        q_cmd = np.where((latest >= 0)[:, None], values[np.maximum(latest, 0)], np.array(rows_q))
    return SampleLog(t=np.array(rows_t), q=np.array(rows_q), qd=qd, tau=np.array(rows_tau), q_cmd=q_cmd,
                     joint_names=tuple(joint_names))
