import csv
import dataclasses

import cv2
import numpy as np
import pytest

from estimator.detect import MarkerDetector
from estimator.estimate import EstimateReason
from servo.app.cli import main
from servo.app.images import ESTIMATE_COLUMNS
from servo.bench.images import _sequences, run_sequence
from servo.config import load_config


def test_render_then_estimate(tmp_path, capsys):
    out = tmp_path / "seq"
    # seed 1 starts with every band of both instruments in view
    assert main(["render", "--out", str(out), "--frames", "6", "--seed", "1"]) == 0
    frames = sorted((out / "frames").glob("frame_*.png"))
    assert [f.name for f in frames][:2] == ["frame_000000.png", "frame_000001.png"]
    assert len(frames) == 6
    load_config(out / "config.toml")  # the config used, readable again
    with open(out / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    assert len(truth) == 12 and {"A_u_px", "C_visible", "q3_rad"} <= set(truth[0])
    est = tmp_path / "est.csv"
    video = tmp_path / "annotated.mp4"
    assert main(["estimate", "--input", str(out), "--method", "marker", "--out", str(est),
                 "--video", str(video)]) == 0
    with open(est) as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    assert tuple(header) == ESTIMATE_COLUMNS
    assert len(rows) == 12
    seen = [all(t[f"{p}_visible"] == "1" for p in "ABC") for t in truth]
    assert sum(seen) >= 3
    assert all(r[3] == "1" for r, s in zip(rows, seen, strict=True) if s)  # valid where seen
    errors = [np.linalg.norm(np.array(r[7:10], float) - [float(t[f"C_{a}_mm"]) for a in "xyz"])
              for r, t in zip(rows, truth, strict=True) if r[3] == "1"]
    assert np.median(errors) < 1.0
    cap = cv2.VideoCapture(str(video))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6


def test_estimate_bad_input(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["estimate", "--input", str(empty), "--out", str(tmp_path / "e.csv")]) == 2
    assert "no PNG or JPEG images" in capsys.readouterr().err
    assert main(["estimate", "--input", str(empty), "--method", "sonar",
                 "--out", str(tmp_path / "e.csv")]) == 2
    assert "unknown method 'sonar'" in capsys.readouterr().err
    corrupt = tmp_path / "video.mp4"
    corrupt.write_bytes(b"\x00\x01not a video")
    assert main(["estimate", "--input", str(corrupt), "--out", str(tmp_path / "e.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "video" in err[0]


def test_a_frame_that_cannot_be_read_becomes_an_invalid_row(tmp_path, capsys):
    out = tmp_path / "seq"
    assert main(["render", "--out", str(out), "--frames", "4"]) == 0
    (out / "frames" / "frame_000001.png").write_bytes(b"\x89PNG\r\n\x1a\ntruncated")
    cv2.imwrite(str(out / "frames" / "frame_000002.png"), np.zeros((100, 100, 3), np.uint8))
    est = tmp_path / "est.csv"
    assert main(["estimate", "--input", str(out), "--out", str(est)]) == 0
    err = capsys.readouterr().err
    assert "frame 1: frame_000001.png: unreadable or truncated image" in err
    assert "frame 2: frame_000002.png: 100x100, the camera is 720x576" in err
    with open(est) as f:
        rows = list(csv.DictReader(f))
    assert [r["valid"] for r in rows if r["frame"] in ("1", "2")] == ["0"] * 4
    assert len(rows) == 8
    assert all(r["reason"].startswith("frame not read") for r in rows
               if r["frame"] in ("1", "2"))


@pytest.mark.parametrize("method", ["marker", "markerless"])
def test_frames_without_an_instrument_are_invalid_rows_with_their_reason(tmp_path, method):
    # all black, saturated white, plain tissue, a grey "instrument" filling the view: each
    # an invalid row that says why, never an exception, never a confident estimate
    out = tmp_path / "seq"
    assert main(["render", "--out", str(out), "--frames", "4", "--seed", "1"]
                + (["--no-markers"] if method == "markerless" else [])) == 0
    frames = sorted((out / "frames").glob("*.png"))
    tissue = np.zeros((576, 720, 3), np.uint8)
    tissue[:] = (60, 70, 170)
    for f, image in zip(frames, [np.zeros_like(tissue), np.full_like(tissue, 255), tissue,
                                 np.full_like(tissue, 150)], strict=True):
        cv2.imwrite(str(f), image)
    est = tmp_path / "est.csv"
    assert main(["estimate", "--input", str(out), "--method", method, "--out", str(est)]) == 0
    with open(est) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and not any(r["valid"] == "1" for r in rows)
    assert all(r["reason"] and r["reason"] != "ok" for r in rows)


def test_image_benchmark_figures(config):
    spec = _sequences(config)["realistic"]
    r = run_sequence(config, spec, seed=1, frames=40)
    m = r["methods"]["marker"]
    assert set(m["rms_mm"]) == {"x", "y", "z"} and set(r["crlb_mm"]) == {"x", "y", "z"}
    assert m["latency_ms"]["median"] > 0 and m["all_visible_frames"] > 0
    assert all(v < 3.0 for v in m["rms_mm"].values())
    assert len(r["render_ms"]) == 40
    # the bound with all three markers in view: at 0.5 px, tens of micrometres, below the
    # estimator's error on every axis
    assert all(0.0 < r["crlb_mm"][a] < min(0.15, m["rms_mm"][a]) for a in "xyz")


def test_image_benchmark_json_has_the_promised_keys(config, capsys):
    import json

    from servo.bench.images import print_table, run

    r = json.loads(json.dumps(run(config, seed=1, log=lambda *a: None, frames=8, looks=1)))
    print_table(r)  # and its table prints the consistency, within 2 sigma per axis
    out = capsys.readouterr().out
    assert "within 2 sigma x / y / z" in out
    assert "hard events, while under way" in out and "spread, markerless" in out
    assert r["render_ms"]["median"] > 0
    assert list(r["looks"]) == ["look 0"] and r["looks"]["look 0"]["look"].startswith("look 0")
    events = r["sequences"]["hard"]["marker"]["events"]
    assert set(events) == {"crossing", "flap", "out_of_view", "glare", "shake"}
    assert {"valid_every_band", "frames_every_band", "worst_error_mm", "wrong_frames",
            "valid", "frames", "beyond_covariance"} == set(events["crossing"])
    for name in ("ideal", "realistic", "hard"):
        for method in ("marker", "markerless"):
            m = r["sequences"][name][method]
            assert set(m["rms_mm"]) == {"x", "y", "z"}
            assert {"valid_fraction", "wrong_frames"} <= set(m)
            assert set(m["latency_ms"]) == {"median", "p99"}
            ref = 0.5e-3 * (r["reference_us"]["before"] + r["reference_us"]["after"])
            assert m["latency_over_reference"] == pytest.approx(m["latency_ms"]["median"] / ref)
            assert set(m["consistency"]) == {"nees_mean", "nees_median", "beyond_95_percent",
                                             "error_over_spread", "within_2_sigma"}
            assert set(m["consistency"]["within_2_sigma"]) == {"x", "y", "z"}
            assert 0 <= m["invalid_all_visible"] <= m["all_visible_frames"]
            if method == "markerless":  # why they were invalid: the tip's end unseen or not
                assert 0 <= m["invalid_tip_end_unseen"] <= m["invalid_all_visible"]
            else:
                assert m["invalid_tip_end_unseen"] is None
        assert "p_value" in r["sequences"][name]["mann_whitney"]


def test_markerless_estimate_on_frames_without_bands(tmp_path):
    out = tmp_path / "plain"
    assert main(["render", "--out", str(out), "--frames", "8", "--seed", "1",
                 "--no-markers"]) == 0
    est = tmp_path / "est.csv"
    assert main(["estimate", "--input", str(out), "--method", "markerless",
                 "--out", str(est)]) == 0
    with open(out / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    with open(est) as f:
        rows = list(csv.DictReader(f))
    valid = [r for r in rows if r["valid"] == "1"]
    assert len(valid) >= 8
    errors = [np.linalg.norm([float(r[f"tip_{a}_mm"]) - float(t[f"C_{a}_mm"]) for a in "xyz"])
              for r, t in zip(rows, truth, strict=True) if r["valid"] == "1"]
    assert np.median(errors) < 1.0


def test_consistency_of_a_covariance_that_matches_its_errors():
    from estimator.consistency import consistency, normalised_error

    rng = np.random.default_rng(3)
    cov = np.diag([0.04, 0.09, 0.25])
    errors = rng.multivariate_normal(np.zeros(3), cov, 4000)
    covs = np.repeat(cov[None], len(errors), axis=0)
    c = consistency(errors, covs)
    assert abs(c["nees_mean"] - 3.0) < 0.2 and abs(c["beyond_95_percent"] - 0.05) < 0.015
    assert abs(c["error_over_spread"] - 1.0) < 0.05
    assert all(abs(w - 0.954) < 0.015 for w in c["within_2_sigma"].values())
    # a covariance claiming half the spread it has is caught, on every figure
    half = consistency(errors, covs / 4.0)
    assert half["nees_mean"] > 10.0 and half["error_over_spread"] > 1.9
    assert all(abs(w - 0.683) < 0.02 for w in half["within_2_sigma"].values())
    # and a bias the covariance does not own, on its axis alone
    biased = consistency(errors + [0.0, 0.6, 0.0], covs)
    assert biased["within_2_sigma"]["y"] < 0.7 and biased["within_2_sigma"]["x"] > 0.94
    assert normalised_error(np.ones(3), np.zeros((3, 3))) == float("inf")


def test_markerless_frames_with_c_behind_the_other_instrument_carry_no_offset(config):
    """The pipeline tells the tracker not to refit with a carried offset when the detector
    predicts C behind another instrument, and lets it otherwise."""
    from estimator.markerless import MarkerlessDetection
    from servo.app.images import ImagePipeline

    pipeline = ImagePipeline(config, "markerless")
    cov = np.tile(np.eye(2), (3, 1, 1))
    flags = [(False, False, True), (False, True, False)]
    pipeline.detector.detect = lambda image, q: [
        MarkerlessDetection(np.full((3, 2), 100.0), cov, False, f) for f in flags]
    calls = []
    for tracker in pipeline.trackers:
        tracker.update = lambda *a, **k: calls.append(k["carry"])
    image = np.zeros((config.camera.height_px, config.camera.width_px, 3), np.uint8)
    pipeline.step(image, [np.array([10.0, 0.4, 0.6])] * 2, 0.0)
    assert calls == [False, True]


def test_estimate_refuses_outputs_it_cannot_write_before_any_work(tmp_path, capsys):
    out = tmp_path / "seq"
    assert main(["render", "--out", str(out), "--frames", "2", "--seed", "1"]) == 0
    capsys.readouterr()
    for args, expected in (
            (["--out", str(tmp_path / "missing" / "e.csv")], "does not exist"),
            (["--out", str(tmp_path)], "is a folder"),
            (["--out", str(tmp_path / "e.csv"), "--video", str(tmp_path / "no" / "v.mp4")],
             "does not exist")):
        assert main(["estimate", "--input", str(out), *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], err
    assert not (tmp_path / "e.csv").exists()


def test_an_image_whose_header_says_the_wrong_size_is_not_decoded(tmp_path, capsys):
    import struct
    import zlib

    folder = tmp_path / "frames"
    folder.mkdir()
    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    (folder / "huge.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk)  # no pixel data at all
    est = tmp_path / "e.csv"
    assert main(["estimate", "--input", str(tmp_path), "--out", str(est)]) == 0
    assert "30000x30000, the camera is 720x576" in capsys.readouterr().err
    from servo.app.images import header_size

    assert header_size(folder / "huge.png") == (30000, 30000)


def test_a_video_cut_short_is_estimated_as_far_as_it_reads_and_says_so(tmp_path, capsys):
    config = load_config()
    size = (config.camera.width_px, config.camera.height_px)
    path = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, size)
    for k in range(18):
        writer.write(np.full((size[1], size[0], 3), 10 * k, np.uint8))
    writer.release()
    data = path.read_bytes()
    path.write_bytes(data[: int(0.6 * len(data))])
    est = tmp_path / "e.csv"
    assert main(["estimate", "--input", str(path), "--out", str(est)]) == 0
    err = capsys.readouterr().err
    assert "frames decoded of the 18 the video says it has" in err
    with open(est) as f:
        rows = list(csv.reader(f))[1:]
    frames = {int(r[0]) for r in rows}
    assert 5 <= len(frames) < 18


def test_a_warning_never_lands_on_the_progress_bars_line(capsys):
    import logging

    from servo.app.cli import setup_logging
    from servo.app.progress import progress_bar

    setup_logging()
    show = progress_bar("estimate")
    show(3, 10)
    logging.getLogger("endoservo.estimate").warning("frame 3: unreadable")
    show(10, 10)
    err = capsys.readouterr().err
    lines = err.split("\n")
    assert any(line.startswith("endoservo: warning: frame 3") for line in lines), err
    assert not any("3/10endoservo" in line or "\r" in line for line in lines)


def test_off_a_terminal_progress_is_a_few_plain_lines(capsys):
    from servo.app.cli import setup_logging
    from servo.app.progress import progress_bar

    setup_logging()
    show = progress_bar("sim")
    for k in range(1001):
        show(k, 1000)
    show(1000, 1000)  # said once
    lines = capsys.readouterr().err.splitlines()
    assert [ln.split(" (")[0] for ln in lines] == [f"sim: {k}/1000" for k in range(0, 1001, 100)]
    assert lines[-1].startswith("sim: 1000/1000 (100 %), ") and lines[-1].endswith(" s")
    assert not any("\r" in ln for ln in lines)


def test_on_a_terminal_the_bar_steps_aside_for_a_message(monkeypatch):
    import io
    import logging

    from servo.app.cli import setup_logging
    from servo.app.progress import progress_bar

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    term = Terminal()
    monkeypatch.setattr("sys.stderr", term)
    setup_logging()
    show = progress_bar("render")
    show(0, 50)
    show(20, 50)
    logging.getLogger("endoservo.render").warning("frame 20: no markers")
    show(50, 50)
    out = term.getvalue()
    assert "\r" in out and "render" in out and "50/50" in out  # tqdm's bar, redrawn
    # the warning on a line of its own: cleared bar before it, a newline after it
    before, after = out.split("endoservo: warning: frame 20: no markers")
    assert after.startswith("\n") and "20/50" not in before.rsplit("\r", 1)[-1]


def test_quiet_draws_no_progress(capsys):
    from servo.app.cli import setup_logging
    from servo.app.progress import progress_bar

    setup_logging(quiet=True)
    show = progress_bar("sim")
    for k in range(11):
        show(k, 10)
    assert capsys.readouterr().err == ""
    setup_logging()


def test_estimate_from_images_alone(tmp_path, capsys):
    # no encoders: each instrument is found in the first frame from its bands alone
    # (`estimator.acquire`), then tracked with its own motion as the prior
    out = tmp_path / "seq"
    assert main(["render", "--out", str(out), "--frames", "12", "--seed", "1"]) == 0
    est = tmp_path / "est.csv"
    assert main(["estimate", "--input", str(out), "--no-encoders", "--out", str(est)]) == 0
    with open(est) as f:
        rows = list(csv.DictReader(f))
    with open(out / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    seen = [all(t[f"{p}_visible"] == "1" for p in "ABC") for t in truth]
    valid = [r["valid"] == "1" for r in rows]
    assert sum(v for v, s in zip(valid, seen, strict=True) if s) >= 0.9 * sum(seen)
    errors = np.array([[float(r[f"tip_{a}_mm"]) - float(t[f"C_{a}_mm"]) for a in "xyz"]
                       for r, t, v in zip(rows, truth, valid, strict=True) if v])
    norms = np.linalg.norm(errors, axis=1)
    # the realistic world (the default config's): images alone leave the depth to the
    # bands' spacing, which the curvature's variation biases; their reported spread says so
    assert norms.max() < 2.5 and np.median(norms) < 1.5
    stds = np.array([[float(r[f"tip_std_{a}_mm"]) for a in "xyz"] for r in rows
                     if r["valid"] == "1"])
    assert np.mean(np.abs(errors) <= 2 * stds) >= 0.9
    assert main(["estimate", "--input", str(out), "--no-encoders", "--encoders",
                 str(out / "encoders.csv"), "--out", str(est)]) == 2
    assert "exclude each other" in capsys.readouterr().err


def test_markerless_from_images_alone_starts_from_the_silhouette(tmp_path):
    # no encoders: each instrument is started from its whole silhouette in the frame
    # (`estimator.silhouette`), then tracked with its own motion as the prior
    out = tmp_path / "seq"
    assert main(["render", "--out", str(out), "--frames", "6", "--seed", "1",
                 "--no-markers"]) == 0
    est = tmp_path / "est.csv"
    assert main(["estimate", "--input", str(out), "--method", "markerless", "--no-encoders",
                 "--out", str(est)]) == 0
    with open(est) as f:
        rows = list(csv.DictReader(f))
    with open(out / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    assert len(rows) == len(truth) == 12
    assert all(r["valid"] == "1" and r["reason"] == "ok" for r in rows)
    errors = np.array([[float(r[f"tip_{a}_mm"]) - float(t[f"C_{a}_mm"]) for a in "xyz"]
                       for r, t in zip(rows, truth, strict=True)])
    # the realistic world: images alone leave the depth to the silhouette's shape, which
    # the curvature's variation biases; the reported spread says so
    assert np.linalg.norm(errors, axis=1).max() < 2.0
    stds = np.array([[float(r[f"tip_std_{a}_mm"]) for a in "xyz"] for r in rows])
    assert np.all(np.abs(errors) <= 2.5 * stds)


def test_a_markerless_estimate_off_the_silhouette_is_not_valid(ideal_config):
    # images alone: an estimate whose centre line leaves the frame's silhouette (a track
    # drifting off the instrument) is held invalid, with the reason
    from servo.app.images import ImagePipeline

    pipeline = ImagePipeline(ideal_config, "markerless")
    q = np.array([14.0, 0.5, 0.9])
    model, camera = pipeline.models[0], pipeline.camera
    image = np.zeros((camera.height_px, camera.width_px, 3), np.uint8)
    image[:] = (40, 40, 200)
    P = model.centreline(q, np.linspace(0.0, model.total_length_mm(q), 160))[0]
    uv, ok = camera.project(P)
    half = pipeline.detector._radius_px(P, 0.5 * model.geometry.diameter_mm)
    for a, b, r in zip(uv[:-1], uv[1:], half[:-1], strict=True):  # as wide as it is deep
        cv2.line(image, tuple(int(round(x)) for x in a), tuple(int(round(x)) for x in b),
                 (170, 170, 170), int(round(2 * r)), cv2.LINE_AA)
    assert ok.all()
    pipeline.trackers[0].seed(q)
    (good, other) = pipeline.step(image, [None, None], 0.0)
    assert good.valid and np.linalg.norm(good.p_cam_tip - model.tip(q)) < 1.0
    mask = pipeline._mask(image)
    assert pipeline._check_silhouettes(mask, [good, other], [True, True])[0] is good
    drifted = dataclasses.replace(good, q=q + np.array([0.0, 1.5, 0.0]))
    held = pipeline._check_silhouettes(mask, [drifted, other], [True, True])[0]
    assert not held.valid and held.reason is EstimateReason.SILHOUETTE
    # with the encoders, they hold the track: no check
    assert pipeline._check_silhouettes(mask, [drifted, other], [False, False])[0] is drifted


def test_image_benchmark_over_a_look_of_the_family(config):
    # a look of the family: other tissue, metal, light, sensor, JPEG and instrument size;
    # both methods still valid and near the truth on a short stretch
    from servo.bench.images import family

    looks = family(config, 2)
    assert list(looks) == ["look 0", "look 1"]
    cfg, spec = looks["look 1"]
    assert spec["settings"].jpeg_quality > 0 and "JPEG" in spec["look"]
    assert all(g.diameter_mm != d.diameter_mm
               for g, d in zip(cfg.instruments, config.instruments, strict=True))
    r = run_sequence(cfg, spec, seed=1, frames=30)
    for method in ("marker", "markerless"):
        m = r["methods"][method]
        assert m["wrong_frames"] == 0 and m["valid_fraction"] >= 0.9
        assert max(m["rms_mm"].values()) < 1.0


def test_image_benchmark_on_the_images_alone(config):
    # no encoder readings: each instrument started from a frame, never confidently wrong
    spec = _sequences(config)["realistic"]
    r = run_sequence(config, spec, seed=1, frames=20, encoders=False)
    for method in ("marker", "markerless"):
        m = r["methods"][method]
        assert m["wrong_frames"] == 0 and m["valid_fraction"] >= 0.5
        assert max(m["rms_mm"].values()) < 2.0


def test_looks_only_for_the_image_benchmark(capsys):
    assert main(["bench", "estimator", "--looks", "2"]) == 2
    assert "--looks applies to bench images" in capsys.readouterr().err
    assert main(["bench", "images", "--looks", "-1"]) == 2
    assert main(["bench", "estimator", "--no-encoders"]) == 2
    assert "--no-encoders applies to bench images" in capsys.readouterr().err


def test_image_benchmark_hard_scene_reports_each_event(config):
    # the first 60 frames hold the crossing instrument (not in the config, the same band
    # colours): estimated or gated, never confidently wrong; the figures per event
    spec = _sequences(config)["hard"]
    r = run_sequence(config, spec, seed=1, frames=60, methods=("marker",))
    m = r["methods"]["marker"]
    assert m["wrong_frames"] == 0 and m["valid_fraction"] >= 0.9
    crossing = m["events"]["crossing"]
    assert crossing["frames_every_band"] > 0 and crossing["wrong_frames"] == 0
    assert crossing["worst_error_mm"] < 5.0


def test_the_servos_pipeline_never_searches_the_frame_alone(config):
    # the camera workers have the controller's prior: without one (NaN), an instrument is
    # not looked for in the whole frame, which costs tens of milliseconds a frame
    from servo.app.images import ImagePipeline

    live = ImagePipeline(config, "marker", acquire=False)
    assert live.acquirers == [] and isinstance(live.detector, MarkerDetector)
    image = np.zeros((config.camera.height_px, config.camera.width_px, 3), np.uint8)
    estimates = live.step(image, [np.full(3, np.nan)] * 2, 0.0)
    assert not any(e.valid for e in estimates)
    assert len(ImagePipeline(config, "marker").acquirers) == 2
