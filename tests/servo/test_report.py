"""``endoservo report``: plots and HTML regenerated from a run folder's files alone."""

import html
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from servo.app.cli import main
from servo.report.page import ReportError, load_run, write_report
from servo.report.plots import shaded_intervals, with_gaps


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["sim", "--duration-s", "5", "--out", str(out)]) == 0
    return out


def test_report_regenerates_every_figure_and_the_summary(run_dir, capsys):
    made = ["tip_left.png", "tip_right.png", "joints_left.png", "joints_right.png",
            "tip_left.svg", "joints_right.svg", "view.png",
            "report.html"]
    before = {n: (run_dir / n).read_bytes() for n in made}
    for n in made:
        (run_dir / n).unlink()
    assert main(["report", str(run_dir)]) == 0
    assert "report.html" in capsys.readouterr().out
    for n in made:  # the same bytes: nothing in them but the run
        assert (run_dir / n).read_bytes() == before[n] or n in ("view.png",), n
    sheet = cv2.imread(str(run_dir / "joints_left.png"))
    assert sheet.shape[1] == 900 and sheet.shape[0] > 3 * 200  # insertion, roll, bending
    svg = (run_dir / "tip_left.svg").read_text()
    assert svg.startswith("<?xml") and "tip z" in svg and "tracking error" in svg
    page = (run_dir / "report.html").read_text()
    rep = json.loads((run_dir / "report.json").read_text())
    left = rep["instruments"][0]
    assert f"<td>left</td><td>{left['tracking_rms_mm']['3d']:.3f}</td>" in page
    # one file to mail: every picture inside it, none by reference
    import base64

    for n in ("tip_left.png", "joints_right.png", "view.png"):
        inline = "data:image/png;base64," + base64.b64encode((run_dir / n).read_bytes()).decode()
        assert f'src="{inline}"' in page, n
    assert 'src="tip_left.png"' not in page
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


def test_a_curve_breaks_where_there_is_no_data():
    t = np.array([0.0, 0.033, 0.066, 0.5, 0.533, 2.0])
    x, y = with_gaps(t, np.arange(6.0), 0.1)
    # a NaN wherever the next sample is more than 0.1 s later: three pieces, none joined
    assert np.isnan(x).sum() == 2 and np.isnan(y).sum() == 2
    pieces = [p for p in np.split(y, np.flatnonzero(np.isnan(y))) if np.isfinite(p).any()]
    assert [p[np.isfinite(p)].tolist() for p in pieces] == [[0, 1, 2], [3, 4], [5]]


def test_hold_and_fault_are_the_shaded_stretches():
    states = ["disabled", "enabling", "hold", "servoing", "fault"]
    t = np.arange(10.0)
    codes = np.array([0, 1, 2, 2, 3, 3, 2, 3, 4, 4])
    assert shaded_intervals(t, codes, states) == [(2.0, 4.0, "hold"), (6.0, 7.0, "hold"),
                                                  (8.0, 9.0, "fault")]
    assert shaded_intervals(t, np.full(10, 3), states) == []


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


def test_a_long_curve_is_drawn_from_fewer_points_and_keeps_every_gap():
    from servo.report.plots import decimated

    t = np.arange(6000) * 0.004
    y = np.sin(t)
    y[2001] = np.nan  # one sample without data
    x, yd = decimated(t, y, most=1500)
    assert len(x) <= 1501 and x[0] == 0.0 and x[-1] <= t[-1]
    assert np.isnan(yd).sum() == 1 and abs(x[np.isnan(yd)][0] - 2000 * 0.004) < 0.02
    finite = np.isfinite(yd)
    np.testing.assert_allclose(yd[finite], np.sin(x[finite]))
    short_t, short_y = decimated(t[:100], y[:100])
    assert short_t is not None and len(short_t) == 100


# -- the report in a real browser ----------------------------------------------------------
# Debian's chromium, headless: `apt-get install chromium` (CI installs it and sets
# ENDOSERVO_BROWSER=required, so that a missing browser fails there instead of skipping).
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
_CHECK = """<script>
addEventListener("load", () => {
  const images = [...document.images].map(i => ({alt: i.alt, complete: i.complete,
                                                  width: i.naturalWidth, height: i.naturalHeight}));
  const table = document.querySelector("table");
  const rows = table ? [...table.rows].map(r => [...r.cells].map(c => c.textContent)) : null;
  const fetched = performance.getEntriesByType("resource").map(r => r.name);
  const out = document.createElement("pre");
  out.id = "browser-check";
  out.textContent = JSON.stringify({images, rows, fetched, title: document.title});
  document.body.appendChild(out);
});
</script>"""


def _in_chromium(page: Path, work: Path) -> dict:
    """What headless Chromium made of ``page``: its images as decoded, the figures table's
    cells, what it fetched. The page is opened as it is, with a script added at the end that
    writes those into the DOM once everything has loaded; the DOM is read back."""
    if CHROMIUM is None:
        if os.environ.get("ENDOSERVO_BROWSER") == "required":
            pytest.fail("ENDOSERVO_BROWSER=required but no chromium on PATH")
        # a system package, not a Python one: a developer's machine may lack it; CI
        # installs it and requires the test (above), so there it never skips
        pytest.skip("the report's browser test needs Debian's chromium, not on PATH here "
                    "(apt-get install chromium; CI installs it and sets "
                    "ENDOSERVO_BROWSER=required)")
    checked = work / "checked.html"
    checked.write_text(page.read_text().replace("</body>", _CHECK + "</body>"))
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
           "--no-first-run", "--disable-background-networking", "--disable-component-update",
           "--disable-sync", f"--user-data-dir={work / 'profile'}",
           "--virtual-time-budget=10000", "--dump-dom", checked.as_uri()]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    found = re.search(r'<pre id="browser-check">(.*?)</pre>', done.stdout, re.S)
    assert found, f"chromium gave no result (exit {done.returncode}): {done.stderr[-800:]}"
    return json.loads(html.unescape(found.group(1)))


def test_the_report_opens_in_a_browser_every_picture_decoded(run_dir, tmp_path):
    seen = _in_chromium(run_dir / "report.html", tmp_path)
    assert seen["title"] == "endoservo run"
    names = [i["alt"] for i in seen["images"]]
    assert names == ["view", "tip_left", "joints_left", "tip_right", "joints_right"]
    for image in seen["images"]:
        png = cv2.imread(str(run_dir / f"{image['alt']}.png"))
        # decoded by the browser, at the size the file has
        assert image["complete"] and (image["height"], image["width"]) == png.shape[:2], image
    assert seen["fetched"] == []  # one file: nothing loaded from beside it
    rows = seen["rows"]
    assert rows[0][:3] == ["instrument", "tracking RMS 3d [mm]", "open loop 3d [mm]"]
    rep = json.loads((run_dir / "report.json").read_text())
    for row, x in zip(rows[1:], rep["instruments"], strict=True):
        assert row[0] == x["name"] and float(row[1]) == pytest.approx(
            x["tracking_rms_mm"]["3d"], abs=5e-4)


def test_the_browser_check_sees_a_broken_picture(run_dir, tmp_path):
    """The check above can fail: a picture whose data is cut is not decoded."""
    page = (run_dir / "report.html").read_text()
    start = page.index("data:image/png;base64,") + len("data:image/png;base64,")
    broken = tmp_path / "broken.html"
    broken.write_text(page[:start] + page[start + 4000:])
    seen = _in_chromium(broken, tmp_path)
    assert seen["images"][0]["width"] == 0
    assert all(i["width"] > 0 for i in seen["images"][1:])
