"""The ROS 2 message types the controller speaks, as Cyclone DDS's Python types under the
names ROS 2 puts on the wire: type ``<pkg>::msg::dds_::<Type>_`` (what ``rmw_cyclonedds``
registers), every struct final (plain CDR, no XTypes headers, as ROS 2 writes it), topics
``rt/<name>``. A sample's bytes are the ROS 2 reference encoder's for the same message (a
test compares them with ``mcap-ros2-support``'s).

Units are ROS's (REP 103): metres, radians, seconds.
"""

# no `from __future__ import annotations`: Cyclone reads the field types at run time

from dataclasses import dataclass, field

import cyclonedds.idl.annotations as annotate
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32

__all__ = ["Bool", "CompressedImage", "Header", "JointState", "Point", "PointStamped", "Pose",
           "PoseWithCovariance", "PoseWithCovarianceStamped", "Quaternion", "String", "TFMessage",
           "Time", "Transform", "TransformStamped", "Twist", "TwistStamped", "Vector3",
           "ros_type", "time_of"]


def _name(pkg: str, type_: str) -> str:
    return f"{pkg}::msg::dds_::{type_}_"


@dataclass
@annotate.final
class Time(IdlStruct, typename=_name("builtin_interfaces", "Time")):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename=_name("std_msgs", "Header")):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class String(IdlStruct, typename=_name("std_msgs", "String")):
    data: str = ""


@dataclass
@annotate.final
class Bool(IdlStruct, typename=_name("std_msgs", "Bool")):
    data: bool = False


@dataclass
@annotate.final
class Point(IdlStruct, typename=_name("geometry_msgs", "Point")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Vector3(IdlStruct, typename=_name("geometry_msgs", "Vector3")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename=_name("geometry_msgs", "Quaternion")):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
@annotate.final
class Pose(IdlStruct, typename=_name("geometry_msgs", "Pose")):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class PoseWithCovariance(IdlStruct, typename=_name("geometry_msgs", "PoseWithCovariance")):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
@annotate.final
class PoseWithCovarianceStamped(IdlStruct,
                                typename=_name("geometry_msgs", "PoseWithCovarianceStamped")):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
@annotate.final
class PointStamped(IdlStruct, typename=_name("geometry_msgs", "PointStamped")):
    header: Header = field(default_factory=Header)
    point: Point = field(default_factory=Point)


@dataclass
@annotate.final
class Twist(IdlStruct, typename=_name("geometry_msgs", "Twist")):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
@annotate.final
class TwistStamped(IdlStruct, typename=_name("geometry_msgs", "TwistStamped")):
    header: Header = field(default_factory=Header)
    twist: Twist = field(default_factory=Twist)


@dataclass
@annotate.final
class Transform(IdlStruct, typename=_name("geometry_msgs", "Transform")):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class TransformStamped(IdlStruct, typename=_name("geometry_msgs", "TransformStamped")):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
@annotate.final
class TFMessage(IdlStruct, typename=_name("tf2_msgs", "TFMessage")):
    transforms: sequence[TransformStamped] = field(default_factory=list)


@dataclass
@annotate.final
class JointState(IdlStruct, typename=_name("sensor_msgs", "JointState")):
    header: Header = field(default_factory=Header)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)


@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename=_name("sensor_msgs", "CompressedImage")):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: sequence[uint8] = field(default_factory=bytes)


def ros_type(cls: type) -> str:
    """``pkg/msg/Type`` of one of these (the name ``ros2 topic`` shows)."""
    pkg, _, _, type_ = cls.__idl_typename__.split("::")
    return f"{pkg}/msg/{type_[:-1]}"


def time_of(ns: int) -> Time:
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec, nanosec)
