"""A master console as a ROS 2 node would be one: a Cyclone DDS participant of its own, with
its own definitions of the ROS 2 messages under their ROS 2 names (nothing of endoservo's),
configured by ``CYCLONEDDS_URI`` as `endoservo ros2-config` prints it.

``python ros2_master.py DOMAIN INSTRUMENT SECONDS OFFSET_M [garbage|clean] [X,Y,Z]``: it
waits for the instrument's true tip (``/NAME/tip_true``; with X,Y,Z, metres, for the first
joint state instead, and takes that point as the start), then commands a point OFFSET_M
along x from there at 100 Hz (``/NAME/tip_command``, with ``/NAME/enable`` true), for
SECONDS, counting what it hears; with ``garbage`` it also sends NaN, points out of the
workspace and stale stamps. At the end it prints one JSON line of what it heard and sent.
"""

import json
import math
import sys
import time
from dataclasses import dataclass, field

import cyclonedds.idl.annotations as annotate
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class Bool(IdlStruct, typename="std_msgs::msg::dds_::Bool_"):
    data: bool = False


@dataclass
@annotate.final
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
@annotate.final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
@annotate.final
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
@annotate.final
class PoseWithCovarianceStamped(
        IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"):
    header: Header = field(default_factory=Header)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
@annotate.final
class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
    header: Header = field(default_factory=Header)
    point: Point = field(default_factory=Point)


@dataclass
@annotate.final
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
@annotate.final
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3 = field(default_factory=Vector3)
    rotation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    transform: Transform = field(default_factory=Transform)


@dataclass
@annotate.final
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped] = field(default_factory=list)


@dataclass
@annotate.final
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header = field(default_factory=Header)
    name: sequence[str] = field(default_factory=list)
    position: sequence[float64] = field(default_factory=list)
    velocity: sequence[float64] = field(default_factory=list)
    effort: sequence[float64] = field(default_factory=list)


class _Heard:
    def __init__(self, joints, true, tip, state, tf) -> None:
        self.readers = joints, true, tip, state, tf
        self.heard = {"joints": [], "tip_true": None, "estimates": 0, "states": [],
                      "names": None, "covariance_m2": None, "tf_static": {}}

    def listen(self) -> None:
        joints, true, tip, state, tf = self.readers
        heard = self.heard
        for s in tf.take(N=10):
            if isinstance(s, TFMessage):
                for t in s.transforms:
                    v, q = t.transform.translation, t.transform.rotation
                    heard["tf_static"][t.child_frame_id] = {
                        "parent": t.header.frame_id, "translation_m": [v.x, v.y, v.z],
                        "rotation_xyzw": [q.x, q.y, q.z, q.w]}
        for s in joints.take(N=1000):
            if isinstance(s, JointState):
                heard["joints"].append(s.header.stamp.sec + s.header.stamp.nanosec * 1e-9)
                heard["names"] = list(s.name)
                heard["last_joints"] = list(s.position)
        for s in true.take(N=1000):
            if isinstance(s, PointStamped):
                heard["tip_true"] = [s.point.x, s.point.y, s.point.z]
                heard["frame"] = s.header.frame_id
        for s in tip.take(N=1000):
            if isinstance(s, PoseWithCovarianceStamped):
                heard["estimates"] += 1
                heard["covariance_m2"] = list(s.pose.covariance[:9])
        for s in state.take(N=100):
            if isinstance(s, String):
                heard["states"].append(s.data)


def main(domain: int, name: str, seconds: float, offset_m: float, garbage: bool,
         start: list[float] | None) -> dict:  # noqa: C901 - a script, read top to bottom
    dp = DomainParticipant(domain)
    plain = Policy.DataRepresentation(use_cdrv0_representation=True)
    sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(1000), plain)
    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=100_000_000),
                   Policy.History.KeepLast(10), plain)
    latched = Qos(Policy.Reliability.Reliable(max_blocking_time=100_000_000),
                  Policy.History.KeepLast(1), Policy.Durability.TransientLocal, plain)

    def reader(topic, type_, qos):
        return DataReader(dp, Topic(dp, "rt" + topic, type_, qos=qos), qos=qos)

    def writer(topic, type_, qos):
        return DataWriter(dp, Topic(dp, "rt" + topic, type_, qos=qos), qos=qos)

    joints = reader("/joints/actual", JointState, sensor)
    true = reader(f"/{name}/tip_true", PointStamped, sensor)
    tip = reader(f"/{name}/estimate/tip", PoseWithCovarianceStamped, sensor)
    state = reader(f"/{name}/supervisor", String, latched)
    command = writer(f"/{name}/tip_command", PointStamped, reliable)
    enable = writer(f"/{name}/enable", Bool, reliable)
    tf = reader("/tf_static", TFMessage, latched)
    heard = _Heard(joints, true, tip, state, tf)
    listen = heard.listen
    heard = heard.heard

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (
            heard["tip_true"] is None if start is None else not heard["joints"]):
        listen()
        time.sleep(0.01)
    if start is None and heard["tip_true"] is None:
        return {"error": "no tip_true heard"}
    if start is not None and not heard["joints"]:
        return {"error": "no joint state heard"}
    origin = heard["tip_true"] if start is None else start
    goal = [origin[0] + offset_m, origin[1], origin[2]]
    sent = 0
    heard["joints"].clear()
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        enable.write(Bool(True))
        ns = time.time_ns()
        command.write(PointStamped(Header(Time(ns // 10**9, ns % 10**9), "endoscope_optical"),
                                   Point(*goal)))
        sent += 1
        if garbage and sent % 10 == 0:  # NaN, far out of the workspace, a stale stamp
            command.write(PointStamped(Header(Time(ns // 10**9, ns % 10**9 + 1)),
                                       Point(math.nan, 0.0, 0.0)))
            command.write(PointStamped(Header(Time(ns // 10**9, ns % 10**9 + 2)),
                                       Point(goal[0], goal[1], 5.0)))
            command.write(PointStamped(Header(Time(1, 0)), Point(*goal)))
        listen()
        time.sleep(0.01)
    wall = time.monotonic() - t0
    listen()
    return {"goal_m": goal, "sent": sent, "wall_s": wall, "joint_states": len(heard["joints"]),
            "joint_stamps": heard["joints"],
            "joint_span_s": (max(heard["joints"]) - min(heard["joints"]))
            if heard["joints"] else 0.0, "names": heard["names"],
            "last_joints": heard.get("last_joints"), "tip_true_m": heard["tip_true"],
            "frame": heard.get("frame"), "estimates": heard["estimates"],
            "covariance_m2": heard["covariance_m2"], "states": heard["states"],
            "tf_static": heard["tf_static"]}


if __name__ == "__main__":
    out = main(int(sys.argv[1]), sys.argv[2], float(sys.argv[3]), float(sys.argv[4]),
               len(sys.argv) > 5 and sys.argv[5] == "garbage",
               [float(v) for v in sys.argv[6].split(",")] if len(sys.argv) > 6 else None)
    print(json.dumps(out), flush=True)
