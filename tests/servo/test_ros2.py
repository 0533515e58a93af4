"""The controller as a ROS 2 peer: a second process, a Cyclone DDS participant with its own
definitions of the ROS 2 messages (`ros2_master.py`), commands ``sim --realtime --ros2`` and
reads its joint states, estimates and states."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from servo.record.cdr import encode, header
from servo.record.telemetry import read_messages
from servo.ros2 import messages as m
from servo.ros2.peer import cyclone_config
from tests.drivers.test_hil import hil  # noqa: F401  (the server + drives-sim fixture)

MASTER = Path(__file__).with_name("ros2_master.py")


def _master(domain: int, seconds: float, offset_m: float, garbage: bool = False,
            start_m=None):
    env = {**os.environ, "CYCLONEDDS_URI": cyclone_config(False)}
    return subprocess.Popen(
        [sys.executable, str(MASTER), str(domain), "left", str(seconds), str(offset_m),
         "garbage" if garbage else "clean"]
        + ([",".join(f"{v:.9f}" for v in start_m)] if start_m is not None else []),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _delivered(heard: dict, recording: Path) -> tuple[int, int]:
    """The joint states the peer heard, and those the run recorded in the same span (the
    loop's own cycles: a late cycle is no lost message)."""
    stamps = heard["joint_stamps"]
    lo, hi = min(stamps), max(stamps)
    demand, _ = read_messages(recording, {"/joints/actual"})
    sent = sum(lo - 1e-6 <= ns / 1e9 <= hi + 1e-6 for _, ns, _, _ in demand)
    return len(stamps), sent


def _exits_as_configured(frames: dict, config_path: Path) -> None:
    """Each channel exit's transform (heard on ``/tf_static`` or recorded) is the config's
    ``T_cam_exit``, in metres, below the optical frame."""
    from scipy.spatial.transform import Rotation

    from servo.config import load_config

    config = load_config(config_path)
    assert sorted(frames) == sorted(f"{g.name}_channel_exit" for g in config.instruments)
    for g in config.instruments:
        f = frames[f"{g.name}_channel_exit"]
        assert f["parent"] == "endoscope_optical"
        np.testing.assert_allclose(f["translation_m"], g.T_cam_exit[:3, 3] * 1e-3, atol=1e-12)
        R = Rotation.from_quat(f["rotation_xyzw"]).as_matrix()
        np.testing.assert_allclose(R, g.T_cam_exit[:3, :3], atol=1e-9)


def _recorded_exits(recording: Path) -> dict:
    from servo.record.cdr import decode

    msgs, _ = read_messages(recording, {"/tf_static"})
    assert len(msgs) == 1
    tf = decode("tf2_msgs/msg/TFMessage", msgs[0][2])
    return {t.child_frame_id: {
        "parent": t.header.frame_id,
        "translation_m": [t.transform.translation.x, t.transform.translation.y,
                          t.transform.translation.z],
        "rotation_xyzw": [t.transform.rotation.x, t.transform.rotation.y,
                          t.transform.rotation.z, t.transform.rotation.w]}
        for t in tf.transforms}


def _sim(out: Path, domain: int, seconds: float):
    config = out.parent / "ros2.toml"
    configs = Path(__file__).parents[2] / "configs"
    base = (configs / "sim-ideal.toml").read_text().replace(
        'eds = "drives/', f'eds = "{configs}/drives/')
    config.write_text(base + f"\n[ros2]\ndomain_id = {domain}\n")
    return subprocess.Popen(
        [sys.executable, "-m", "servo.app.cli", "sim", "--realtime", "--teleop", "ros2",
         "--camera", "points", "--duration-s", str(seconds), "--no-baseline",
         "--config", str(config), "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("garbage", [False, True], ids=["clean", "with garbage"])
def test_a_ros2_master_moves_the_tip_and_hears_the_joints(tmp_path, garbage):
    domain = 37 + garbage
    sim = _sim(tmp_path / "out", domain, 12.0)
    master = _master(domain, 6.0, 0.003, garbage)
    heard_out, master_err = master.communicate(timeout=120)
    sim_out, sim_err = sim.communicate(timeout=120)
    assert master.returncode == 0, master_err[-2000:]
    assert sim.returncode == 0, sim_err[-2000:]
    heard = json.loads(heard_out.strip().splitlines()[-1])
    assert "error" not in heard, (heard, sim_out[-1500:])
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    # the joint states: ROS's names and units (the insertion in m), at the control rate
    assert heard["names"][:3] == ["left/insertion", "left/roll", "left/bending"]
    assert 0.005 < heard["last_joints"][0] < 0.1  # metres
    got, sent = _delivered(heard, tmp_path / "out" / "telemetry.mcap")
    assert got >= 0.95 * sent and heard["joint_span_s"] > 5.0, (got, sent, rep["ros2"])
    assert heard["frame"] == "endoscope_optical"
    assert heard["estimates"] > 100 and 0 < heard["covariance_m2"][0] < 1e-6  # m², < 1 mm σ
    assert heard["states"][-1] == "servoing"
    _exits_as_configured(heard["tf_static"], tmp_path / "ros2.toml")
    _exits_as_configured(_recorded_exits(tmp_path / "out" / "telemetry.mcap"),
                         tmp_path / "ros2.toml")
    # the tip went where the master said, 3 mm along x (metres on the wire, mm inside)
    counters = rep["teleop"]
    assert counters["accepted"] >= 0.9 * heard["sent"]
    tip = np.array(heard["tip_true_m"])
    assert np.linalg.norm(tip - np.array(heard["goal_m"])) < 0.5e-3, (tip, heard["goal_m"])
    if garbage:  # NaN dropped, out of the workspace clamped, the stale stamp out of order
        assert counters["non_finite"] >= heard["sent"] // 10 - 1
        assert counters["clamped"] >= heard["sent"] // 10 - 1
        assert counters["out_of_order"] >= heard["sent"] // 10 - 1
    assert rep["ros2"]["dropped"] == 0 and rep["ros2"]["error"] is None


def test_the_messages_are_the_ros2_reference_encoders_bytes():
    ns = 1_766_000_000_123_456_789
    joints = m.JointState(m.Header(m.time_of(ns), ""), ["a/insertion", "a/roll"], [0.01, 0.2])
    assert joints.serialize() == encode("sensor_msgs/msg/JointState", {
        "header": header(ns, ""), "name": ["a/insertion", "a/roll"], "position": [0.01, 0.2]})
    cov = [float(k) for k in range(36)]
    pose = m.PoseWithCovarianceStamped(m.Header(m.time_of(ns), "endoscope_optical"),
                                       m.PoseWithCovariance(m.Pose(m.Point(1, 2, 3)), cov))
    assert pose.serialize() == encode("geometry_msgs/msg/PoseWithCovarianceStamped", {
        "header": header(ns, "endoscope_optical"),
        "pose": {"pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0},
                          "orientation": {"w": 1.0}}, "covariance": cov}})
    image = m.CompressedImage(m.Header(m.time_of(5), "c"), "jpeg", b"\xff\xd8\x00")
    assert image.serialize() == encode("sensor_msgs/msg/CompressedImage", {
        "header": header(5, "c"), "format": "jpeg", "data": b"\xff\xd8\x00"})
    assert m.String("hold").serialize() == encode("std_msgs/msg/String", {"data": "hold"})
    tf = m.TFMessage([m.TransformStamped(
        m.Header(m.time_of(ns), "endoscope_optical"), "left_channel_exit",
        m.Transform(m.Vector3(0.001, -0.002, 0.003), m.Quaternion(0.1, 0.2, 0.3, 0.927)))])
    assert tf.serialize() == encode("tf2_msgs/msg/TFMessage", {"transforms": [{
        "header": header(ns, "endoscope_optical"), "child_frame_id": "left_channel_exit",
        "transform": {"translation": {"x": 0.001, "y": -0.002, "z": 0.003},
                      "rotation": {"x": 0.1, "y": 0.2, "z": 0.3, "w": 0.927}}}]})
    assert m.ros_type(m.TwistStamped) == "geometry_msgs/msg/TwistStamped"
    assert m.JointState.__idl_typename__ == "sensor_msgs::msg::dds_::JointState_"


def test_run_is_a_ros2_peer_over_the_hil_bus(hil, tmp_path):  # noqa: F811
    """``run --ros2 --teleop ros2`` against drives-sim over the remote bus: the master's
    command makes the model's tip go there (no camera here), the joint states arrive."""
    from estimator import InstrumentModel
    from servo.config import load_config

    config, group, proc = hil
    path = next(p for p in tmp_path.iterdir() if p.suffix == ".toml")
    with open(path, "a") as f:
        f.write("\n[ros2]\ndomain_id = 39\n")
    model = InstrumentModel(load_config(path).instruments[0])
    start = model.tip(np.asarray(config.sim.initial_q, float)) * 1e-3
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "run", "--config", str(path),
                            "--duration-s", "10", "--teleop", "ros2", "--out", str(out)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    master = _master(39, 5.0, 0.003, start_m=start)
    heard_out, master_err = master.communicate(timeout=120)
    _, run_err = run.communicate(timeout=120)
    assert master.returncode == 0 and run.returncode == 0, (master_err[-1500:], run_err[-1500:])
    heard = json.loads(heard_out.strip().splitlines()[-1])
    assert "error" not in heard, heard
    rep = json.loads((out / "report.json").read_text())
    got, sent = _delivered(heard, out / "telemetry.mcap")
    assert got >= 0.95 * sent, (got, sent, rep["ros2"], rep["loop"]["overruns"])
    assert rep["teleop"]["accepted"] >= 0.9 * heard["sent"]
    assert heard["states"][-1] == "servoing" and rep["ros2"]["error"] is None
    assert rep["model_tip_vs_target_mm"]["median"] < 0.5
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0


def test_ros2_needs_real_time_and_the_recording(tmp_path, capsys):
    from servo.app.cli import main

    assert main(["sim", "--camera", "points", "--ros2", "--out", str(tmp_path)]) == 2
    assert "--ros2 needs --realtime" in capsys.readouterr().err
    assert main(["sim", "--realtime", "--no-record", "--camera", "points", "--ros2",
                 "--out", str(tmp_path)]) == 2
    assert "--ros2 publishes the recording's telemetry: not with --no-record" in \
        capsys.readouterr().err
