"""The process that is the controller's ROS 2 peer: it owns the DDS participant (Cyclone
DDS), publishes what the loop sends it and forwards the master's commands to the loop.

The run's process and this one talk over a pair of connected ``AF_UNIX``
``SOCK_SEQPACKET`` sockets: the recording's batches of records come in (`link`: the
``records`` types, pickled, as the recording's writer gets them), the master's commands go
out, one pickled tuple a packet; the run's end never blocks. Here every publish (Cyclone's
Python serialiser: about 25 µs a JointState) and every ``take`` is off the loop's
interpreter.

Topics, under ROS 2's naming (``rt/`` prefix on the wire, `messages` for the types) and its
QoS (sensor data best effort, keep last; commands and states reliable):

========================================  ==============================================
``/joints/actual``, ``/joints/demand``    sensor_msgs/JointState (m, rad), every
                                          ``joints_every`` cycles
``/NAME/estimate/tip``                    geometry_msgs/PoseWithCovarianceStamped (m, m²),
                                          each valid estimate, at its capture time
``/NAME/supervisor``                      std_msgs/String, on change (reliable, the last
                                          kept for a late subscriber)
``/NAME/tip_true``                        geometry_msgs/PointStamped (simulation only)
``/camera/image/compressed``              sensor_msgs/CompressedImage (JPEG)
``/tf_static``                            tf2_msgs/TFMessage: each channel exit
                                          ``NAME_channel_exit`` in ``endoscope_optical``,
                                          at the start (reliable, transient local)
``/NAME/tip_command`` (in)                geometry_msgs/PointStamped, m, the camera frame
``/NAME/tip_velocity`` (in)               geometry_msgs/TwistStamped, m/s (linear)
``/NAME/enable`` (in)                     std_msgs/Bool, the deadman
========================================  ==============================================

Discovery stays on the loopback interface unless ``allow_network`` (`cyclone_config`): a
node on the same machine must use the same configuration (``CYCLONEDDS_URI``, the XML
`cyclone_config` gives).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import socket
import threading
import traceback
from dataclasses import dataclass

import numpy as np

from servo.record.records import Cycle, Estimate, Image, State

__all__ = ["CAMERA_FRAME", "Ros2Settings", "cyclone_config", "exit_frame", "exit_transforms",
           "exits_of", "serve", "si_joints"]

CAMERA_FRAME = "endoscope_optical"  # the endoscope camera's optical frame (x right, y down)
WAIT_S = 1.0  # the longest the peer sleeps between the recording's batches
RECEIVE_BYTES = 8 << 20  # the largest batch taken (more than the run's socket buffer)
TAKE_MAX = 32  # samples taken from a command reader at a time


@dataclass(frozen=True)
class Ros2Settings:
    domain_id: int = 0
    allow_network: bool = False  # discovery and data beyond the loopback interface
    joints_every: int = 1  # /joints/* every this many cycles
    images: bool = True  # /camera/image/compressed


def cyclone_config(allow_network: bool) -> str:
    """Cyclone DDS's configuration: the loopback interface only, discovery by unicast to the
    local participants (the loopback has no multicast); with ``allow_network``, Cyclone's
    own choice of interface and multicast discovery."""
    if allow_network:
        return ("<CycloneDDS><Domain Id=\"any\"><General><AllowMulticast>default"
                "</AllowMulticast></General></Domain></CycloneDDS>")
    return ("<CycloneDDS><Domain Id=\"any\"><General><Interfaces>"
            "<NetworkInterface address=\"127.0.0.1\"/></Interfaces>"
            "<AllowMulticast>false</AllowMulticast></General>"
            "<Discovery><ParticipantIndex>auto</ParticipantIndex>"
            "<MaxAutoParticipantIndex>20</MaxAutoParticipantIndex>"
            "<Peers><Peer Address=\"127.0.0.1\"/></Peers></Discovery>"
            "</Domain></CycloneDDS>")


def serve(sock: socket.socket, settings: Ros2Settings, names: list[str],
          joint_names: list[str], sim: bool, exits: dict[str, list] | None = None) -> None:
    """The peer process: until the loop's socket closes. It runs behind the loop (nice
    +10): woken by every packet, at the ordinary priority it would preempt the sender on
    its own core, and the loop would wait out the publishing (80 µs a cycle, measured)."""
    with contextlib.suppress(OSError):
        os.nice(10)
    try:
        peer = _Peer(settings, names, joint_names, sim, exits or {})
    except Exception as exc:  # noqa: BLE001 - the loop is told why, in one line
        _send(sock, ("error", f"{type(exc).__name__}: {exc}"))
        return
    _send(sock, ("ready", peer.describe()))
    try:
        peer.run(sock)
    except Exception:  # noqa: BLE001
        _send(sock, ("error", traceback.format_exc(limit=3).strip().splitlines()[-1]))


def _send(sock: socket.socket, item: tuple) -> bool:
    try:
        sock.send(pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL))
        return True
    except (BlockingIOError, OSError):
        return False


class _Peer:
    def __init__(self, settings: Ros2Settings, names: list[str], joint_names: list[str],
                 sim: bool, exits: dict[str, list]) -> None:
        from cyclonedds.core import Listener
        from cyclonedds.domain import Domain, DomainParticipant
        from cyclonedds.pub import DataWriter
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from . import messages as m

        self.m, self.names, self.joint_names = m, list(names), list(joint_names)
        self.every = settings.joints_every
        self.start_ns = 0  # the run's clock: its t = 0 on the wall clock (the first word)
        self.cycles = 0
        self.domain = Domain(settings.domain_id, cyclone_config(settings.allow_network))
        dp = self.participant = DomainParticipant(settings.domain_id)
        plain = Policy.DataRepresentation(use_cdrv0_representation=True)
        sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5),
                     Policy.Durability.Volatile, plain)
        reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=0),
                       Policy.History.KeepLast(10), Policy.Durability.Volatile, plain)
        latched = Qos(Policy.Reliability.Reliable(max_blocking_time=0),
                      Policy.History.KeepLast(1), Policy.Durability.TransientLocal, plain)

        def writer(name: str, type_, qos):
            return DataWriter(dp, Topic(dp, "rt" + name, type_, qos=qos), qos=qos)

        def reader(name: str, type_, qos):
            # taken in Cyclone's own thread as they come (`forward`): the peer's thread
            # sleeps until the loop's next batch, no polling (a wake-up costs here)
            return DataReader(dp, Topic(dp, "rt" + name, type_, qos=qos), qos=qos,
                              listener=Listener(on_data_available=self._arrived))

        self.actual = writer("/joints/actual", m.JointState, sensor)
        self.demand = writer("/joints/demand", m.JointState, sensor)
        self.image = writer("/camera/image/compressed", m.CompressedImage, sensor) \
            if settings.images else None
        self.tip = [writer(f"/{n}/estimate/tip", m.PoseWithCovarianceStamped, sensor)
                    for n in names]
        self.state = [writer(f"/{n}/supervisor", m.String, latched) for n in names]
        # the channel exits in the optical frame, as a static transform broadcaster sends
        # them (reliable, transient local): published at the run's start
        self.exits = exit_transforms(exits)
        self.tf_static = writer("/tf_static", m.TFMessage, latched) if self.exits else None
        self.true = [writer(f"/{n}/tip_true", m.PointStamped, sensor) for n in names] \
            if sim else None
        self.sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.commands = [(n, reader(f"/{n}/tip_command", m.PointStamped, reliable),
                          reader(f"/{n}/tip_velocity", m.TwistStamped, reliable),
                          reader(f"/{n}/enable", m.Bool, reliable)) for n in names]

    def describe(self) -> dict:
        return {"topics": sorted(t for n in self.names for t in (
            f"/{n}/estimate/tip", f"/{n}/supervisor", f"/{n}/tip_command",
            f"/{n}/tip_velocity", f"/{n}/enable")) + ["/joints/actual", "/joints/demand"]
            + (["/tf_static"] if self.exits else [])}

    def run(self, sock: socket.socket) -> None:
        sock.setblocking(False)
        self.sock = sock
        self.forward()  # what came before the socket was ours to use
        buffer = bytearray(RECEIVE_BYTES)  # one, reused: a batch is copied out of it once
        view = memoryview(buffer)
        while True:
            ready, _, _ = select.select([sock], [], [], WAIT_S)
            for _ in range(256 if ready else 0):  # what the run sent, then the commands
                try:
                    size = sock.recv_into(buffer)
                except BlockingIOError:
                    break
                if size == 0:  # the run's end is closed: the run is over
                    return
                self.take(pickle.loads(view[:size]))

    def take(self, item) -> None:
        """One packet of the run's: its clock's start, or a batch of the recording's."""
        if isinstance(item, tuple) and item[0] == "start":
            self.start_ns = int(item[1])
            self.publish_exits()
            return
        for record in item:
            self.publish(record)

    # -- the run's records out ---------------------------------------------------------
    def _stamp(self, t_s: float):
        return self.m.time_of(self.start_ns + int(round(t_s * 1e9)))

    def publish_exits(self) -> None:
        if self.tf_static is None:
            return
        m, stamp = self.m, self._stamp(0.0)
        self.tf_static.write(m.TFMessage([m.TransformStamped(
            m.Header(stamp, CAMERA_FRAME), x["child_frame_id"],
            m.Transform(m.Vector3(*x["translation"]), m.Quaternion(*x["rotation"])))
            for x in self.exits]))

    def publish(self, r) -> None:
        """One record of the recording's batch: those ROS hears of published, the others
        (log lines, CAN frames, annotated views) are the recording's alone."""
        m = self.m
        kind = type(r)
        if kind is Cycle:
            k, self.cycles = self.cycles, self.cycles + 1
            if k % self.every:
                return
            stamp = self._stamp(r.t_s)
            self.demand.write(m.JointState(m.Header(stamp, ""), self.joint_names,
                                           si_joints(np.ravel(r.demand))))
            self.actual.write(m.JointState(m.Header(stamp, ""), self.joint_names,
                                           si_joints(np.ravel(r.actual))))
            if r.true_tips is not None and self.true is not None:
                for w, p in zip(self.true, r.true_tips, strict=True):
                    w.write(m.PointStamped(m.Header(stamp, CAMERA_FRAME), _point(m, p)))
        elif kind is Estimate:
            if not r.valid:
                return
            cov = [0.0] * 36
            for row in range(3):
                for col in range(3):
                    cov[6 * row + col] = r.cov_tip[3 * row + col] * 1e-6
            for row in range(3, 6):
                cov[7 * row] = 1e6  # the orientation is not estimated
            self.tip[r.i].write(m.PoseWithCovarianceStamped(
                m.Header(self._stamp(r.capture_s), CAMERA_FRAME),
                m.PoseWithCovariance(m.Pose(_point(m, r.tip)), cov)))
        elif kind is State:
            self.state[r.i].write(m.String(r.state))
        elif kind is Image and not r.annotated and self.image is not None:
            self.image.write(m.CompressedImage(m.Header(self._stamp(r.t_s), CAMERA_FRAME),
                                               "jpeg", r.jpeg))

    # -- the master's commands in ----------------------------------------------------------
    def _arrived(self, _reader) -> None:
        self.forward()

    def forward(self) -> None:
        """Every command the readers hold, to the loop (from Cyclone's listener thread, or
        once at the start)."""
        sock = self.sock
        if sock is None:
            return
        with self._lock:
            self._forward(sock)

    def _forward(self, sock: socket.socket) -> None:
        for name, tip, velocity, enable in self.commands:
            for s in tip.take(N=TAKE_MAX):
                if isinstance(s, self.m.PointStamped):
                    p = s.point
                    _send(sock, ("tip", name, _ns(s.header.stamp),
                                 (p.x * 1e3, p.y * 1e3, p.z * 1e3)))
            for s in velocity.take(N=TAKE_MAX):
                if isinstance(s, self.m.TwistStamped):
                    v = s.twist.linear
                    _send(sock, ("velocity", name, _ns(s.header.stamp),
                                 (v.x * 1e3, v.y * 1e3, v.z * 1e3)))
            for s in enable.take(N=TAKE_MAX):
                if isinstance(s, self.m.Bool):
                    _send(sock, ("enable", name, bool(s.data)))


def exit_frame(name: str) -> str:
    """The frame of instrument ``name``'s channel exit C1 (z along the channel)."""
    return f"{name}_channel_exit"


def exits_of(instruments) -> dict[str, list]:
    """Each instrument's (an `InstrumentGeometry`'s) ``T_cam_exit``, by name, as plain
    lists (to hand to another process)."""
    return {g.name: np.asarray(g.T_cam_exit, float).tolist() for g in instruments}


def exit_transforms(exits: dict[str, list]) -> list[dict]:
    """Each channel exit's pose in the optical frame (``T_cam_exit``, 4×4 in mm), as
    ``geometry_msgs/TransformStamped`` fields without the header: the child frame, the
    translation in m and the rotation as a unit quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    out = []
    for name, T in exits.items():
        T = np.asarray(T, float)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        out.append({"child_frame_id": exit_frame(name),
                    "translation": [float(v) * 1e-3 for v in T[:3, 3]],
                    "rotation": [float(x), float(y), float(z), float(w)]})
    return out


def si_joints(values) -> list[float]:
    """Each instrument's (insertion mm, roll rad, bending rad) as ROS has them: m, rad,
    rad (the telemetry's MCAP too)."""
    out = [float(v) for v in values]
    for k in range(0, len(out), 3):
        out[k] *= 1e-3
    return out


def _point(m, p_mm):
    return m.Point(float(p_mm[0]) * 1e-3, float(p_mm[1]) * 1e-3, float(p_mm[2]) * 1e-3)


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)

