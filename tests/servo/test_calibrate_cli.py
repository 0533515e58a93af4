"""``endoservo render board|exit`` and ``endoservo calibrate camera|exit|markers``."""

import csv
import math
import tomllib

import numpy as np
import pytest

from servo.app.cli import main
from servo.config import default_config_path, parse_config
from tests.conftest import IDEAL_TOML


def merged(section_file, *keys):
    """The default config with ``keys`` replaced by those of a calibration's output."""
    path = default_config_path()
    data = tomllib.loads(path.read_text())
    new = tomllib.loads(section_file.read_text())
    for key in keys:
        if key == "markers":
            data["markers"] = {**data.get("markers", {}), **new["markers"]}
        else:
            data[key] = new[key]
    return parse_config(data, str(path))


def test_camera_calibration_from_rendered_boards(tmp_path, capsys, config):
    boards = tmp_path / "boards"
    assert main(["render", "board", "--out", str(boards), "--board", "charuco",
                 "--frames", "14", "--blurred", "2", "--seed", "4"]) == 0
    out = tmp_path / "camera.toml"
    code = main(["calibrate", "camera", "--images", str(boards), "--board", "charuco",
                 "--rows", "7", "--cols", "9", "--square-mm", "2", "--model", "fisheye",
                 "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "board_013.png" in text and "rejected" in text
    c, t = merged(out, "camera").camera, config.camera
    assert abs(c.fx_px / t.fx_px - 1) < 0.005 and abs(c.fy_px / t.fy_px - 1) < 0.005
    assert abs(c.cx_px - t.cx_px) < 1.0 and abs(c.cy_px - t.cy_px) < 1.0
    assert c.model == "fisheye" and len(c.distortion) == 4


def test_camera_calibration_refuses_and_writes_nothing(tmp_path, capsys):
    boards = tmp_path / "boards"
    assert main(["render", "board", "--out", str(boards), "--frames", "3"]) == 0
    capsys.readouterr()
    out = tmp_path / "camera.toml"
    args = ["calibrate", "camera", "--images", str(boards), "--board", "chessboard", "--rows",
            "7", "--cols", "9", "--square-mm", "2", "--model", "pinhole", "--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "too few usable images" in err[0]
    assert not out.exists()
    # a board of the wrong size is never found
    wrong = args.copy()
    wrong[wrong.index("--rows") + 1] = "5"
    assert main(wrong) == 2
    assert "board not found: 3" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["calibrate", "camera", "--images", str(tmp_path / "empty"), "--board",
                 "charuco", "--rows", "7", "--cols", "9", "--square-mm", "2", "--model",
                 "fisheye", "--out", str(out)]) == 2
    assert "no PNG or JPEG images" in capsys.readouterr().err
    assert not out.exists()


@pytest.fixture(scope="module")
def exit_dir(tmp_path_factory):
    """Exit views of the exact world (the true exits are the configured ones)."""
    out = tmp_path_factory.mktemp("exit")
    assert main(["render", "exit", "--config", str(IDEAL_TOML), "--out", str(out), "--seed",
                 "2"]) == 0
    return out


def test_exit_calibration_writes_usable_instruments(exit_dir, tmp_path, capsys, ideal_config):
    config = ideal_config
    out = tmp_path / "exit.toml"
    code = main(["calibrate", "exit", "--config", str(IDEAL_TOML), "--images", str(exit_dir),
                 "--joints",
                 str(exit_dir / "joints.csv"), "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "backlash insertion" in text
    # the configured bending length was tested against the images and kept, in the output
    # and in the file
    assert text.count("bending length kept at 20.000 mm (the config's") == 2
    assert out.read_text().count("# bending length kept at") == 2
    calibrated = merged(out, "instruments")
    for g, truth in zip(calibrated.instruments, config.instruments, strict=True):
        err = np.linalg.solve(truth.T_cam_exit, g.T_cam_exit)
        angle = math.degrees(math.acos(float(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1))))
        assert np.linalg.norm(err[:3, 3]) < 0.2 and angle < 0.2
        assert g.limits == truth.limits and g.bending_length_mm == truth.bending_length_mm


def test_exit_calibration_bending_length_choice_is_checked(exit_dir, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "exit", "--images", str(exit_dir), "--joints",
              str(exit_dir / "joints.csv"), "--out", str(tmp_path / "x.toml"),
              "--bending-length", "sometimes"])
    assert e.value.code == 2 and "invalid choice: 'sometimes'" in capsys.readouterr().err


def test_exit_calibration_refuses_mismatched_joints(exit_dir, tmp_path, capsys):
    with open(exit_dir / "joints.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = max(int(r["frame"]) for r in rows)
    short = tmp_path / "short.csv"
    with open(short, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(r for r in rows if int(r["frame"]) != last)
    out = tmp_path / "exit.toml"
    assert main(["calibrate", "exit", "--images", str(exit_dir), "--joints", str(short),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"no readings for frames [{last}]" in err[0]
    bad = tmp_path / "bad.csv"
    with open(bad, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({**r, "approach": "2"} if r["frame"] == "3" else r for r in rows)
    assert main(["calibrate", "exit", "--images", str(exit_dir), "--joints", str(bad),
                 "--out", str(out)]) == 2
    assert "frame 3: approach '2'" in capsys.readouterr().err
    assert not out.exists()


def test_marker_calibration_writes_usable_colours(exit_dir, tmp_path, capsys, config):
    out = tmp_path / "markers.toml"
    code = main(["calibrate", "markers", "--images", str(exit_dir), "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    calibrated = merged(out, "markers")
    names = {m.name for ms in calibrated.markers for m in ms.markers}
    assert names == {"green", "blue", "yellow"}
    for name in names:
        assert (tmp_path / "markers_preview" / f"{name}.png").is_file()
    for line in text.splitlines():
        if "selects" in line:
            tissue = float(line.split("% of its bands, ")[1].split(" %")[0])
            assert tissue < 0.1, line
