"""ROS bags with Baxter's topics (via ``rosbags``; no ROS installation needed): ROS 1 bags are written and
read, ROS 2 bags (folders with ``metadata.yaml``, MCAP or sqlite3 storage) read.

- ``/robot/joint_states`` (``sensor_msgs/JointState``): every joint of the robot, not in kinematic order;
  ``effort`` is the measured torque (N·m). Matched to the robot by name.
- ``/robot/limb/left/joint_command`` (``baxter_core_msgs/JointCommand``, ``mode`` 1 = position): the
  commanded angles; each sample takes the latest command at or before its time.
- ``/torquewatch/payload`` (``geometry_msgs/Inertia``: ``m`` kg, NaN for unknown; ``com`` m in the last link's
  frame, NaN for the tool point): what the user's program said of the load in the hand (``SampleLog.announcements``),
  so that a recording replays as it ran live. A task's state topic (``std_msgs/UInt8``, e.g. ``/task_state``) can
  stand in for it: ``payload_states`` maps its values to announcements.

Message definitions for ``baxter_core_msgs`` ship in ``torquewatch/data/msgs`` (BSD-3, Rethink Robotics).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np

from ..samples import InputError, PayloadAnnouncement, SampleLog, UnreadableFileError

__all__ = ["JOINT_STATES", "JOINT_COMMAND", "PAYLOAD_TOPIC", "BAXTER_JOINT_ORDER", "command_topic", "typestore",
           "write_bag", "read_bag", "parse_payload_states"]

JOINT_STATES = "/robot/joint_states"
JOINT_COMMAND = "/robot/limb/left/joint_command"
PAYLOAD_TOPIC = "/torquewatch/payload"
INERTIA_TYPE = "geometry_msgs/msg/Inertia"
POSITION_MODE = 1
CHUNK_BYTES = 256 * 1024  # bags are written in chunks of this size (a cut-off recording keeps all but the last)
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
              all_joints: tuple[str, ...] | None = None, chunk_bytes: int | None = None,
              compression: str | None = None) -> Path:
    """Write ``log`` as Baxter would publish it: ``/robot/joint_states`` with ``all_joints`` (default: Baxter's
    17 joints for a Baxter arm, else the arm's joints sorted by name; joints not in the log read 0), the
    commands on ``/robot/limb/left/joint_command`` and the log's announcements of the load on ``/torquewatch/payload``.
    Header stamps are ``t0 + t`` (s). ``chunk_bytes`` (default
    :data:`CHUNK_BYTES`) and ``compression`` (None, ``"bz2"`` or ``"lz4"``) shape its chunks."""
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
    if compression not in (None, "bz2", "lz4"):
        raise InputError(f"compression: expected none, bz2 or lz4, got {compression!r}")
    writer = Writer(path)
    if compression is not None:
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    writer.chunk_threshold = CHUNK_BYTES if chunk_bytes is None else int(chunk_bytes)
    try:
        with writer:
            states = writer.add_connection(JOINT_STATES, JointState.__msgtype__, typestore=store)
            commands = writer.add_connection(command_topic(joint_names), JointCommand.__msgtype__, typestore=store) \
                if log.q_cmd is not None else None
            Inertia = store.types[INERTIA_TYPE]
            payloads = writer.add_connection(PAYLOAD_TOPIC, INERTIA_TYPE, typestore=store) if log.announcements else None
            pending = list(log.announcements)
            for i in range(len(log)):
                stamp_s = t0 + float(log.t[i])
                while pending and pending[0].t <= float(log.t[i]):
                    a = pending.pop(0)
                    com = store.types["geometry_msgs/msg/Vector3"](*(a.com if a.com is not None else (np.nan,) * 3))
                    message = Inertia(m=float(a.mass_kg), com=com, ixx=0.0, ixy=0.0, ixz=0.0, iyy=0.0, iyz=0.0, izz=0.0)
                    writer.write(payloads, int(round((t0 + a.t) * 1e9)), store.serialize_ros1(message, INERTIA_TYPE))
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


class _Message:
    """One message as the readers below yield it: topic, message type, receive time (ns), raw bytes, and the
    publisher's caller id where the bag keeps it (ROS 1)."""

    __slots__ = ("topic", "msgtype", "timestamp", "raw", "callerid")

    def __init__(self, topic, msgtype, timestamp, raw, callerid=None):
        self.topic, self.msgtype, self.timestamp, self.raw = topic, msgtype, timestamp, raw
        self.callerid = callerid


#: The caller id under which ``torquewatch ros --record`` writes the node's own reaction commands (halts, retracts,
#: zero-g): they are not the arm's commanded motion, and replay does not take them as q_cmd (as the live node).
REACTION_CALLERID = "/torquewatch/reaction"


def _plain(err: BaseException) -> str:
    """An error in words on one line: no Python reprs of tuples (rosbags wraps its causes in them)."""
    import re

    text = " ".join(str(err).split()) or type(err).__name__
    previous = None
    while previous != text:
        previous = text
        text = re.sub(r"\(\s*['\"]([^'\"]*)['\"],?\s*\)", r"\1", text)
    return text.rstrip(".")


def _scan_ros1_chunks(path: Path, store) -> tuple[list[tuple[str, str]], list[_Message], str]:
    """The messages of a ROS 1 bag whose index is missing or damaged (a recording cut off, a copy cut short):
    its connections and every complete message record, also those of a chunk cut in the middle (uncompressed,
    or bz2/lz4 as far as it decompresses), and where the scan stopped."""
    import bz2
    import struct

    data = path.read_bytes()
    magic = b"#ROSBAG V2.0\n"
    if not data.startswith(magic):
        raise UnreadableFileError(f"bag: {str(path)!r} is not a ROS 1 bag (no #ROSBAG V2.0 header)")

    def header_fields(buffer: bytes, start: int, end: int) -> dict[str, bytes]:
        fields, cursor = {}, start
        while cursor + 4 <= end:
            (field_len,) = struct.unpack_from("<I", buffer, cursor)
            name, _, value = buffer[cursor + 4:cursor + 4 + field_len].partition(b"=")
            fields[name.decode(errors="replace")] = value
            cursor += 4 + field_len
        return fields

    def records(buffer: bytes, offset: int, *, partial: bool = False):
        """(fields, payload, end, whole) of each record; with ``partial`` also a last record whose header is whole
        but whose data is cut (``whole`` False, the data as far as it goes)."""
        while offset + 4 <= len(buffer):
            (header_len,) = struct.unpack_from("<I", buffer, offset)
            header_end = offset + 4 + header_len
            if header_end + 4 > len(buffer):
                return
            (data_len,) = struct.unpack_from("<I", buffer, header_end)
            data_end = header_end + 4 + data_len
            fields = header_fields(buffer, offset + 4, header_end)
            if data_end > len(buffer):
                if partial:
                    yield fields, buffer[header_end + 4:], len(buffer), False
                return
            yield fields, buffer[header_end + 4:data_end], data_end, True
            offset = data_end

    connections: dict[int, tuple[str, str, str | None]] = {}
    messages: list[_Message] = []
    chunks, end, cut = 0, len(magic), None

    def take(fields, payload):
        op = fields.get("op", b"\0")[0]
        if op == 0x07:  # connection: its own header carries type, definition and the publisher's caller id
            conn = struct.unpack("<I", fields["conn"])[0]
            inner = header_fields(payload, 0, len(payload))
            msgtype = inner["type"].decode()
            package, name = msgtype.split("/")
            callerid = inner["callerid"].decode() if "callerid" in inner else None
            connections[conn] = (fields["topic"].decode(), f"{package}/msg/{name}", callerid)
        elif op == 0x02:  # message data
            conn = struct.unpack("<I", fields["conn"])[0]
            sec, nsec = struct.unpack("<II", fields["time"])
            if conn in connections:
                topic, msgtype, callerid = connections[conn]
                messages.append(_Message(topic, msgtype, sec * 1_000_000_000 + nsec, bytes(payload), callerid))

    def decompress(compression: str, payload: bytes, whole: bool) -> bytes:
        if compression == "bz2":
            return bz2.decompress(payload) if whole else bz2.BZ2Decompressor().decompress(payload)
        if compression == "lz4":
            import lz4.frame

            if whole:
                return lz4.frame.decompress(payload)
            try:
                return lz4.frame.LZ4FrameDecompressor().decompress(payload)
            except RuntimeError:
                return b""
        return payload

    for fields, payload, record_end, whole in records(data, len(magic), partial=True):
        op = fields.get("op", b"\0")[0]
        if op == 0x05:  # chunk
            compression = fields.get("compression", b"none").decode()
            try:
                payload = decompress(compression, payload, whole)
            except (OSError, ValueError, EOFError):
                payload = b""
            before = len(messages)
            for inner_fields, inner_payload, _, _ in records(payload, 0):
                take(inner_fields, inner_payload)
            if whole:
                chunks += 1
            else:
                cut = f"inside chunk {chunks + 1} ({compression}), {len(messages) - before} of its messages whole"
        elif whole:
            take(fields, payload)
        end = record_end
        if not whole:
            break
    stopped = (f"{len(messages)} message(s): {chunks} whole chunk(s)" + (f", then {cut}" if cut else "")
               + f"; the file ends at byte {len(data)}")
    return [(topic, msgtype) for topic, msgtype, _ in connections.values()], messages, stopped


def _messages(path: Path, store):
    """(connections [(topic, msgtype)], message iterator factory, note) for a ROS 1 bag file or a ROS 2 bag
    folder; a ROS 1 bag without its index (cut off) is scanned chunk by chunk, with a note of where it stops."""
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except Exception as err:  # rosbags raises several types (AnyReaderError, ReaderError, …) for a damaged file
        if path.is_file():
            connections, messages, stopped = _scan_ros1_chunks(path, store)
            if not messages:
                raise UnreadableFileError(f"bag: {str(path)!r} is not a readable bag ({_plain(err)})") from err
            return connections, (lambda wanted: (m for m in messages if m.topic in wanted)), \
                lambda raw, msgtype: store.deserialize_ros1(raw, msgtype), \
                f"bag: {str(path)!r} is truncated or its index damaged ({_plain(err)}): read {stopped}"
        raise UnreadableFileError(f"bag: {str(path)!r} is not a readable bag ({_plain(err)})") from err

    connections = [(c.topic, c.msgtype) for c in reader.connections]

    def iterate(wanted):
        try:
            chosen = [c for c in reader.connections if c.topic in wanted]
            for connection, timestamp, raw in reader.messages(connections=chosen):
                yield _Message(connection.topic, connection.msgtype, timestamp, raw,
                               getattr(connection.ext, "callerid", None))
        finally:
            reader.close()

    return connections, iterate, reader.deserialize, None


JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"


def parse_payload_states(text: str) -> dict[int, float]:
    """``"5=unknown,4=0"`` → {5: NaN, 4: 0.0}: a task state's value and the load announced when it begins (kg;
    ``unknown``: a load of unknown mass, to estimate)."""
    mapping = {}
    for item in filter(None, (part.strip() for part in str(text).split(","))):
        key, sep, value = item.partition("=")
        try:
            state = int(key)
            mass = float("nan") if value.strip().lower() in ("unknown", "nan", "?") else float(value)
        except ValueError:
            raise InputError(f"payload-states: expected STATE=KG or STATE=unknown, comma-separated, got {item!r}") from None
        if not sep or not (np.isnan(mass) or mass >= 0):
            raise InputError(f"payload-states: expected STATE=KG (kg >= 0) or STATE=unknown, got {item!r}")
        mapping[state] = mass
    if not mapping:
        raise InputError("payload-states: empty")
    return mapping


def read_bag(path: str | Path, joint_names: tuple[str, ...], *, states_topic: str | None = None,
             command_topic: str | None = JOINT_COMMAND, payload_topic: str | None = PAYLOAD_TOPIC,
             task_topic: str | None = None, payload_states: dict[int, float] | None = None) -> SampleLog:
    """The samples of ``joint_names`` in a ROS 1 bag (file) or a ROS 2 bag (folder with ``metadata.yaml``,
    MCAP or sqlite3 storage).

    - The states topic is ``states_topic`` or, by default, the first ``sensor_msgs/JointState`` topic whose
      messages carry all of ``joint_names`` (``/robot/joint_states`` first).
    - t = the header stamp (the bag's receive time only when a header's stamp is empty); q, tau = effort;
      qd = the measured velocity, estimated from q (central differences on the stamps) for the samples whose
      message has none (None when no message has any).
    - A message without all of ``joint_names`` is skipped and counted (a warning at the end).
    - q_cmd from ``command_topic`` (position mode; not the monitor's own reactions, recorded under
      :data:`REACTION_CALLERID`): each sample takes the latest command at or before its time; before the first
      command it is unknown (NaN in the log, ``None`` in its samples), never q.
    - Announcements of the load in the hand from ``payload_topic`` (``geometry_msgs/Inertia``; at their receive
      time), or, with ``task_topic`` and ``payload_states``, from the task's state messages (``std_msgs/UInt8``):
      a state in ``payload_states`` announces its load (kg, NaN: unknown) when it begins.
    - A ROS 1 bag cut off before its index was written (or with its index damaged) replays every whole message
      record before the cut, also those of a chunk cut in the middle (as far as it decompresses), with a warning
      saying where it stopped.

    Raises
    ------
    InputError
        No such file, no such topic (the message lists the bag's topics), or no message carrying all the
        joints (the message names those missing). :class:`UnreadableFileError` for a file that is no bag.
    """
    import logging

    logger = logging.getLogger(__name__)
    path = Path(path)
    if not path.exists():
        raise InputError(f"bag: no such file {str(path)!r}")
    store = typestore()
    connections, iterate, deserialize, note = _messages(path, store)
    topics = sorted({topic for topic, _ in connections})
    state_topics = [topic for topic, msgtype in connections if msgtype == JOINT_STATE_TYPE]
    if states_topic is not None:
        if states_topic not in topics:
            raise InputError(f"topic: {str(path)!r} has no topic {states_topic} (topics: {', '.join(topics)})")
        candidates = [states_topic]
    else:
        if not state_topics:
            raise InputError(f"bag: {str(path)!r} has no sensor_msgs/JointState topic (topics: {', '.join(topics)})")
        candidates = sorted(dict.fromkeys(state_topics), key=lambda t: (t != JOINT_STATES, state_topics.index(t)))
    rows: dict[str, list] = {topic: [] for topic in candidates}
    skipped = {topic: 0 for topic in candidates}
    missing_seen: dict[str, set[str]] = {topic: set() for topic in candidates}
    commands = []
    announcements: list[PayloadAnnouncement] = []
    if task_topic is not None:
        if task_topic not in topics:
            raise InputError(f"task-topic: {str(path)!r} has no topic {task_topic} (topics: {', '.join(topics)})")
        if not payload_states:
            raise InputError("payload-states: needed with a task topic (e.g. 5=unknown,4=0)")
        payload_topic = None
    payload_topics = {topic for topic, msgtype in connections if topic == payload_topic and msgtype == INERTIA_TYPE}
    wanted = set(candidates) | ({command_topic} if command_topic else set()) | payload_topics | \
        ({task_topic} if task_topic else set())
    state_prev = None
    for message in iterate(wanted):
        decoded = deserialize(message.raw, message.msgtype)
        if message.topic in payload_topics:
            com = (decoded.com.x, decoded.com.y, decoded.com.z)
            announcements.append(PayloadAnnouncement(message.timestamp * 1e-9, float(decoded.m),
                                                     None if not np.all(np.isfinite(com)) else com))
            continue
        if message.topic == task_topic:
            state = int(decoded.data)
            if state != state_prev and state in payload_states:
                announcements.append(PayloadAnnouncement(message.timestamp * 1e-9, payload_states[state]))
            state_prev = state
            continue
        if message.topic in rows:
            names = list(decoded.name)
            missing = [name for name in joint_names if name not in names]
            if missing or len(decoded.position) != len(names) or len(decoded.effort) != len(names):
                skipped[message.topic] += 1
                missing_seen[message.topic].update(missing)
                continue
            stamp = decoded.header.stamp.sec + 1e-9 * decoded.header.stamp.nanosec
            order = [names.index(name) for name in joint_names]
            velocity = np.asarray(decoded.velocity)
            rows[message.topic].append((stamp if stamp > 0 else message.timestamp * 1e-9,
                                        np.asarray(decoded.position)[order], np.asarray(decoded.effort)[order],
                                        velocity[order] if len(velocity) == len(names) else None))
        elif getattr(decoded, "mode", None) == POSITION_MODE and set(joint_names) <= set(decoded.names) \
                and message.callerid != REACTION_CALLERID:
            names = list(decoded.names)
            commands.append((message.timestamp * 1e-9, np.asarray(decoded.command)[[names.index(n) for n in joint_names]]))
    topic = next((t for t in candidates if rows[t]), None)
    if topic is None:
        missing = sorted(set().union(*missing_seen.values()))
        raise InputError(f"joint_names: no message on {', '.join(candidates)} in {str(path)!r} carries all of the "
                         f"robot's joints" + (f" (missing {', '.join(missing)})" if missing else " (no message)"))
    if note:
        logger.warning(note)
    if skipped[topic]:
        logger.warning("bag: skipped %d message(s) on %s without all of the robot's joints (missing %s)",
                       skipped[topic], topic, ", ".join(sorted(missing_seen[topic])) or "values")
    picked = sorted(rows[topic], key=lambda r: r[0])
    t = np.array([r[0] for r in picked])
    q = np.array([r[1] for r in picked])
    tau = np.array([r[2] for r in picked])
    have_velocity = np.array([r[3] is not None for r in picked])
    qd = None
    if have_velocity.any():
        qd = np.array([r[3] if r[3] is not None else np.full(len(joint_names), np.nan) for r in picked])
        if not have_velocity.all():  # estimated for those samples only
            estimate = np.gradient(q, t, axis=0) if len(t) > 1 else np.zeros_like(q)
            qd[~have_velocity] = estimate[~have_velocity]
    q_cmd = None
    if commands:
        commands.sort(key=lambda c: c[0])
        command_t = np.array([c[0] for c in commands])
        values = np.array([c[1] for c in commands])
        latest = np.searchsorted(command_t, t + 1e-6, side="right") - 1
        q_cmd = np.where((latest >= 0)[:, None], values[np.maximum(latest, 0)], np.nan)
    announcements.sort(key=lambda a: a.t)
    return SampleLog(t=t, q=q, qd=qd, tau=tau, q_cmd=q_cmd, joint_names=tuple(joint_names),
                     announcements=tuple(announcements))
