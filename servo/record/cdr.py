"""ROS 2 messages in CDR (the ``cdr`` encoding of MCAP's ``ros2`` profile), written by hand.

Only the few message types the telemetry records, each with its ``ros2msg`` schema text
(the definition, then every type it uses after a line of ``=``, as ``ros2 bag`` stores it):
the viewers (Foxglove, PlotJuggler) decode them from that text. Encoding: the 4-byte
encapsulation header ``00 01 00 00`` (plain CDR, little endian), then the fields, each
primitive aligned to its own size counted from the end of that header; strings as a uint32
length including the terminating NUL; sequences as a uint32 count, then the elements.

`JointStateTemplate` and `PointStampedTemplate` precompute the byte layout of a message whose
names and frame never change, so a per-cycle message is one copy and two ``pack_into``
calls.
"""

from __future__ import annotations

import struct

import numpy as np

__all__ = ["CdrReader", "CdrWriter", "JointStateTemplate", "PointStampedTemplate", "SCHEMAS"]

_SEP = "=" * 80 + "\n"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = ("MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + _SEP
           + _TIME)
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n"

SCHEMAS = {
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n" + _SEP + _HEADER),
    "geometry_msgs/msg/PointStamped": (
        "std_msgs/Header header\ngeometry_msgs/Point point\n" + _SEP + _HEADER + _SEP + _POINT),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (
        "std_msgs/Header header\ngeometry_msgs/PoseWithCovariance pose\n" + _SEP + _HEADER
        + _SEP + "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\n"
        "float64[36] covariance\n" + _SEP + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point "
        "position\ngeometry_msgs/Quaternion orientation\n" + _SEP + _POINT + _SEP + _QUAT),
    "sensor_msgs/msg/CompressedImage": (
        "std_msgs/Header header\nstring format\nuint8[] data\n" + _SEP + _HEADER),
    "rcl_interfaces/msg/Log": (
        "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\n"
        "builtin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\n"
        "string function\nuint32 line\n" + _SEP + _TIME),
    "std_msgs/msg/String": "string data\n",
}


class CdrWriter:
    """Little-endian plain CDR into a growing buffer."""

    def __init__(self) -> None:
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        self.buf += b"\x00" * pad

    def uint8(self, v: int) -> CdrWriter:
        self.buf += struct.pack("<B", v)
        return self

    def int32(self, v: int) -> CdrWriter:
        self._align(4)
        self.buf += struct.pack("<i", v)
        return self

    def uint32(self, v: int) -> CdrWriter:
        self._align(4)
        self.buf += struct.pack("<I", v)
        return self

    def float64(self, v: float) -> CdrWriter:
        self._align(8)
        self.buf += struct.pack("<d", v)
        return self

    def float64s(self, values, sequence: bool = True) -> CdrWriter:
        values = np.asarray(values, dtype="<f8").ravel()
        if sequence:
            self.uint32(len(values))
        if len(values):
            self._align(8)
            self.buf += values.tobytes()
        return self

    def string(self, s: str) -> CdrWriter:
        data = s.encode() + b"\x00"
        self.uint32(len(data))
        self.buf += data
        return self

    def strings(self, items: list[str]) -> CdrWriter:
        self.uint32(len(items))
        for s in items:
            self.string(s)
        return self

    def octets(self, data: bytes) -> CdrWriter:
        self.uint32(len(data))
        self.buf += data
        return self

    def stamp(self, time_ns: int) -> CdrWriter:
        return self.int32(time_ns // 1_000_000_000).uint32(time_ns % 1_000_000_000)

    def header(self, time_ns: int, frame_id: str) -> CdrWriter:
        return self.stamp(time_ns).string(frame_id)

    def bytes(self) -> bytes:
        return bytes(self.buf)


class CdrReader:
    """The inverse of `CdrWriter`, for the types the replay reads back."""

    def __init__(self, data: bytes) -> None:
        if data[:2] != b"\x00\x01":
            raise ValueError(f"not little-endian plain CDR (encapsulation {data[:4].hex()})")
        self.data, self.pos = memoryview(data), 4

    def _align(self, n: int) -> None:
        self.pos += (-(self.pos - 4)) % n

    def _take(self, fmt: str, size: int, align: int):
        self._align(align)
        if self.pos + size > len(self.data):
            raise ValueError("CDR message shorter than its fields")
        value = struct.unpack_from(fmt, self.data, self.pos)[0]
        self.pos += size
        return value

    def uint8(self) -> int:
        return self._take("<B", 1, 1)

    def int32(self) -> int:
        return self._take("<i", 4, 4)

    def uint32(self) -> int:
        return self._take("<I", 4, 4)

    def float64(self) -> float:
        return self._take("<d", 8, 8)

    def float64s(self, count: int | None = None) -> np.ndarray:
        n = self.uint32() if count is None else count
        if n == 0:
            return np.zeros(0)
        self._align(8)
        end = self.pos + 8 * n
        if end > len(self.data):
            raise ValueError("CDR sequence runs past the message")
        out = np.frombuffer(self.data[self.pos:end], dtype="<f8").copy()
        self.pos = end
        return out

    def string(self) -> str:
        n = self.uint32()
        raw = bytes(self.data[self.pos:self.pos + n])
        if len(raw) != n or not raw.endswith(b"\x00"):
            raise ValueError("CDR string without its terminating NUL")
        self.pos += n
        return raw[:-1].decode()

    def strings(self) -> list[str]:
        return [self.string() for _ in range(self.uint32())]

    def octets(self) -> bytes:
        n = self.uint32()
        raw = bytes(self.data[self.pos:self.pos + n])
        if len(raw) != n:
            raise ValueError("CDR byte sequence runs past the message")
        self.pos += n
        return raw

    def header(self) -> tuple[int, str]:
        sec, nsec = self.int32(), self.uint32()
        return sec * 1_000_000_000 + nsec, self.string()


class JointStateTemplate:
    """``sensor_msgs/msg/JointState`` with fixed ``names``, ``frame_id``, positions only:
    ``encode(time_ns, positions)`` fills a copy of the precomputed bytes."""

    def __init__(self, names: list[str], frame_id: str = "") -> None:
        w = CdrWriter().header(0, frame_id).strings(names)
        w.uint32(len(names))
        w._align(8)
        self._positions_at = len(w.buf)
        w.buf += b"\x00" * (8 * len(names))
        w.uint32(0).uint32(0)  # velocity, effort: empty
        self._template = bytes(w.buf)
        self._values = struct.Struct(f"<{len(names)}d")
        self._stamp = struct.Struct("<iI")

    def encode(self, time_ns: int, positions) -> bytes:
        buf = bytearray(self._template)
        self._stamp.pack_into(buf, 4, time_ns // 1_000_000_000, time_ns % 1_000_000_000)
        self._values.pack_into(buf, self._positions_at, *positions)
        return bytes(buf)


class PointStampedTemplate:
    """``geometry_msgs/msg/PointStamped`` with a fixed ``frame_id``: one copy, one pack."""

    def __init__(self, frame_id: str) -> None:
        w = CdrWriter().header(0, frame_id)
        w._align(8)
        self._at = len(w.buf)
        w.buf += b"\x00" * 24
        self._template = bytes(w.buf)
        self._stamp = struct.Struct("<iI")
        self._xyz = struct.Struct("<3d")

    def encode(self, time_ns: int, p) -> bytes:
        buf = bytearray(self._template)
        self._stamp.pack_into(buf, 4, time_ns // 1_000_000_000, time_ns % 1_000_000_000)
        self._xyz.pack_into(buf, self._at, float(p[0]), float(p[1]), float(p[2]))
        return bytes(buf)
