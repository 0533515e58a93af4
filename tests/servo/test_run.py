"""``endoservo run`` against ``endoservo drives-sim`` in another process, real time."""

import json
import signal
import subprocess
import sys

import can

from servo.app.telemetry import read_messages
from tests.drivers.test_hil import hil  # noqa: F401  (the server + drives-sim fixture)


def test_run_follows_the_script_in_real_time(hil, tmp_path):  # noqa: F811
    config, group, proc = hil
    path = next(p for p in tmp_path.iterdir() if p.suffix == ".toml")
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "servo.app.cli", "run", "--config", str(path),
                           "--duration-s", "3", "--out", str(out)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["faults"] == [] and rep["missed_feedback"] == 0
    assert rep["loop"]["cycles"] == 750
    assert rep["loop"]["jitter_us"]["median"] < 1000  # real time, on its deadlines
    assert rep["model_tip_vs_target_mm"]["median"] < 0.5
    assert set(rep["states"].values()) == {"servoing"}
    # the telemetry and the CAN log of the real-time path
    demand, complete = read_messages(out / "telemetry.mcap", {"/joints/demand"})
    assert complete and len(demand) == 750
    frames = list(can.LogReader(str(out / "can.log")))
    assert sum(f.arbitration_id == 0x80 for f in frames) >= 750  # every SYNC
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
    logs, _ = read_messages(tmp_path / "r" / "telemetry.mcap", {"/rosout"})
    assert any(b"feedback TPDOs missing" in data for _, _, data, _ in logs)
