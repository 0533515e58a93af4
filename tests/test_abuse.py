"""What comes from outside the process, drawn at random: camera stream bytes, script CSVs,
config values, EDS files, image headers. The contract: each is taken or refused with the
module's own error (which the command line turns into exit 2), never another exception, and
in bounded time. (UDP datagrams: tests/drivers/test_teleop_udp.py.)"""

import math
import socket
import struct
import threading
import tomllib

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.camera.base import CameraError, image_size
from drivers.camera.stream import HEADER, MAGIC, StreamCamera, encode_frame
from drivers.can.setup import eds_problem
from drivers.teleop.scripted import ScriptedTeleop, ScriptError, load_csv
from servo.config import ConfigError, format_config, parse_config
from tests.conftest import SIM_TOML

HOMES = {"left": np.array([-5.0, 5.0, 35.0]), "right": np.array([5.0, 5.0, 35.0])}
SLOW = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

# -- the camera stream ------------------------------------------------------------------

_JPEG = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1].tobytes()


def _serve_once(payload: bytes) -> int:
    """A loopback server that sends ``payload`` to its first client, then closes."""
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]

    def serve():
        with listener:
            conn, _ = listener.accept()
            with conn:
                conn.sendall(payload)

    threading.Thread(target=serve, daemon=True).start()
    return port


_headers = st.builds(lambda magic, version, index, t, length: HEADER.pack(
    magic, version, index, t, length, 0),
    st.sampled_from([MAGIC, b"XXXX"]), st.integers(0, 3), st.integers(0, 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.integers(0, 2**32 - 1))
_streams = st.one_of(
    st.binary(max_size=200),
    st.tuples(_headers, st.binary(max_size=200)).map(lambda p: p[0] + p[1]),
    st.tuples(st.integers(0, 100), st.floats(0, 1e6), st.sampled_from([_JPEG, _JPEG[:40],
                                                                        b"\xff\xd8junk"]))
    .map(lambda p: encode_frame(p[0], p[1], p[2])))


@SLOW
@given(_streams)
def test_a_stream_gives_frames_or_says_why_it_cannot(payload):
    cam = StreamCamera("127.0.0.1", _serve_once(payload), connect_timeout_s=2.0)
    try:
        for _ in range(4):  # frames, then the sender's close: a CameraError saying so
            frame = cam.read(0.5)
            if frame is not None:
                assert frame.image.ndim == 3 and math.isfinite(frame.capture_s)
    except CameraError as exc:
        assert str(exc).startswith("stream://127.0.0.1:")
    finally:
        cam.close()


def test_a_stream_frame_claiming_a_huge_image_is_refused_undecoded():
    big = bytearray(_JPEG)
    at = next(k for k in range(2, len(big) - 9) if big[k] == 0xFF and big[k + 1] == 0xC0)
    struct.pack_into(">HH", big, at + 5, 60000, 60000)
    cam = StreamCamera("127.0.0.1", _serve_once(encode_frame(0, 1.0, bytes(big))))
    with pytest.raises(CameraError, match="60000x60000 pixels"):
        cam.read(1.0)
    cam.close()


# -- image headers ----------------------------------------------------------------------

@given(st.binary(max_size=300))
def test_an_image_header_is_read_or_not_never_raises(data):
    size = image_size(data)
    assert size is None or (len(size) == 2 and all(isinstance(v, int) for v in size))


def test_the_header_says_what_the_decoder_finds():
    for ext in (".jpg", ".png"):
        data = cv2.imencode(ext, np.zeros((576, 720, 3), np.uint8))[1].tobytes()
        assert image_size(data) == (720, 576)


# -- teleop scripts ---------------------------------------------------------------------

_cells = st.one_of(st.sampled_from(["0", "1", "-1", "nan", "inf", "-inf", "1e9", "1e400",
                                    "", "x", "left", "right", "elbow", "#"]),
                   st.floats().map(repr), st.text(max_size=5))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["time_s,instrument,dx_mm,dy_mm,dz_mm",
                        "time_s,instrument,x_mm,y_mm,z_mm", "time_s,instrument", "", "a,b,c"]),
       st.lists(st.lists(_cells, min_size=0, max_size=6), max_size=8))
def test_a_script_is_taken_or_refused_with_its_line(tmp_path_factory, header, rows):
    path = tmp_path_factory.mktemp("csv") / "s.csv"
    path.write_text("\n".join([header] + [",".join(r) for r in rows]) + "\n")
    try:
        scripts = load_csv(path, HOMES)
    except ScriptError as exc:
        assert str(exc).startswith(str(path))
        return
    for s in scripts.values():
        assert np.all(np.isfinite(s.times)) and np.all(np.diff(s.times) >= 0)
        assert np.all(np.isfinite(s.targets))
    teleop = ScriptedTeleop(scripts, 0.004, until_s=1.0)  # tabulated as far as the run
    for t in (0.0, 0.5, 2.0):
        assert all(np.all(np.isfinite(x.tip_mm)) for x in teleop.poll(t).values())


# -- config values ----------------------------------------------------------------------

_BASE = tomllib.loads(SIM_TOML.read_text())
_values = st.recursive(
    st.none().map(lambda _: "") | st.booleans() | st.integers(-2**70, 2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                max_size=3),
    max_leaves=8)


def _places():
    """(section path, key) of every key the shipped config has, and a few it has not."""
    out = []

    def walk(node, path):
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, path + (k,))
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                walk(v[0], path + (k, 0))
            else:
                out.append((path, k))
    walk(_BASE, ())
    return out + [((), "typo"), (("servo",), "gian"), (("can", "joints"), "elbow")]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_places()), _values)
def test_any_value_anywhere_is_a_config_or_a_config_error(place, value):
    import copy

    data = copy.deepcopy(_BASE)
    node = data
    for part in place[0]:
        node = node[part]
    node[place[1]] = value
    try:
        config = parse_config(data, "abused.toml")
    except ConfigError as exc:
        assert exc.errors and all(e.startswith("abused.toml: ") and "\n" not in e
                                  for e in exc.errors)
        return
    again = parse_config(tomllib.loads(format_config(config)), "printed")  # it prints back
    assert again.servo == config.servo and again.sim == config.sim


# -- EDS files --------------------------------------------------------------------------

_ini = st.lists(st.one_of(st.sampled_from(["[FileInfo]", "[1000]", "[6040]", "[DeviceInfo]",
                                           "ParameterName=x", "DataType=0x0007",
                                           "AccessType=rw", "DefaultValue=0", "ObjectType=7",
                                           "SubNumber=3", "[1600sub1]"]),
                          st.text(max_size=12)), max_size=12).map("\n".join)


@settings(max_examples=150, deadline=None)
@given(st.one_of(st.binary(max_size=200), _ini.map(str.encode)))
def test_an_eds_is_usable_or_says_why_not(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("eds") / "drive.eds"
    path.write_bytes(data)
    problem = eds_problem(path)
    assert problem is None or (isinstance(problem, str) and "\n" not in problem)
