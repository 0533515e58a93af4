"""``endoservo report``: plots and HTML regenerated from a run folder's files alone."""

import json
import math

import cv2
import numpy as np
import pytest

from servo.app.cli import main
from servo.report.page import ReportError, load_run, write_report
from servo.report.plots import state_timeline, time_ticks


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["sim", "--duration-s", "5", "--out", str(out)]) == 0
    return out


def test_report_regenerates_every_figure_and_the_summary(run_dir, capsys):
    made = ["tip_left.png", "tip_right.png", "joints_left.png", "joints_right.png",
            "states.png", "view.png", "report.html"]
    before = {n: (run_dir / n).read_bytes() for n in made}
    for n in made:
        (run_dir / n).unlink()
    assert main(["report", str(run_dir)]) == 0
    assert "report.html" in capsys.readouterr().out
    for n in made:
        assert (run_dir / n).read_bytes() == before[n] or n in ("view.png",), n
    sheet = cv2.imread(str(run_dir / "joints_left.png"))
    assert sheet.shape == (3 * 320, 900, 3)  # insertion, roll, bending
    page = (run_dir / "report.html").read_text()
    rep = json.loads((run_dir / "report.json").read_text())
    left = rep["instruments"][0]
    assert f"<td>left</td><td>{left['tracking_rms_mm']['3d']:.3f}</td>" in page
    for n in made[:-1]:
        assert f'src="{n}"' in page
    assert 'href="telemetry.mcap"' in page and 'href="can.log"' in page


def test_run_data_reads_back_what_sim_wrote(run_dir):
    data, rep = load_run(run_dir)
    assert data.names == ["left", "right"]
    assert len(data.t) == 1250 and np.all(np.diff(data.t) > 0)
    assert np.all(data.state[-1] == data.state[-1, 0])  # both servoing at the end
    est_t, valid, xyz = data.estimates["left"]
    assert valid.mean() > 0.9 and xyz.shape == (len(est_t), 3)
    # the true joints lag the motors by the backlash: never equal while moving
    moving = np.abs(np.diff(data.motor[:, 0, 0])) > 1e-4
    assert np.abs(data.motor[1:, 0, 0] - data.true_q[1:, 0, 0])[moving].max() > 0.2


def test_report_refuses_what_is_not_a_run(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no report.json" in err[0]
    (tmp_path / "report.json").write_text("{")
    (tmp_path / "telemetry.csv").write_text("t_s,instrument\n")
    (tmp_path / "estimates.csv").write_text("")
    with pytest.raises(ReportError, match="not JSON"):
        write_report(tmp_path)


def test_time_ticks_are_round_and_cover_the_span():
    assert time_ticks(0, 8).tolist() == list(range(9))
    assert time_ticks(0, 23.2).tolist() == [0, 5, 10, 15, 20]
    ticks = time_ticks(0.5, 1.7)
    assert math.isclose(ticks[0], 0.6) and math.isclose(ticks[-1], 1.6)


def test_state_timeline_colours_each_state(tmp_path):
    t = np.linspace(0, 10, 101)
    codes = np.zeros((101, 1), int)
    codes[50:] = 3  # servoing from 5 s
    img = state_timeline(t, codes, ["left"], ["disabled", "enabling", "hold", "servoing",
                                              "fault"])
    row = img[30 + 10]
    early, late = row[90 + 100], row[90 + 700]
    assert tuple(early) == (170, 170, 170) and tuple(late) == (70, 170, 70)


def test_a_killed_run_is_reported_from_its_recording_marked_incomplete(run_dir, tmp_path,
                                                                        capsys):
    killed = tmp_path / "killed"
    killed.mkdir()
    data = (run_dir / "telemetry.mcap").read_bytes()
    (killed / "telemetry.mcap").write_bytes(data[: int(0.7 * len(data))])  # no report.json
    assert main(["report", str(killed)]) == 0
    page = (killed / "report.html").read_text()
    assert "Incomplete run" in page and "cut short" in page
    assert (killed / "tip_left.png").is_file()
