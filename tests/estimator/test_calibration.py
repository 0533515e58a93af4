"""Calibration on rendered data: known intrinsics, exits, backlash and colours recovered."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from drivers.sim.board import BoardRenderer, board_poses
from drivers.sim.transmission import approach, default_transmissions
from estimator import make_camera
from estimator.calibration import CalibrationError
from estimator.calibration.board import Board, detect_board
from estimator.calibration.colours import hsv_mask, learn_colours, sample_masks
from estimator.calibration.exit import (
    ExitOptions,
    _rounds,
    calibrate_exits,
    calibration_poses,
)
from estimator.calibration.intrinsics import calibrate_camera
from estimator.camera import CameraIntrinsics
from estimator.model import InstrumentModel
from estimator.se3 import exp_twist
from servo.app.calibrate import render_exit_views


def pinhole(config):
    c = config.camera
    return CameraIntrinsics("pinhole", c.width_px, c.height_px, 420.0, 418.0, 362.0, 284.5,
                            (-0.25, 0.08, 0.001, -0.0005, -0.01))


def views(intrinsics, kind, count=16, seed=3, blur=()):
    cam = make_camera(intrinsics)
    board = Board(kind, 7, 9, 2.0)
    renderer = BoardRenderer(cam, board, seed)
    out = []
    for k, T in enumerate(board_poses(cam, board, count, seed, whole=kind == "chessboard")):
        view = renderer.render(T, k, blur_sigma_px=2.0 if k in blur else 0.7)
        out.append((f"v{k:02d}", view, detect_board(view.image, board)))
    return out


@pytest.mark.parametrize("kind", ["chessboard", "charuco"])
def test_detected_corners_lie_on_the_projected_truth(config, kind):
    found = 0
    for _, view, det in views(config.camera, kind, count=6):
        if det is None:
            continue
        found += 1
        err = det.image_points - view.corners_uv[det.ids]
        if kind == "chessboard":  # a chessboard may be numbered from either end
            flipped = det.image_points[::-1] - view.corners_uv[det.ids]
            err = min(err, flipped, key=lambda e: float(np.abs(e).max()))
        assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.15
        assert np.abs(err).max() < 0.8
    assert found >= 4


@pytest.mark.parametrize("model, kind", [("fisheye", "charuco"), ("pinhole", "chessboard")])
def test_intrinsics_are_recovered(config, model, kind):
    truth = config.camera if model == "fisheye" else pinhole(config)
    data = views(truth, kind, count=18, blur=(16, 17))
    cal = calibrate_camera([(n, d) for n, _, d in data], (truth.width_px, truth.height_px),
                           model)
    i = cal.intrinsics
    errors = (100 * (i.fx_px / truth.fx_px - 1), 100 * (i.fy_px / truth.fy_px - 1),
              i.cx_px - truth.cx_px, i.cy_px - truth.cy_px)
    print(f"{model} {kind}: fx {errors[0]:+.3f} %, fy {errors[1]:+.3f} %, cx {errors[2]:+.3f} "
          f"px, cy {errors[3]:+.3f} px, RMS {cal.rms_px:.3f} px, std {np.round(cal.std_px, 3)}")
    assert abs(errors[0]) < 0.5 and abs(errors[1]) < 0.5
    assert abs(errors[2]) < 1.0 and abs(errors[3]) < 1.0
    assert cal.rms_px < 0.2
    # the two out-of-focus views are never used, each with its reason
    for v in cal.views[16:]:
        assert not v.used and (v.reason.startswith("blurred") or v.reason == "board not found")
    assert sum(v.used for v in cal.views) >= 8
    # the standard deviations are honest: the errors lie within a few of them
    assert all(abs(e) < 5 * s + 0.05 for e, s in zip(errors[2:], cal.std_px[2:], strict=True))


def test_an_outlier_view_is_rejected_and_named(config):
    data = [(n, d) for n, _, d in views(config.camera, "charuco", count=12) if d is not None]
    name, det = data[3]
    corrupt = dataclasses.replace(det, image_points=det.image_points + np.random.default_rng(
        1).normal(0.0, 3.0, det.image_points.shape))
    data[3] = (name, corrupt)
    cal = calibrate_camera(data, (config.camera.width_px, config.camera.height_px), "fisheye")
    fate = {v.name: v for v in cal.views}
    assert not fate[name].used and fate[name].reason.startswith("outlier")
    assert sum(v.used for v in cal.views) == len(data) - 1


def test_too_few_and_degenerate_views_are_refused(config):
    data = [(n, d) for n, _, d in views(config.camera, "charuco", count=8) if d is not None]
    size = (config.camera.width_px, config.camera.height_px)
    with pytest.raises(CalibrationError, match=r"too few usable images: 3 of 3 \(need 6\)"):
        calibrate_camera(data[:3], size, "fisheye")
    with pytest.raises(CalibrationError, match="board not found: 5"):
        calibrate_camera(data[:1] + [(f"x{k}", None) for k in range(5)], size, "fisheye")
    # one board pose seen eight times, nudged: the orientations do not differ
    cam = make_camera(config.camera)
    board = Board("charuco", 7, 9, 2.0)
    renderer = BoardRenderer(cam, board, 0)
    T0 = board_poses(cam, board, 1, seed=5)[0]
    alike = []
    for k in range(8):
        T = T0 @ exp_twist(np.array([0.004 * k, -0.003 * k, 0.0, 0.2 * k, 0.0, 0.0]))
        alike.append((f"a{k}", detect_board(renderer.render(T, k).image, board)))
    with pytest.raises(CalibrationError, match="degenerate views"):
        calibrate_camera(alike, size, "fisheye")


def test_board_spec_is_checked():
    with pytest.raises(CalibrationError, match="expected one of"):
        Board("circles", 7, 9, 2.0)
    with pytest.raises(CalibrationError, match="at least 3x3"):
        Board("chessboard", 2, 9, 2.0)
    with pytest.raises(CalibrationError, match="inside the square"):
        Board("charuco", 7, 9, 2.0, marker_mm=2.5)


def test_approach_leaves_half_the_backlash_each_way():
    insertion, _, bending = default_transmissions()
    got = approach(insertion, [10.0, 10.0, 12.0], [1, -1, 1], 3.0)
    np.testing.assert_allclose(got, [9.5, 10.5, 11.5], atol=1e-9)
    b = approach(bending, [0.4, 0.4], [1, -1], 0.5)
    half = 0.5 * bending.backlash + bending.friction  # the tendon sticks within its friction
    np.testing.assert_allclose(b, [0.4 - half, 0.4 + half], atol=1e-6)


@pytest.fixture(scope="module")
def exit_views(ideal_config):  # the exact world: what is recovered is known exactly
    return render_exit_views(ideal_config, seed=1)


def perturbed(config, seed=5):
    rng = np.random.default_rng(seed)
    inst = []
    for g in config.instruments:
        xi = np.concatenate([np.radians(rng.normal(0, 1.5, 3)), rng.normal(0, 0.8, 3)])
        inst.append(dataclasses.replace(g, T_cam_exit=g.T_cam_exit @ exp_twist(xi)))
    return dataclasses.replace(config, instruments=tuple(inst))


def angle_deg(R):
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_exits_and_backlash_are_recovered(ideal_config, exit_views):
    config = ideal_config
    images, readings, true, sides = exit_views
    start = perturbed(config)
    results = calibrate_exits(make_camera(config.camera), list(start.instruments),
                              list(config.markers), images, list(readings), sides)
    band = [t.backlash + 2 * t.friction for t in config.sim.transmissions]
    for g, s, r in zip(config.instruments, start.instruments, results, strict=True):
        err = np.linalg.solve(g.T_cam_exit, r.geometry.T_cam_exit)
        before = np.linalg.solve(g.T_cam_exit, s.T_cam_exit)
        mm, deg = float(np.linalg.norm(err[:3, 3])), angle_deg(err[:3, :3])
        print(f"{g.name}: exit {mm:.3f} mm, {deg:.3f} deg (started "
              f"{np.linalg.norm(before[:3, 3]):.2f} mm, {angle_deg(before[:3, :3]):.2f} deg); "
              f"backlash {np.round(r.backlash, 4)} (true {np.round(band, 4)}); RMS "
              f"{r.rms_px:.2f} px")
        assert mm < 0.2 and deg < 0.2
        assert abs(r.backlash[0] - band[0]) < 0.05
        assert abs(math.degrees(r.backlash[1] - band[1])) < 0.3
        assert abs(math.degrees(r.backlash[2] - band[2])) < 0.3
        assert abs(math.degrees(r.bending_offset_rad)) < 0.3
        assert r.position_std_mm.max() < 0.1 and r.rotation_std_deg.max() < 0.2
        # the configured bending length is right here: tested, not rejected, kept
        assert 0.0 <= r.bending_length_z < ExitOptions().bending_length_z
        assert not r.bending_length_fitted and r.geometry.bending_length_mm == \
            g.bending_length_mm
    # converged: detecting once more from the result (where each band shows and how much
    # of it, predicted from the fit) and fitting again hardly moves the exits (after two
    # rounds instead of the default four, the next one moved them 0.088 mm / 0.077 deg)
    q = np.array([[np.asarray(r, float) for r in row] for row in readings])
    fixed = dataclasses.replace(ExitOptions(), fit_bending_length=False)
    again = _rounds(make_camera(config.camera), list(start.instruments), list(config.markers),
                    images, q, np.asarray(sides, float), [fixed] * len(results), results, 1)
    for r, a in zip(results, again, strict=True):
        moved = np.linalg.solve(r.geometry.T_cam_exit, a.geometry.T_cam_exit)
        assert np.linalg.norm(moved[:3, 3]) < 0.04 and angle_deg(moved[:3, :3]) < 0.06


def test_exit_calibration_predicts_the_bands_from_a_finer_view(ideal_config, exit_views):
    config = ideal_config
    """On the calibration stills, at the true joints, the finer predicted view the exit
    calibration uses puts the detected axis points closer to the true ones than tracking's
    coarse view (seed 1: 1.56 px RMS coarse, 0.91 px fine)."""
    from estimator.detect import DetectorSettings, MarkerDetector
    from servo.app.images import make_renderer

    images, _, true, _ = exit_views
    cam = make_camera(config.camera)
    shapes = make_renderer(config, 1).shapes
    models = [InstrumentModel(dataclasses.replace(g, T_cam_exit=s.T_cam_exit))
              for g, s in zip(config.instruments, shapes, strict=True)]
    rms = {}
    for name, settings in (("coarse", DetectorSettings()), ("fine", ExitOptions().detector)):
        errors = []
        for k in range(0, len(images), 2):
            detector = MarkerDetector(cam, models, list(config.markers), settings)
            for i, det in enumerate(detector.detect(images[k], list(true[k]))):
                uv, _ = cam.project(shapes[i].points(true[k, i]))
                found = np.isfinite(det.pixels[:, 0])
                errors += list(np.hypot(*(det.pixels[found] - uv[found]).T))
        assert len(errors) > 200
        rms[name] = float(np.sqrt(np.mean(np.square(errors))))
    print(rms)
    assert rms["fine"] < 0.75 * rms["coarse"]
    assert rms["fine"] < 1.1


def test_a_section_of_varying_curvature_gets_its_effective_bending_length(config):
    """Curvature +/-15 % along the section: the configured length is rejected and the
    constant-curvature arc that matches the section is fitted; its tip follows the true one
    at bends other than the calibration's, where the exit fitted with the configured length
    misses it."""
    from drivers.sim.shape import ShapeMismatch
    from servo.app.images import make_renderer

    mismatch = ShapeMismatch(curvature_variation=0.15)
    images, readings, true, sides = render_exit_views(config, seed=1, mismatch=mismatch)
    cam = make_camera(config.camera)
    args = (cam, list(perturbed(config).instruments), list(config.markers), images,
            list(readings), sides)
    auto = calibrate_exits(*args)
    fixed = calibrate_exits(*args, options=ExitOptions(fit_bending_length=False))
    shapes = make_renderer(config, 1, mismatch=mismatch).shapes
    rng = np.random.default_rng(8)
    for i, (a, f, shape) in enumerate(zip(auto, fixed, shapes, strict=True)):
        assert a.bending_length_fitted and a.bending_length_z > ExitOptions().bending_length_z
        assert not f.bending_length_fitted
        assert 18.6 < a.geometry.bending_length_mm < 19.6  # about 5 % short of 20 mm
        lo, hi = np.array(config.instruments[i].limits.lower), np.array(
            config.instruments[i].limits.upper)
        q = rng.uniform([6.0, lo[1], -1.4], [14.0, hi[1], 1.4], size=(200, 3))
        truth = np.array([shape.points(qk)[2] for qk in q])
        errors = {}
        for name, r in (("auto", a), ("fixed", f)):
            model = InstrumentModel(r.geometry)
            tip = np.array([model.points(qk + [0, 0, r.bending_offset_rad])[2] for qk in q])
            errors[name] = float(np.sqrt(np.mean(np.sum((tip - truth) ** 2, axis=1))))
        print(f"{a.geometry.name}: bending length {a.geometry.bending_length_mm:.3f} mm "
              f"(z {a.bending_length_z:.1f}); tip RMS at other poses {errors['auto']:.3f} mm, "
              f"with the configured length {errors['fixed']:.3f} mm")
        assert errors["auto"] < 0.5 * errors["fixed"]


def test_from_one_side_the_exit_is_the_encoders_view(ideal_config, exit_views):
    config = ideal_config
    """One side only: the insertion and roll half-backlash move the exit along and about its
    own axis, exactly; the bending half-backlash is the fitted bending offset."""
    from estimator.se3 import rot_z, transform

    images, readings, true, sides = exit_views
    below = sides > 0
    results = calibrate_exits(make_camera(config.camera), list(perturbed(config).instruments),
                              list(config.markers), [im for im, b in zip(images, below,
                                                                         strict=True) if b],
                              list(readings[below]), None)
    offset = np.mean(readings[below] - true[below], axis=0)
    for i, (g, r) in enumerate(zip(config.instruments, results, strict=True)):
        assert np.all(np.isnan(r.backlash))
        seen = g.T_cam_exit @ transform(rot_z(-offset[i, 1]), np.array([0, 0, -offset[i, 0]]))
        err = np.linalg.solve(seen, r.geometry.T_cam_exit)
        assert np.linalg.norm(err[:3, 3]) < 0.2 and angle_deg(err[:3, :3]) < 0.25
        assert abs(r.bending_offset_rad + offset[i, 2]) < math.radians(0.3)


def test_degenerate_poses_are_refused(config, exit_views):
    images, readings, _, sides = exit_views
    cam = make_camera(config.camera)
    same = np.repeat(readings[5:6], 12, axis=0)
    with pytest.raises(CalibrationError, match="degenerate poses for left: insertion spans"):
        calibrate_exits(cam, list(config.instruments), list(config.markers), images[:12],
                        list(same))
    straight = readings.copy()
    straight[:, :, 2] = 0.0
    with pytest.raises(CalibrationError, match="roll spans 0.00 rad over the bent frames"):
        calibrate_exits(cam, list(config.instruments), list(config.markers), images,
                        list(straight))
    with pytest.raises(CalibrationError, match="images but joint readings for"):
        calibrate_exits(cam, list(config.instruments), list(config.markers), images[:-1],
                        list(readings))
    with pytest.raises(CalibrationError, match="approach sides must be"):
        calibrate_exits(cam, list(config.instruments), list(config.markers), images,
                        list(readings), np.zeros(len(images)))


def test_blank_images_find_too_few_markers(config, exit_views):
    images, readings, _, sides = exit_views
    blank = [np.zeros_like(im) for im in images]
    with pytest.raises(CalibrationError, match="markers found in 0 images"):
        calibrate_exits(make_camera(config.camera), list(config.instruments),
                        list(config.markers), blank, list(readings), sides,
                        ExitOptions(rounds=1))


def test_calibration_poses_stay_in_the_limits(config):
    g = config.instruments[0]
    narrow = dataclasses.replace(g.limits, upper=(12.0, 3.0, 0.5))
    poses = calibration_poses(narrow)
    assert np.all(poses <= np.array(narrow.upper) + 1e-12)
    assert np.all(poses >= np.array(narrow.lower) - 1e-12)
    assert np.ptp(poses[:, 1][np.abs(poses[:, 2]) > 0.2]) > 2.0


def test_colours_are_learnt_from_the_bands(config, exit_views):
    images, _, true, _ = exit_views
    cam = make_camera(config.camera)
    models = [InstrumentModel(g) for g in config.instruments]
    # the joints located within a fraction of a millimetre, as the marker-less tracker does
    rng = np.random.default_rng(2)
    located = [[t + rng.normal(0, [0.2, 0.01, 0.01]) for t in row] for row in true]
    masks = [sample_masks(cam, models, list(config.markers), q) for q in located]
    results = learn_colours(images, masks, ["green", "blue", "yellow"])
    configured = {m.name: m for m in config.markers[0].markers}
    for r in results:
        print(f"{r.spec.name}: {r.spec.hsv_low}..{r.spec.hsv_high} bands "
              f"{100 * r.true_positive:.1f} % tissue {100 * r.tissue_false_positive:.3f} % "
              f"metal {100 * r.metal_false_positive:.3f} %")
        # the range takes the band's pale and dim pixels too, as the detector's prediction
        # of each band's visible part assumes
        assert r.true_positive > 0.85
        assert r.tissue_false_positive < 1e-3 and r.metal_false_positive < 1e-3
        assert r.other_bands_false_positive < 0.02
        # the learnt hue range lies within the configured one widened by 10 units
        lo, hi = configured[r.spec.name].hsv_low[0], configured[r.spec.name].hsv_high[0]
        assert lo - 10 <= r.spec.hsv_low[0] <= r.spec.hsv_high[0] <= hi + 10


def test_hsv_mask_wraps_through_red():
    from estimator.markers import MarkerSpec

    hsv = np.array([[[175, 200, 200], [3, 200, 200], [90, 200, 200], [3, 20, 200]]], np.uint8)
    red = MarkerSpec("red", (0, 0, 255), (170, 100, 50), (8, 255, 255))
    assert hsv_mask(hsv, red).tolist() == [[True, True, False, False]]


def test_colours_refuse_images_without_instruments(config):
    blank = [np.zeros((576, 720, 3), np.uint8)] * 2
    masks = [({}, np.zeros((576, 720), bool), np.ones((576, 720), bool))] * 2
    with pytest.raises(CalibrationError, match="pixels of bare instrument found"):
        learn_colours(blank, masks, ["green"])


def test_saturation_range_takes_the_bands_pale_pixels_and_not_the_metal():
    # a green band whose part turned from the light is pale (saturation 55-85), beside bare
    # metal (saturation up to ~25) and tissue; the range must take the whole band
    rng = np.random.default_rng(4)
    h, w = 60, 90
    hsv = np.zeros((h, w, 3), np.uint8)
    hsv[:, :30] = np.stack([rng.integers(0, 180, (h, 30)), rng.integers(0, 20, (h, 30)),
                            rng.integers(90, 200, (h, 30))], axis=-1)  # metal
    hsv[:, 30:48] = np.stack([rng.integers(58, 66, (h, 18)), rng.integers(180, 210, (h, 18)),
                              rng.integers(120, 220, (h, 18))], axis=-1)  # band, lit
    hsv[:, 48:60] = np.stack([rng.integers(58, 66, (h, 12)), rng.integers(55, 85, (h, 12)),
                              rng.integers(60, 110, (h, 12))], axis=-1)  # band, pale and dim
    hsv[:, 60:] = np.stack([rng.integers(170, 180, (h, 30)), rng.integers(120, 200, (h, 30)),
                            rng.integers(80, 200, (h, 30))], axis=-1)  # tissue
    image = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    seen = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)  # what the range is learnt from
    cols = np.arange(w)[None, :].repeat(h, axis=0)
    band = (cols >= 30) & (cols < 60)
    masks = [({"green": band}, cols < 30, cols >= 60)]
    (r,) = learn_colours([image], masks, ["green"])
    metal_top = int(seen[:, :30, 1].max())
    assert metal_top < r.spec.hsv_low[1] <= int(seen[:, 48:60, 1].min())
    assert r.true_positive > 0.98
    assert r.metal_false_positive == 0.0 and r.tissue_false_positive == 0.0
    assert r.spec.hsv_low[0] <= 58 and r.spec.hsv_high[0] >= 65
