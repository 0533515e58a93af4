"""ROS 2 messages in CDR (the ``cdr`` encoding of MCAP's ``ros2`` profile), encoded and decoded
by ``mcap-ros2-support``, from their ``ros2msg`` schema texts.

`SCHEMAS` holds the definitions of the few types the telemetry records, each as ``ros2 bag``
stores it (the definition, then every type it uses after a line of ``=``): the viewers
(Foxglove, PlotJuggler) decode the messages from that text, and so does the library here.
`encode` and `decode` take and give a message as the library does (nested dicts in,
attribute objects out).

`Template` is for the messages that go every cycle. The library builds a message from a
dict field by field: 24 µs a ``sensor_msgs/msg/JointState`` of six joints, 10 µs a
``geometry_msgs/msg/PointStamped``, measured on this project's machine; a cycle records two of
the one and up to four of the other (70 µs, 17 s of a 60 s run's writer at 250 Hz). A
template asks the library once, for a message with marker values where the stamp and the
numbers go, and then only copies those bytes and packs the new values in the markers'
places: 1.0 and 0.8 µs. Its output is the library's, byte for byte (a test holds it).
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable, Sequence
from typing import Any

# the library's own encoder and decoder factories (its Writer and DecoderFactory use them)
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

__all__ = ["SCHEMAS", "Template", "decode", "encode", "header", "joint_state_template",
           "point_template", "stamp"]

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
    "tf2_msgs/msg/TFMessage": (
        "geometry_msgs/TransformStamped[] transforms\n" + _SEP
        + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform\n" + _SEP + _HEADER + _SEP
        + "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
        "geometry_msgs/Quaternion rotation\n" + _SEP
        + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n" + _SEP + _QUAT),
}


@functools.cache
def _encoder(type_: str) -> Callable[[Any], bytes]:
    return serialize_dynamic(type_, _schema(type_))[type_]


@functools.cache
def _decoder(type_: str) -> Callable[[bytes], Any]:
    return generate_dynamic(type_, _schema(type_))[type_]


def _schema(type_: str) -> str:
    try:
        return SCHEMAS[type_]
    except KeyError:
        raise ValueError(f"{type_}: not one of the recorded types {sorted(SCHEMAS)}") from None


def encode(type_: str, message: dict) -> bytes:
    """``message`` (a dict of the type's fields; a missing one is its default) in CDR."""
    return _encoder(type_)(message)


def decode(type_: str, data: bytes) -> Any:
    """A CDR message of ``type_``: its fields as attributes. A message that is not one of
    that type (short, wrong encapsulation) raises ValueError."""
    if data[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise ValueError(f"{type_}: not plain CDR (encapsulation {bytes(data[:4]).hex()})")
    try:
        return _decoder(type_)(data)
    except (struct.error, IndexError, UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{type_}: a message that does not decode ({e})") from None


def stamp(time_ns: int) -> dict:
    """``builtin_interfaces/Time`` of a time in ns."""
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(time_ns: int, frame_id: str) -> dict:
    """``std_msgs/Header``."""
    return {"stamp": stamp(time_ns), "frame_id": frame_id}


# Marker values a template's sample message carries where its variable fields go: a stamp
# and float64s that no fixed field of the recorded types holds (`Template` checks that each
# occurs exactly once).
_MARK_SEC, _MARK_NANOSEC = 0x5E0D_A7A1, 0x3A5E_17C3
_STAMP = struct.Struct("<iI")


def _mark_value(k: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", 0x7FF9_D15E_A5E0_0000 + k))[0]  # quiet NaNs


class Template:
    """A message of ``type_`` whose fields never change but for its header's stamp and
    ``count`` float64 values, contiguous: ``build(stamp, values)`` gives the message dict
    (markers in, see above), and `encode` the library's bytes for any stamp and values."""

    def __init__(self, type_: str, count: int,
                 build: Callable[[dict, list[float]], dict]) -> None:
        marks = [_mark_value(k) for k in range(count)]
        sample = encode(type_, build({"sec": _MARK_SEC, "nanosec": _MARK_NANOSEC}, marks))
        self._stamp_at = _only(sample, _STAMP.pack(_MARK_SEC, _MARK_NANOSEC), "stamp")
        at = [_only(sample, struct.pack("<d", m), f"value {k}") for k, m in enumerate(marks)]
        if at != list(range(at[0] if at else 0, (at[0] if at else 0) + 8 * count, 8)):
            raise ValueError(f"{type_}: the template's values are not contiguous ({at})")
        self._values_at = at[0] if at else 0
        self._values = struct.Struct(f"<{count}d")
        self._bytes = sample
        self.type = type_

    def encode(self, time_ns: int, values: Sequence[float]) -> bytes:
        buf = bytearray(self._bytes)
        _STAMP.pack_into(buf, self._stamp_at, *divmod(time_ns, 1_000_000_000))
        self._values.pack_into(buf, self._values_at, *values)
        return bytes(buf)


def _only(data: bytes, pattern: bytes, what: str) -> int:
    at = data.find(pattern)
    if at < 0 or data.find(pattern, at + 1) >= 0:
        raise ValueError(f"the template's {what} marker is not found exactly once")
    return at


def joint_state_template(names: Sequence[str], frame_id: str = "") -> Template:
    """``sensor_msgs/msg/JointState`` of fixed ``names``, positions only."""
    names = list(names)
    return Template("sensor_msgs/msg/JointState", len(names), lambda t, v: {
        "header": {"stamp": t, "frame_id": frame_id}, "name": names, "position": v,
        "velocity": [], "effort": []})


def point_template(frame_id: str) -> Template:
    """``geometry_msgs/msg/PointStamped`` in a fixed frame."""
    return Template("geometry_msgs/msg/PointStamped", 3, lambda t, v: {
        "header": {"stamp": t, "frame_id": frame_id},
        "point": {"x": v[0], "y": v[1], "z": v[2]}})
