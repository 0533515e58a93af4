"""The scripts of docs/examples run as a user runs them, and say what they promise."""

import re
import subprocess
import sys

from tests.conftest import ROOT

EXAMPLES = ROOT / "docs" / "examples"


def _run(*args: str) -> str:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_the_controller_on_the_mock_bus_follows_its_circle():
    out = _run(str(EXAMPLES / "controller_on_mock_bus.py"), "1")
    rows = re.findall(r"^(\w+): (\w+), model tip vs target: median ([\d.]+) mm over (\d+) "
                      r"cycles$", out, re.M)
    assert [(n, s, c) for n, s, _, c in rows] == [("left", "servoing", "250"),
                                                  ("right", "servoing", "250")]
    assert all(float(m) < 0.05 for _, _, m, _ in rows)


def test_a_rendered_folder_is_estimated_frame_by_frame(tmp_path):
    _run("-m", "servo.app.cli", "render", "--out", str(tmp_path), "--frames", "3", "-q")
    out = _run(str(EXAMPLES / "estimate_folder.py"), str(tmp_path))
    rows = re.findall(r"^frame (\d) (left|right): ([^,]+), tip \(", out, re.M)
    assert len(rows) == 6 and {r[0] for r in rows} == {"0", "1", "2"}
    assert sum(r[2] == "valid" for r in rows) >= 3


def test_a_recording_is_read_back(tmp_path):
    _run("-m", "servo.app.cli", "sim", "--camera", "points", "--duration-s", "1",
         "--no-baseline", "--out", str(tmp_path), "-q")
    out = _run(str(EXAMPLES / "read_recording.py"), str(tmp_path / "telemetry.mcap"))
    assert "complete" in out.splitlines()[0]
    assert re.search(r"^  /joints/demand\s+250$", out, re.M)
    assert "first /joints/demand: ['left/insertion', 'left/roll', 'left/bending'," in out
