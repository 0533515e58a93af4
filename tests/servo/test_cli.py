import json
import subprocess
import sys

import pytest

from servo.app.cli import main
from tests.conftest import SIM_TOML


def test_check_config_prints_the_resolved_config(capsys):
    assert main(["check-config", str(SIM_TOML)]) == 0
    out = capsys.readouterr().out
    assert "[[instruments]]" in out and 'name = "right"' in out
    assert "diagonal field of view" in out


def test_check_config_reports_errors_with_exit_code_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    text = SIM_TOML.read_text().replace("bending_rad = [-1.6, 1.6]", "bending_rad = [1.6, -1.6]", 1)
    bad.write_text(text.replace("fx_px = 400.0", "fx_px = nan"))
    assert main(["check-config", str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # nothing printed as if it had worked
    lines = captured.err.strip().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith(f"endoservo: {bad}: camera.fx_px = nan: expected")
    assert "instruments[0].limits.bending_rad = [1.6, -1.6]" in lines[1]


def test_a_config_that_is_not_utf8_a_fifo_or_a_folder_is_refused(tmp_path, capsys):
    import os

    odd = tmp_path / "odd.toml"
    odd.write_bytes(b"\xff\xfe\x00bad")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for path, why in ((odd, "not UTF-8 text"), (fifo, "not a regular file"),
                      (tmp_path, "not a regular file"), (tmp_path / "none.toml", "no such file")):
        for command in (["check-config", str(path)], ["sim", "--config", str(path)],
                        ["drives-sim", "--config", str(path)]):
            assert main(command) == 2, command
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0] == f"endoservo: {path}: cannot read: {why}" or \
                err[0].startswith(f"endoservo: {path}: {why}"), err


def test_bench_estimator_json_has_the_promised_figures():
    # a short run: the figures exist and are sane; the targets are the full benchmark's job
    proc = subprocess.run([sys.executable, "-m", "servo.app.cli", "bench", "estimator",
                           "--json", "--frames", "150"], capture_output=True, text=True,
                          timeout=300, check=True)
    r = json.loads(proc.stdout)
    for key in ("rms_mm", "crlb_mm", "crlb_ratio"):
        assert set(r[key]) == {"x", "y", "z"}
    assert set(r["scipy"]["rms_mm"]) == {"x", "y", "z"}
    assert r["scipy"]["update_us"]["median"] > 0
    assert r["update_us"]["median"] > 0 and r["update_us"]["p99"] >= r["update_us"]["median"]
    mixed = r["update_us_between_scipy"]
    assert 0 < mixed["median"] <= mixed["p99"]
    assert r["speedup_vs_scipy"] == pytest.approx(r["scipy"]["update_us"]["median"]
                                                  / mixed["median"])
    assert r["frames"] == 300 and r["valid_fraction"] > 0.99
    ref = r["reference_us"]
    assert 0 < ref["min"] <= ref["median"] <= ref["max"]
    assert r["update_over_reference"] == pytest.approx(r["update_us"]["median"] / ref["median"])
    # the tracker is at the bound and agrees with scipy on the same frames
    for axis in "xyz":
        assert 0.7 < r["crlb_ratio"][axis] < 1.4
        assert r["rms_mm"][axis] == pytest.approx(r["scipy"]["rms_mm"][axis], rel=0.05)
    h = r["hidden_marker"]
    assert h["valid_fraction_hidden"] == 1.0 and h["branch_jumps"] == 0
    assert h["tip_std_mm_hidden"] > h["tip_std_mm_visible"]


def test_bench_refuses_a_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\n")
    assert main(["bench", "estimator", "--config", str(bad)]) == 2


def test_bench_frames_is_refused_where_it_means_nothing_or_too_few(capsys):
    assert main(["bench", "servo", "--frames", "500"]) == 2
    assert "--frames applies to bench estimator and bench images" in capsys.readouterr().err
    assert main(["bench", "images", "--frames", "100"]) == 2  # the sequences are >= 300
    assert "--frames must be >= 300" in capsys.readouterr().err
    assert main(["bench", "estimator", "--frames", "50"]) == 2
    assert "--frames must be >= 100" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["bench", "images", "--seed", "-1"], "argument --seed: -1 is negative; a seed is >= 0"),
    (["sim", "--seed", "x"], "argument --seed: 'x' is not a whole number"),
    (["render", "--seed", "-3"], "argument --seed: -3 is negative"),
    (["sim", "--teleop", "udp", "--realtime", "--udp-port", "99999"],
     "argument --udp-port: 99999 is outside 0-65535"),
    (["drives-sim", "--camera-port", "-1"], "argument --camera-port: -1 is outside 0-65535")])
def test_a_seed_or_port_out_of_range_is_refused_by_the_arguments(capsys, argv, message):
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "value"), [
    (["sim", "--camera", "points", "--duration-s", "1e9"], "1e+09"),
    (["sim", "--duration-s", "inf"], "inf"), (["sim", "--duration-s", "nan"], "nan"),
    (["sim", "--duration-s", "0"], "0"), (["run", "--duration-s", "7200"], "7200")])
def test_a_duration_that_cannot_be_run_is_refused_before_anything_starts(capsys, argv,
                                                                         value):
    assert main(argv) == 2
    assert (f"--duration-s {value}: expected more than 0 and at most 3600 s"
            in capsys.readouterr().err)


def test_an_images_folder_that_is_a_file_is_named_as_such(tmp_path, capsys):
    (tmp_path / "frames.png").write_bytes(b"")
    assert main(["calibrate", "camera", "--images", str(tmp_path / "frames.png"), "--board",
                 "chessboard", "--rows", "6", "--cols", "8", "--square-mm", "5", "--model",
                 "fisheye", "--out", str(tmp_path / "camera.toml")]) == 2
    assert f"{tmp_path / 'frames.png'}: not a folder" in capsys.readouterr().err
    assert not (tmp_path / "camera.toml").exists()


@pytest.mark.parametrize("command", [["sim", "--camera", "points", "--duration-s", "0.1"],
                                     ["run", "--duration-s", "0.1"], ["render"]])
def test_an_output_folder_that_cannot_be_one_is_refused_before_the_run(tmp_path, capsys,
                                                                         command):
    taken = tmp_path / "report.json"
    taken.write_text("{}")
    assert main(command + ["--out", str(taken)]) == 2
    assert f"--out {taken}: exists and is not a folder" in capsys.readouterr().err
    assert main(command + ["--out", str(taken / "inside")]) == 2
    assert f"--out {taken / 'inside'}: cannot make the folder" in capsys.readouterr().err
    assert taken.read_text() == "{}"


def test_quiet_and_verbose_and_internal_errors(tmp_path, capsys, monkeypatch):
    import logging

    assert main(["render", "--out", str(tmp_path / "a"), "--frames", "2", "-q"]) == 0
    assert "render:" not in capsys.readouterr().err  # no progress when quiet
    assert main(["render", "--out", str(tmp_path / "b"), "--frames", "2"]) == 0
    assert "render: 2/2 (100 %)" in capsys.readouterr().err  # (not a terminal: lines)
    from servo.app import images

    def broken(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(images, "render_dir", broken)
    assert main(["render", "--out", str(tmp_path / "c"), "--frames", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["endoservo: internal error: RuntimeError: boom (run with --verbose for "
                   "the traceback)"]
    assert main(["render", "-v", "--out", str(tmp_path / "c"), "--frames", "2"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "raise RuntimeError(\"boom\")" in err
    assert logging.getLogger().level == logging.DEBUG
    main(["check-config", str(SIM_TOML)])  # back to the default level for later tests
    capsys.readouterr()
    assert logging.getLogger().level == logging.INFO
