"""``endoservo run`` against ``endoservo drives-sim`` in another process, real time."""

import csv
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drivers.can.bus import RemoteServer
from servo.record.telemetry import read_messages
from tests.conftest import ROOT
from tests.drivers.test_hil import (
    hil,  # noqa: F401  (the server + drives-sim fixture)
    hil_config,
)


def test_run_follows_the_script_in_real_time(hil, tmp_path, host_stalls):  # noqa: F811
    config, group, proc = hil
    path = next(p for p in tmp_path.iterdir() if p.suffix == ".toml")
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config", str(path),
                           "--duration-s", "3", "--out", str(out)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    rep = json.loads((out / "report.json").read_text())
    # as in test_hil: a late cycle is counted and tolerated, a fault would not be; beyond
    # three, each must have a stall of the whole machine (15 ms or more) to answer for it
    long_stalls = sum(b - a >= 0.015 for a, b in host_stalls.stop())
    late_cycles = rep["missed_feedback"] / len(config.drives)
    assert rep["faults"] == [] and late_cycles <= 3 + long_stalls, (rep["missed_feedback"],
                                                                    host_stalls.intervals)
    assert rep["loop"]["cycles"] == 750
    assert rep["loop"]["jitter_us"]["median"] < 1000  # real time, on its deadlines
    # the cycle's parts, each timed, within its compute; the round trip outside it (it ran
    # while the loop slept), and the scheduling the config asked for (the fixture: none)
    loop = rep["loop"]
    parts = loop["phases_us"]
    assert set(parts) == {"feedback", "camera", "teleop", "station", "send"}
    assert all(0 <= p["median"] <= p["p99"] for p in parts.values())
    assert sum(p["median"] for p in parts.values()) <= 1.2 * loop["cycle_compute_us"]["p99"]
    assert parts["camera"]["median"] < 5  # no camera: nothing but the check
    assert 0 < loop["feedback_round_trip_us"]["median"] <= loop["feedback_round_trip_us"]["p99"]
    assert loop["scheduling"] == "ordinary"
    assert rep["smoothing_failures"] == {"left": 0, "right": 0}
    assert rep["model_tip_vs_target_mm"]["median"] < 0.5
    assert set(rep["states"].values()) == {"servoing"}
    # the telemetry of the real-time path (a CAN log only when the config asks for one)
    demand, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(demand) == 750
    assert not (out / "can.log").exists()
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0


def test_run_reports_a_fault_when_the_drives_die(hil, tmp_path):  # noqa: F811
    config, group, proc = hil
    path = next(p for p in tmp_path.iterdir() if p.suffix == ".toml")
    runner = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "run", "--config",
                               str(path), "--duration-s", "4", "--out", str(tmp_path / "r")],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert runner.stdout.readline().startswith("run: 6 drives enabled")
    proc.kill()
    out, err = runner.communicate(timeout=30)
    assert runner.returncode == 3
    assert "FAULT" in err and "feedback TPDOs missing" in err
    said = [re.search(r"node \d+: feedback TPDOs missing.*", ln).group(0)
            for ln in err.splitlines() if "feedback TPDOs missing" in ln]
    assert said and len(said) == len(set(said)), said  # each fault said once
    logs, _ = read_messages(tmp_path / "r" / "telemetry.mcap", {"/rosout"})
    assert any(b"feedback TPDOs missing" in data for _, _, data, _ in logs)


@pytest.fixture
def hil_camera(tmp_path):
    """drives-sim with its simulated endoscope streaming on loopback, and its truth.

    Four busy processes share this machine's two cores here (the remote-bus server, the
    drives with their renderer, the controller, its camera worker); as in the `hil`
    fixture, the heartbeat timeout is 500 ms: the test is about the camera, not bus timing."""
    path, config = hil_config(tmp_path, heartbeat_timeout_ms=500.0)
    assert config.can.heartbeat_timeout_ms == 500.0
    truth = tmp_path / "truth.csv"
    with RemoteServer(config.bus):
        proc = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "drives-sim",
                                 "--config", str(path), "--camera-port", "0", "--truth",
                                 str(truth)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            line = proc.stdout.readline()
            found = re.search(r"camera on (stream://127\.0\.0\.1:\d+)", line)
            assert found, (line, proc.stderr.read())
            yield path, found.group(1), truth, proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def test_run_closes_the_loop_on_the_streamed_camera(hil_camera, tmp_path):
    path, stream, truth, proc = hil_camera
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config", str(path),
                           "--duration-s", "5", "--camera", stream, "--out", str(out)],
                          capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr
    rep = json.loads((out / "report.json").read_text())
    cam = rep["camera"]
    print(cam)
    assert rep["camera_feedback"] and rep["faults"] == [] and cam["error"] is None
    assert cam["frames"] >= 100  # 30 fps for 5 s, less the start
    assert cam["estimates_valid_fraction"] >= 0.9
    assert cam["latency_ms"]["median"] > 0.0
    # what the latency must be: fresh enough that no estimate went stale (the supervisor's
    # estimate_timeout_s). Its figure is `bench hil`'s ("cam lat"): a bound on it here
    # failed on loaded clean machines (72 and 111 ms medians against 60)
    assert set(rep["states"].values()) == {"servoing"}  # estimates never went stale
    # the estimates against drives-sim's truth of the same frames
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=10)
    true_tip = {}
    with open(truth, newline="") as f:
        for r in csv.DictReader(f):
            true_tip[(int(r["frame"]), r["instrument"])] = np.array(
                [float(r["tip_x_mm"]), float(r["tip_y_mm"]), float(r["tip_z_mm"])])
    errors = []
    for name in ("left", "right"):
        for _, _, data, _ in read_messages(out / "telemetry.mcap", {f"/{name}/estimate"})[0]:
            e = json.loads(data)
            if e["valid"] and (e["frame"], name) in true_tip:
                errors.append(np.array(e["tip_mm"]) - true_tip[(e["frame"], name)])
    errors = np.array(errors)
    rms = np.sqrt(np.mean(errors ** 2, axis=0))
    print(f"{len(errors)} estimates against the truth: RMS {np.round(rms, 3)} mm")
    assert len(errors) >= 180 and np.all(rms < 1.0)
    # the report of a real-time run, from its recording
    from servo.report.page import load_run, write_report

    page = write_report(out).read_text()
    assert "Real time on remote:" in page and "% valid" in page
    for n in ("tip_left.png", "joints_right.png", "tip_left.svg"):
        assert (out / n).is_file()
    data, _ = load_run(out)
    assert abs(len(data.t) - 1250) <= 1 and np.isnan(data.tip).all()
    assert data.state[-1].tolist() == [3, 3]  # servoing at the end
    assert np.isfinite(data.target).all(axis=(1, 2)).mean() > 0.99


def test_run_refuses_a_camera_it_cannot_open(tmp_path, capsys):
    from servo.app.cli import main

    assert main(["run", "--config", str(ROOT / "configs" / "hil.toml"), "--camera",
                 "stream://127.0.0.1:1", "--duration-s", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot connect" in err[0]
    assert main(["run", "--config", str(ROOT / "configs" / "hil.toml"), "--camera",
                 "stream://192.0.2.1:5000", "--duration-s", "1"]) == 2
    assert "not a loopback address" in capsys.readouterr().err
    for latency in ("-1e9", "nan", "1e12"):  # refused before anything starts
        assert main(["run", "--config", str(ROOT / "configs" / "hil.toml"), "--camera",
                     str(tmp_path), f"--camera-latency-ms={latency}", "--duration-s",
                     "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--camera-latency-ms" in err[0], err


@pytest.fixture
def hil_parts(tmp_path, no_gc_pauses):
    """As the `hil` fixture, with the server given too: (config path, server, drives-sim)."""
    path, config = hil_config(tmp_path, heartbeat_timeout_ms=500.0)
    server = RemoteServer(config.bus).start()
    proc = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "drives-sim", "--config",
                             str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().startswith("drives-sim: 6 drives")
        yield path, server, proc
    finally:
        for p in (proc, server.process):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


def _run_until_killed(path, out, victim, duration_s=8):
    """``run`` for ``duration_s``; ``victim`` killed once the drives are enabled. Returns
    (exit code, seconds from the kill to the exit, stderr), the telemetry checked to be
    complete up to 0.2 s before the kill or later."""
    runner = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "run", "--config",
                               str(path), "--duration-s", str(duration_s), "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert runner.stdout.readline().startswith("run: 6 drives enabled")
        time.sleep(0.5)
        victim.kill()
        killed, killed_wall = time.monotonic(), time.time()
        _, err = runner.communicate(timeout=30)
        # the recording is complete and reaches the fault (its cycles stamped on the wall)
        demand, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"})
        assert complete and demand[-1][1] / 1e9 > killed_wall - 0.2
        return runner.returncode, time.monotonic() - killed, err
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()


def test_run_stops_soon_when_the_bus_server_dies(hil_parts, tmp_path):
    path, server, _ = hil_parts
    code, after_s, err = _run_until_killed(path, tmp_path / "r", server.process)
    assert code == 3, err[-2000:]
    assert after_s < 3.0, after_s  # the fault within the feedback timeouts, the exit 0.1 s on
    lines = err.splitlines()
    assert len(lines) < 40, lines[:40]  # each failure counted, reported at a bounded rate
    assert any("BUS_FAILED" in line or "bus" in line.lower() for line in lines), lines
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["faults"] and set(rep["states"].values()) == {"fault"}


def test_run_stops_within_a_second_of_the_drives_dying(hil_parts, tmp_path):
    path, _, proc = hil_parts
    code, after_s, err = _run_until_killed(path, tmp_path / "r", proc)
    assert code == 3, err[-2000:]
    # the fault after max_missed_feedback cycles of the feedback timeout, the exit soon after
    assert after_s < 2.0, after_s
    assert "feedback TPDOs missing" in err


@pytest.mark.parametrize("ahead_s, shape, said", [
    (1e6, (576, 720), "capture stamp"),  # stamps 1e6 s ahead
    (0.0, (240, 320), "320x240, the camera is 720x576")])  # another camera's frames
def test_a_camera_that_cannot_be_used_then_silent_holds_and_says_why(hil, tmp_path,  # noqa: F811
                                                                     ahead_s, shape, said):
    """Unusable frames for 2 s, then nothing: no frame is estimated (each dropped and
    counted), so no estimate keeps the feedback fresh, both instruments hold, and the run
    says why."""
    import socket
    import threading

    import cv2

    from drivers.camera.stream import encode_frame

    config, group, proc = hil
    path = next(p for p in tmp_path.iterdir() if p.suffix == ".toml")
    jpeg = cv2.imencode(".jpg", np.zeros((*shape, 3), np.uint8))[1].tobytes()
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    done = threading.Event()

    def serve():  # each connection in turn (``run`` tries the camera once before it starts)
        while not done.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            with conn:
                try:
                    t_end = time.monotonic() + 2.0
                    k = 0
                    while time.monotonic() < t_end:
                        conn.sendall(encode_frame(k, time.monotonic() + ahead_s, jpeg))
                        k += 1
                        time.sleep(1 / 30)
                    done.wait(20)  # silent, the connection open
                except OSError:
                    continue

    server = threading.Thread(target=serve, daemon=True)
    server.start()
    out = tmp_path / "r"
    try:
        ran = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config",
                              str(path), "--camera", f"stream://127.0.0.1:{port}",
                              "--duration-s", "4", "--out", str(out)], capture_output=True,
                             text=True, timeout=90)
    finally:
        done.set()
        listener.close()
    assert ran.returncode == 0, ran.stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["camera"]["frames"] == 0 and rep["camera"]["frames_dropped"] > 20
    assert set(rep["states"].values()) == {"hold"}
    assert set(rep["hold_reasons"].values()) == {"no valid estimate yet"}
    assert rep["camera"]["silences"] == 1
    assert said in ran.stderr and "no frame estimated" in ran.stderr


def test_drives_sim_exits_3_when_its_bus_server_dies(hil_parts):
    _, server, proc = hil_parts
    server.process.kill()
    assert proc.wait(timeout=20) == 3
    err = proc.stderr.read()
    assert "CAN bus failed" in err and "internal error" not in err, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_run_stops_the_drives_and_reports_when_signalled(hil_parts, tmp_path, sig):
    path, _, _ = hil_parts
    out = tmp_path / "r"
    runner = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "run", "--config",
                               str(path), "--duration-s", "8", "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert runner.stdout.readline().startswith("run: 6 drives enabled")
        time.sleep(0.5)
        runner.send_signal(sig)
        sent = time.monotonic()
        _, err = runner.communicate(timeout=30)
        after_s = time.monotonic() - sent
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
    assert runner.returncode == 130, err[-2000:]
    assert after_s < 2.0, after_s
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] and rep["faults"] == []
    demand, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"})
    assert complete and 0 < len(demand) < 8 * 250


def test_run_over_udp_multicast_between_processes(tmp_path, no_gc_pauses):
    """The other cross-process transport: python-can's udp_multicast, kept to 127.0.0.1,
    no server; drives-sim and run find each other by the group and the port."""
    path, _ = hil_config(tmp_path, heartbeat_timeout_ms=500.0, transport="udp_multicast")
    drives = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "drives-sim", "--config",
                               str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        assert drives.stdout.readline().startswith("drives-sim: 6 drives")
        out = tmp_path / "r"
        ran = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config",
                              str(path), "--duration-s", "3", "--out", str(out)],
                             capture_output=True, text=True, timeout=60)
        assert ran.returncode == 0, ran.stderr[-2000:]
        rep = json.loads((out / "report.json").read_text())
        assert rep["faults"] == [] and rep["loop"]["cycles"] == 750
        assert set(rep["states"].values()) == {"servoing"}
    finally:
        drives.send_signal(signal.SIGINT)
        try:
            drives.wait(timeout=10)
        except subprocess.TimeoutExpired:
            drives.kill()
