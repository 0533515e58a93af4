"""``endoservo score``: the figures from hand-made files whose answers are known."""

import csv
import json

import numpy as np
import pytest

from servo.app.cli import main
from servo.app.score import score_files


def _write(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def _foreign_truth(path, tips, visible, areas):
    """One instrument, the other renderers' format (Cx_mm..., *_visible, *_area_px)."""
    header = ["frame", "time_s", "Cx_mm", "Cy_mm", "Cz_mm", "A_visible", "B_visible",
              "C_visible", "A_area_px", "B_area_px", "C_area_px"]
    rows = [[k, k / 30, *tip, *(int(v),) * 3, *(a,) * 3]
            for k, (tip, v, a) in enumerate(zip(tips, visible, areas, strict=True))]
    return _write(path, header, rows)


def test_figures_of_a_known_sequence(tmp_path, capsys):
    tips = np.array([[0.0, 0.0, 50.0]] * 6)
    # frame 0-2 every band in view; 3 a band hidden; 4 every band but C's area too small;
    # 5 in view
    truth = _foreign_truth(tmp_path / "truth.csv", tips, [1, 1, 1, 0, 1, 1],
                           [100, 100, 100, 100, 10, 100])
    header = ["frame", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm", "tip_std_x_mm",
              "tip_std_y_mm", "tip_std_z_mm"]
    rows = [[0, 1, 0.3, 0.0, 50.0, 0.2, 0.2, 0.2],     # 0.3 mm off in x: 1.5 sigma
            [1, 1, 0.0, -0.4, 50.0, 0.2, 0.2, 0.2],    # 0.4 mm in y: 2 sigma, just within
            [2, 0, 9.0, 9.0, 9.0, 0.2, 0.2, 0.2],      # invalid: not scored
            [3, 1, 0.0, 0.0, 56.0, 1.0, 1.0, 1.0],     # 6 mm off, valid: confidently wrong
            [5, 1, "nan", 0.0, 50.0, 0.2, 0.2, 0.2],   # valid but no tip: invalid
            [5, 1, 0.0, 0.0, 48.9, 0.5, 0.5, 0.5],     # the last row of a frame counts
            [9, 1, 0.0, 0.0, 50.0, 0.2, 0.2, 0.2]]     # a frame the truth lacks
    est = _write(tmp_path / "est.csv", header, rows)
    r = score_files(truth, est, min_area_px=15)
    assert r["min_area_px"] == 15 and r["covariance"] == "per axis"
    (s,) = r["instruments"].values()
    assert s["frames_truth"] == 6 and s["frames_with_estimate"] == 5
    assert s["frames_not_in_truth"] == 1 and s["frames_valid"] == 4
    assert s["frames_every_band_visible"] == 4  # 0, 1, 2, 5 (4: an area below 15 px)
    assert s["valid_share_every_band_visible"] == pytest.approx(3 / 4)
    assert s["valid_share_elsewhere"] == pytest.approx(1 / 2)  # 3 valid, 4 missing
    errors = np.array([[0.3, 0, 0], [0, -0.4, 0], [0, 0, 6.0], [0, 0, -1.1]])
    assert s["error_mm"]["z"]["rms"] == pytest.approx(np.sqrt(37.21 / 4))
    assert s["error_mm"]["z"]["max"] == pytest.approx(6.0)
    assert s["error_mm"]["3d"]["median"] == pytest.approx(np.median([0.3, 0.4, 6.0, 1.1]))
    assert s["worst_axis_rms_mm"] == pytest.approx(np.sqrt(37.21 / 4))
    assert s["frames_valid_but_wrong"] == 1
    c = s["consistency"]
    sig2 = np.array([0.04, 0.04, 1.0, 0.25])
    nees = (errors ** 2).sum(1) / sig2
    assert c["frames"] == 4 and c["nees_mean"] == pytest.approx(nees.mean())
    assert c["within_2_sigma"]["x"] == 1.0 and c["within_2_sigma"]["y"] == 1.0
    assert c["within_2_sigma"]["z"] == pytest.approx(2 / 4)  # 6 mm at 1, 1.1 mm at 0.5
    assert main(["score", "--truth", str(truth), "--est", str(est), "--min-area-px", "15",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["instruments"]["instrument"]["frames_valid_but_wrong"] == 1
    assert main(["score", "--truth", str(truth), "--est", str(est)]) == 0
    text = capsys.readouterr().out
    assert "valid but more than 5 mm wrong: 1" in text and "NEES mean" in text


def _own_truth(path, names, frames=4):
    """The project's format: an instrument column, C_x_mm..., no areas."""
    header = ["frame", "time_s", "instrument", "C_x_mm", "C_y_mm", "C_z_mm",
              "A_visible", "B_visible", "C_visible"]
    rows = [[k, k / 30, n, i, 0.0, 40.0, 1, 1, 1] for k in range(frames)
            for i, n in enumerate(names)]
    return _write(path, header, rows)


def test_instruments_paired_by_name_and_a_full_covariance(tmp_path):
    truth = _own_truth(tmp_path / "truth.csv", ["left", "right"])
    header = ["frame", "instrument", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm",
              "tip_std_x_mm", "tip_std_y_mm", "tip_std_z_mm", "tip_cov_xy_mm2",
              "tip_cov_xz_mm2", "tip_cov_yz_mm2"]
    # right 0.2 mm off along x+y at std 0.2: with a correlation of 0.9 along that direction
    # its NEES is 0.08 / (0.04 * 1.9) = 1.05; left exact
    rows = [[k, n, 1, i + (0.2 if n == "right" else 0), 0.2 if n == "right" else 0, 40.0,
             0.2, 0.2, 0.2, 0.036, 0, 0] for k in range(4)
            for i, n in enumerate(["left", "right"])]
    est = _write(tmp_path / "est.csv", header, rows)
    r = score_files(truth, est)
    assert r["min_area_px"] is None and r["covariance"] == "full"
    assert r["instruments"]["left"]["error_mm"]["3d"]["max"] == pytest.approx(0.0)
    right = r["instruments"]["right"]
    assert right["error_mm"]["3d"]["rms"] == pytest.approx(0.2 * np.sqrt(2))
    assert right["consistency"]["nees_mean"] == pytest.approx(0.08 / (0.04 * 1.9))
    one = score_files(truth, est, instrument="right")
    assert list(one["instruments"]) == ["right"]


def test_one_side_without_names(tmp_path):
    truth = _own_truth(tmp_path / "truth.csv", ["left", "right"])
    est = _write(tmp_path / "est.csv", ["frame", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm"],
                 [[k, 1, 1.0, 0.0, 40.0] for k in range(4)])
    with pytest.raises(ValueError, match="--instrument"):
        score_files(truth, est)
    s = score_files(truth, est, instrument="right")["instruments"]["right"]
    assert s["error_mm"]["3d"]["max"] == pytest.approx(0.0) and "consistency" not in s


@pytest.mark.parametrize(("truth_rows", "est_rows", "message"), [
    (None, [["frame", "valid", "tip_x_mm"], [0, 1, 0]], "needs the columns tip_y_mm"),
    ([["frame", "Cx_mm", "Cy_mm"], [0, 0, 0]], None, "tip's columns"),
    ([["frame", "Cx_mm", "Cy_mm", "Cz_mm"], [0, 0, 0, 0]], None, "A_visible"),
    (None, [["frame", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm"], ["one", 1, 0, 0, 0]],
     "line 2: frame 'one'"),
    ([], None, "empty truth"),
])
def test_bad_files_are_one_line_and_exit_2(tmp_path, capsys, truth_rows, est_rows, message):
    truth = _foreign_truth(tmp_path / "truth.csv", [[0, 0, 50]], [1], [100])
    est = _write(tmp_path / "est.csv", ["frame", "valid", "tip_x_mm", "tip_y_mm", "tip_z_mm"],
                 [[0, 1, 0, 0, 50]])
    if truth_rows is not None:
        truth.write_text("\n".join(",".join(map(str, r)) for r in truth_rows))
    if est_rows is not None:
        est.write_text("\n".join(",".join(map(str, r)) for r in est_rows))
    assert main(["score", "--truth", str(truth), "--est", str(est)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_missing_file(tmp_path, capsys):
    truth = _foreign_truth(tmp_path / "truth.csv", [[0, 0, 50]], [1], [100])
    assert main(["score", "--truth", str(truth), "--est", str(tmp_path / "none.csv")]) == 2
    assert "unreadable estimate file" in capsys.readouterr().err
