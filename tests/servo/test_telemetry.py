"""Telemetry: CDR the ROS 2 decoder reads, MCAP that survives a crash, the CAN log, the video."""

import math
import os
import re
import signal
import subprocess
import sys
import time

import can
import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from servo.app.cli import main
from servo.record.cdr import (
    Template,
    decode,
    encode,
    header,
    joint_state_template,
    point_template,
)
from servo.record.telemetry import Recorder, attachment, read_messages


def decoded(path, topics=None):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, d) for _, c, m, d in
                reader.iter_decoded_messages(topics=topics, log_time_order=False)]


def test_every_message_decodes_with_the_ros2_reference_decoder(tmp_path):
    path = tmp_path / "t.mcap"
    ns0 = 1_700_000_000_123_456_789
    with Recorder(path, ["left", "right"], "x = 1\n", {"seed": 3}, start_ns=ns0) as r:
        demand = np.array([[15.0, 0.1, -0.3], [16.0, -0.2, 0.4]])
        r.cycle(0.004, demand, demand + 0.01, [np.array([1.0, 2.0, 30.0]), None],
                [np.array([1.5, 2.5, 31.0]), np.array([-1.0, 2.0, 29.0])])
        r.state(0.004, 0, "hold")
        r.state(0.008, 0, "hold")  # no change: not recorded
        r.state(0.012, 0, "fault", "drive 3: EMCY 0x8611")
        r.image(0.02, np.full((48, 64, 3), 128, np.uint8))
        r.event(0.03, "warn", "teleop", "dropped 2 datagrams")
    got = decoded(path)
    topics = [t for t, _, _ in got]
    assert topics.count("/left/supervisor") == 2
    assert "/right/teleop_target" not in topics  # nothing heard: nothing invented
    by = {}
    for t, log_time, d in got:
        by.setdefault(t, []).append((log_time, d))
    log_time, js = by["/joints/demand"][0]
    assert log_time == ns0 + 4_000_000
    assert (js.header.stamp.sec, js.header.stamp.nanosec) == divmod(ns0 + 4_000_000,
                                                                    1_000_000_000)
    assert js.name == ["left/insertion", "left/roll", "left/bending", "right/insertion",
                       "right/roll", "right/bending"]
    # ROS's units: the insertion in m, the angles in rad; points in m in the optical frame
    si = demand.ravel() * [1e-3, 1, 1, 1e-3, 1, 1]
    np.testing.assert_allclose(js.position, si, rtol=1e-15)
    np.testing.assert_allclose(by["/joints/actual"][0][1].position,
                               (demand.ravel() + 0.01) * [1e-3, 1, 1, 1e-3, 1, 1], rtol=1e-15)
    p = by["/right/tip_true"][0][1]
    np.testing.assert_allclose((p.point.x, p.point.y, p.point.z), (-1e-3, 2e-3, 29e-3),
                               rtol=1e-15)
    assert p.header.frame_id == "endoscope_optical"
    assert [d.data for _, d in by["/left/supervisor"]] == ["hold", "fault"]
    logs = [d for _, d in by["/rosout"]]
    assert [(x.level, x.name, x.msg) for x in logs] == [
        (40, "left.supervisor", "hold -> fault: drive 3: EMCY 0x8611"),
        (30, "teleop", "dropped 2 datagrams")]
    img = by["/camera/image"][0][1]
    assert img.format == "jpeg"
    pixels = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR)
    assert pixels.shape == (48, 64, 3) and abs(int(pixels.mean()) - 128) <= 1
    assert attachment(path, "config.toml") == b"x = 1\n"


def test_the_per_cycle_templates_give_the_library_encoders_bytes():
    names = ["a/insertion", "a/roll", "a/bending", "b/insertion", "b/roll", "b/bending"]
    joints, point = joint_state_template(names), point_template("camera")
    rng = np.random.default_rng(4)
    for ns in (0, 9, 7_000_000_123, 1_766_000_000_123_456_789, 2**31 * 10**9 - 1):
        q = rng.normal(size=6).tolist()
        assert joints.encode(ns, q) == encode("sensor_msgs/msg/JointState", {
            "header": header(ns, ""), "name": names, "position": q})
        p = (rng.normal(size=3) * 50).tolist()
        assert point.encode(ns, p) == encode("geometry_msgs/msg/PointStamped", {
            "header": header(ns, "camera"), "point": dict(zip("xyz", p, strict=True))})
    # a NaN or an infinity goes through as the library writes it
    odd = [math.nan, math.inf, -0.0, 1e-300, -math.inf, 3.0]
    assert joints.encode(5, odd) == encode("sensor_msgs/msg/JointState", {
        "header": header(5, ""), "name": names, "position": odd})


def test_a_message_that_is_not_its_type_is_refused():
    point = point_template("camera").encode(9, [4.0, 5.0, 6.0])
    msg = decode("geometry_msgs/msg/PointStamped", point)
    assert (msg.header.stamp.nanosec, msg.header.frame_id, msg.point.z) == (9, "camera", 6.0)
    with pytest.raises(ValueError, match="does not decode"):
        decode("geometry_msgs/msg/PointStamped", point[:-4])
    with pytest.raises(ValueError, match="not plain CDR"):
        decode("geometry_msgs/msg/PointStamped", b"\x01\x00\x00\x00" + point[4:])
    with pytest.raises(ValueError, match="not one of the recorded types"):
        encode("geometry_msgs/msg/Twist", {})
    with pytest.raises(ValueError, match="not found exactly once"):
        # a fixed field that holds a marker's bytes: the template cannot tell them apart
        Template("geometry_msgs/msg/PointStamped", 2, lambda t, v: {
            "header": {"stamp": t, "frame_id": ""}, "point": {"x": v[0], "y": v[1],
                                                              "z": v[1]}})


def test_a_killed_run_leaves_its_writer_to_finish_the_recording(tmp_path):
    """The real sim, in real time, killed with SIGKILL: its recording process sees the run
    gone, finishes the file (footer and all), and it holds every cycle up to less than half
    a second before the last progress the run reported."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "servo.app.cli", "sim", "--realtime", "--camera", "points",
         "--duration-s", "20", "--no-baseline", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ})
    progress, seen = "", 0.0
    os.set_blocking(proc.stderr.fileno(), False)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        chunk = proc.stderr.read() or b""
        progress += chunk.decode(errors="replace")
        done = re.findall(r"(\d+)/(\d+)", progress)
        if done:
            seen = int(done[-1][0]) / int(done[-1][1]) * 20.0
        if seen >= 3.0:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    progress += (proc.stderr.read() or b"").decode(errors="replace")
    done = re.findall(r"(\d+)/(\d+)", progress)
    last_reported = int(done[-1][0]) / int(done[-1][1]) * 20.0
    assert last_reported >= 3.0
    deadline = time.monotonic() + 30  # the orphaned writer finishes on its own
    while time.monotonic() < deadline:
        messages, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"})
        if complete:
            break
        time.sleep(0.2)
    assert complete
    times = np.array([t for _, t, _, _ in messages])
    recovered = (times.max() - times.min()) / 1e9
    print(f"killed after {last_reported:.2f} s reported; {recovered:.2f} s recovered")
    assert recovered >= last_reported - 0.5
    assert np.all(np.diff(times) > 0) and len(times) >= 250 * (last_reported - 0.5)
    assert (out / "can.log").stat().st_size > 0


def test_sim_writes_can_log_video_and_mcap(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["sim", "--duration-s", "2.5", "--no-baseline", "--out", str(out)]) == 0
    capsys.readouterr()
    frames = list(can.LogReader(str(out / "can.log")))
    ids = {f.arbitration_id for f in frames}
    assert 0x80 in ids  # SYNC
    assert {0x201, 0x181} <= ids  # node 1's RPDO1 and TPDO1: both directions
    stamps = np.array([f.timestamp for f in frames])
    assert np.all(np.diff(stamps) >= 0)
    assert 2.3 < stamps[-1] - stamps[0] < 2.6  # the run's clock, not the wall's
    syncs = sum(f.arbitration_id == 0x80 for f in frames)
    assert 625 <= syncs <= 625 + 100  # the loop's, after those of the enable sequence
    # python-can's player replays it
    played = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c",
                             "endoservo-replay-test", "--ignore-timestamps",
                             str(out / "can.log")], capture_output=True, timeout=120)
    assert played.returncode == 0, played.stderr.decode()
    video = cv2.VideoCapture(str(out / "annotated.mp4"))
    assert video.isOpened()
    count = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = video.read()
    assert ok and first.shape == (576, 720, 3)
    estimates, complete = read_messages(out / "telemetry.mcap", {"/left/estimate"})
    assert complete and count == len(estimates) > 60


def test_no_record_writes_the_report_but_no_recording(tmp_path, capsys):
    out = tmp_path / "fast"
    assert main(["sim", "--camera", "points", "--duration-s", "1", "--no-baseline",
                 "--no-record", "--out", str(out)]) == 0
    capsys.readouterr()
    assert (out / "report.html").is_file() and (out / "report.json").is_file()
    assert not any((out / n).exists() for n in ("telemetry.mcap", "can.log", "annotated.mp4"))
