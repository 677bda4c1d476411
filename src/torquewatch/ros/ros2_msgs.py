"""The ROS 2 message types the live nodes use, written out as rmw_cyclonedds puts them on the wire: IDL structs
named ``<pkg>::msg::dds_::<Name>_``, final, XCDR1 (cyclonedds' Python IDL layer). Their CDR bytes are tested equal
to ``rosbags``' serialization of the same messages (an independent definition of the types) and exchanged with
Atostek's ``ros2-client`` (a third) in the tests.

Field order and types follow the ``.msg`` files of ROS 2 Humble and Jazzy (identical for these types)."""



from dataclasses import dataclass, field

import cyclonedds.idl.types as t
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.annotations import final

__all__ = ["Time", "Duration", "Header", "JointState", "Bool", "UInt8", "Empty", "Vector3", "Point",
           "Quaternion", "Pose", "Wrench", "WrenchStamped", "Inertia", "ColorRGBA", "CompressedImage",
           "UVCoordinate", "MeshFile", "Marker", "KeyValue", "DiagnosticStatus", "DiagnosticArray",
           "JointTrajectoryPoint", "JointTrajectory", "Gid", "NodeEntitiesInfo", "ParticipantEntitiesInfo",
           "ROS_TYPE_NAMES", "ros_type_name"]


def _dds(ros_name: str) -> str:
    package, kind, name = ros_name.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def _from_sec(cls, seconds: float):
    """``sec`` + ``nanosec`` of ``seconds`` (s, float)."""
    sec = int(seconds // 1)
    return cls(sec=sec, nanosec=min(int(round((seconds - sec) * 1e9)), 999_999_999))


def _to_sec(self) -> float:
    return self.sec + 1e-9 * self.nanosec


@final
@dataclass
class Time(IdlStruct, typename=_dds("builtin_interfaces/msg/Time")):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0
    from_sec = classmethod(_from_sec)
    to_sec = _to_sec


@final
@dataclass
class Duration(IdlStruct, typename=_dds("builtin_interfaces/msg/Duration")):
    sec: t.int32 = 0
    nanosec: t.uint32 = 0
    from_sec = classmethod(_from_sec)
    to_sec = _to_sec


@final
@dataclass
class Header(IdlStruct, typename=_dds("std_msgs/msg/Header")):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@final
@dataclass
class JointState(IdlStruct, typename=_dds("sensor_msgs/msg/JointState")):
    header: Header = field(default_factory=Header)
    name: t.sequence[str] = field(default_factory=list)
    position: t.sequence[t.float64] = field(default_factory=list)
    velocity: t.sequence[t.float64] = field(default_factory=list)
    effort: t.sequence[t.float64] = field(default_factory=list)


@final
@dataclass
class Bool(IdlStruct, typename=_dds("std_msgs/msg/Bool")):
    data: bool = False


@final
@dataclass
class UInt8(IdlStruct, typename=_dds("std_msgs/msg/UInt8")):
    data: t.uint8 = 0


@final
@dataclass
class Empty(IdlStruct, typename=_dds("std_msgs/msg/Empty")):
    structure_needs_at_least_one_member: t.uint8 = 0


@final
@dataclass
class Vector3(IdlStruct, typename=_dds("geometry_msgs/msg/Vector3")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@final
@dataclass
class Point(IdlStruct, typename=_dds("geometry_msgs/msg/Point")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0


@final
@dataclass
class Quaternion(IdlStruct, typename=_dds("geometry_msgs/msg/Quaternion")):
    x: t.float64 = 0.0
    y: t.float64 = 0.0
    z: t.float64 = 0.0
    w: t.float64 = 1.0


@final
@dataclass
class Pose(IdlStruct, typename=_dds("geometry_msgs/msg/Pose")):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@final
@dataclass
class Wrench(IdlStruct, typename=_dds("geometry_msgs/msg/Wrench")):
    force: Vector3 = field(default_factory=Vector3)
    torque: Vector3 = field(default_factory=Vector3)


@final
@dataclass
class WrenchStamped(IdlStruct, typename=_dds("geometry_msgs/msg/WrenchStamped")):
    header: Header = field(default_factory=Header)
    wrench: Wrench = field(default_factory=Wrench)


@final
@dataclass
class Inertia(IdlStruct, typename=_dds("geometry_msgs/msg/Inertia")):
    m: t.float64 = 0.0
    com: Vector3 = field(default_factory=Vector3)
    ixx: t.float64 = 0.0
    ixy: t.float64 = 0.0
    ixz: t.float64 = 0.0
    iyy: t.float64 = 0.0
    iyz: t.float64 = 0.0
    izz: t.float64 = 0.0


@final
@dataclass
class ColorRGBA(IdlStruct, typename=_dds("std_msgs/msg/ColorRGBA")):
    r: t.float32 = 0.0
    g: t.float32 = 0.0
    b: t.float32 = 0.0
    a: t.float32 = 0.0


@final
@dataclass
class CompressedImage(IdlStruct, typename=_dds("sensor_msgs/msg/CompressedImage")):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: t.sequence[t.uint8] = field(default_factory=list)


@final
@dataclass
class UVCoordinate(IdlStruct, typename=_dds("visualization_msgs/msg/UVCoordinate")):
    u: t.float32 = 0.0
    v: t.float32 = 0.0


@final
@dataclass
class MeshFile(IdlStruct, typename=_dds("visualization_msgs/msg/MeshFile")):
    filename: str = ""
    data: t.sequence[t.uint8] = field(default_factory=list)


@final
@dataclass
class Marker(IdlStruct, typename=_dds("visualization_msgs/msg/Marker")):
    ARROW = 0
    ADD = 0
    header: Header = field(default_factory=Header)
    ns: str = ""
    id: t.int32 = 0
    type: t.int32 = 0
    action: t.int32 = 0
    pose: Pose = field(default_factory=Pose)
    scale: Vector3 = field(default_factory=Vector3)
    color: ColorRGBA = field(default_factory=ColorRGBA)
    lifetime: Duration = field(default_factory=Duration)
    frame_locked: bool = False
    points: t.sequence[Point] = field(default_factory=list)
    colors: t.sequence[ColorRGBA] = field(default_factory=list)
    texture_resource: str = ""
    texture: CompressedImage = field(default_factory=CompressedImage)
    uv_coordinates: t.sequence[UVCoordinate] = field(default_factory=list)
    text: str = ""
    mesh_resource: str = ""
    mesh_file: MeshFile = field(default_factory=MeshFile)
    mesh_use_embedded_materials: bool = False


@final
@dataclass
class KeyValue(IdlStruct, typename=_dds("diagnostic_msgs/msg/KeyValue")):
    key: str = ""
    value: str = ""


@final
@dataclass
class DiagnosticStatus(IdlStruct, typename=_dds("diagnostic_msgs/msg/DiagnosticStatus")):
    OK = 0
    WARN = 1
    ERROR = 2
    level: t.byte = 0
    name: str = ""
    message: str = ""
    hardware_id: str = ""
    values: t.sequence[KeyValue] = field(default_factory=list)


@final
@dataclass
class DiagnosticArray(IdlStruct, typename=_dds("diagnostic_msgs/msg/DiagnosticArray")):
    header: Header = field(default_factory=Header)
    status: t.sequence[DiagnosticStatus] = field(default_factory=list)


@final
@dataclass
class JointTrajectoryPoint(IdlStruct, typename=_dds("trajectory_msgs/msg/JointTrajectoryPoint")):
    positions: t.sequence[t.float64] = field(default_factory=list)
    velocities: t.sequence[t.float64] = field(default_factory=list)
    accelerations: t.sequence[t.float64] = field(default_factory=list)
    effort: t.sequence[t.float64] = field(default_factory=list)
    time_from_start: Duration = field(default_factory=Duration)


@final
@dataclass
class JointTrajectory(IdlStruct, typename=_dds("trajectory_msgs/msg/JointTrajectory")):
    header: Header = field(default_factory=Header)
    joint_names: t.sequence[str] = field(default_factory=list)
    points: t.sequence[JointTrajectoryPoint] = field(default_factory=list)


# -- rmw's graph: ros_discovery_info (rmw_dds_common); a GID is 16 bytes from Iron on, 24 in Humble -------------
@final
@dataclass
class Gid(IdlStruct, typename=_dds("rmw_dds_common/msg/Gid")):
    data: t.array[t.uint8, 16] = field(default_factory=lambda: [0] * 16)


@final
@dataclass
class GidHumble(IdlStruct, typename=_dds("rmw_dds_common/msg/Gid")):
    data: t.array[t.uint8, 24] = field(default_factory=lambda: [0] * 24)


@final
@dataclass
class NodeEntitiesInfo(IdlStruct, typename=_dds("rmw_dds_common/msg/NodeEntitiesInfo")):
    node_namespace: t.bounded_str[256] = "/"
    node_name: t.bounded_str[256] = ""
    reader_gid_seq: t.sequence[Gid] = field(default_factory=list)
    writer_gid_seq: t.sequence[Gid] = field(default_factory=list)


@final
@dataclass
class ParticipantEntitiesInfo(IdlStruct, typename=_dds("rmw_dds_common/msg/ParticipantEntitiesInfo")):
    gid: Gid = field(default_factory=Gid)
    node_entities_info_seq: t.sequence[NodeEntitiesInfo] = field(default_factory=list)


@final
@dataclass
class NodeEntitiesInfoHumble(IdlStruct, typename=_dds("rmw_dds_common/msg/NodeEntitiesInfo")):
    node_namespace: t.bounded_str[256] = "/"
    node_name: t.bounded_str[256] = ""
    reader_gid_seq: t.sequence[GidHumble] = field(default_factory=list)
    writer_gid_seq: t.sequence[GidHumble] = field(default_factory=list)


@final
@dataclass
class ParticipantEntitiesInfoHumble(IdlStruct, typename=_dds("rmw_dds_common/msg/ParticipantEntitiesInfo")):
    gid: GidHumble = field(default_factory=GidHumble)
    node_entities_info_seq: t.sequence[NodeEntitiesInfoHumble] = field(default_factory=list)


#: the ROS name (``pkg/msg/Name``) of each message class, for bags and type hashes
ROS_TYPE_NAMES = {cls: cls.__idl_typename__.replace("::dds_::", "::").replace("::", "/")[:-1]
                  for cls in (Time, Duration, Header, JointState, Bool, UInt8, Empty, Vector3, Point, Quaternion,
                              Pose, Wrench, WrenchStamped, Inertia, ColorRGBA, CompressedImage, UVCoordinate,
                              MeshFile, Marker, KeyValue, DiagnosticStatus, DiagnosticArray, JointTrajectoryPoint,
                              JointTrajectory)}


def ros_type_name(cls) -> str:
    """``sensor_msgs/msg/JointState`` for :class:`JointState`."""
    return ROS_TYPE_NAMES[cls]
