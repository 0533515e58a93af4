"""``endoservo calibrate camera|exit|markers`` and the rendered data to try them on.

Each command reads its images and readings, runs the estimator's calibration, prints what
became of every image and the figures, and writes its TOML only when the whole result is
trustworthy: a refused calibration (too few images, no board, degenerate poses, readings that
do not match the images) is one line on stderr, exit code 2, and no file.

``render board`` and ``render exit`` write what a user would record for the first two: board
views through the configured camera with each view's true pose, and the instruments at the
calibration poses (each joint approached from below through the simulated backlash) with the
motor readings in ``joints.csv`` and the true joints in ``truth.csv``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from drivers.sim.board import BoardRenderer, board_poses
from drivers.sim.shape import ShapeMismatch
from drivers.sim.transmission import approach
from estimator import make_camera
from estimator.calibration import CalibrationError
from estimator.calibration.board import Board, detect_board
from estimator.calibration.colours import hsv_mask, learn_colours, sample_masks
from estimator.calibration.exit import (
    ExitCalibration,
    ExitOptions,
    calibrate_exits,
    calibration_poses,
)
from estimator.calibration.intrinsics import CameraCalibration, calibrate_camera
from estimator.camera import CameraIntrinsics
from estimator.model import InstrumentModel
from servo.config import Config, format_config

from .images import IMAGE_SUFFIXES, InputError, make_renderer, read_encoders

__all__ = ["camera_command", "exit_command", "markers_command", "render_board_dir",
           "render_exit_dir", "render_exit_views"]


def image_files(folder: Path) -> list[Path]:
    """Sorted PNG/JPEG files of ``folder`` (or of its ``frames/``)."""
    if not folder.is_dir():
        raise InputError(f"{folder}: {'not a folder' if folder.exists() else 'no such folder'}")
    root = folder / "frames" if (folder / "frames").is_dir() else folder
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"{folder}: no PNG or JPEG images")
    return files


# -- camera --------------------------------------------------------------------------------
def camera_command(images: Path, board: Board, model: str, out: Path, log=print) -> int:
    files = image_files(images)
    views, size = [], None
    unreadable: list[tuple[str, str]] = []
    for f in files:
        grey = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            unreadable.append((f.name, "unreadable image"))
            continue
        if size is None:
            size = (grey.shape[1], grey.shape[0])
        elif (grey.shape[1], grey.shape[0]) != size:
            unreadable.append((f.name, f"{grey.shape[1]}x{grey.shape[0]}, the first image is "
                                       f"{size[0]}x{size[1]}"))
            continue
        views.append((f.name, detect_board(grey, board)))
    if size is None:
        raise CalibrationError(f"{images}: no readable image")
    try:
        cal = calibrate_camera(views, size, model)
    finally:
        for name, reason in unreadable:
            log(f"  {name:<28} rejected: {reason}")
    _print_camera(cal, log)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(camera_toml(cal, board, len(files)))
    log(f"camera section written to {out}")
    return 0


def _print_camera(cal: CameraCalibration, log) -> None:
    for v in cal.views:
        if v.used:
            log(f"  {v.name:<28} used      {v.corners:3d} corners  RMS {v.rms_px:.3f} px")
        else:
            log(f"  {v.name:<28} rejected: {v.reason}")
    i, s = cal.intrinsics, cal.std_px
    used = sum(v.used for v in cal.views)
    log(f"{i.model}: {used} of {len(cal.views)} images, RMS {cal.rms_px:.3f} px, board "
        f"orientations spread {cal.tilt_spread_deg:.0f} deg")
    log(f"  fx {i.fx_px:.3f} +/- {s[0]:.3f}  fy {i.fy_px:.3f} +/- {s[1]:.3f}  "
        f"cx {i.cx_px:.3f} +/- {s[2]:.3f}  cy {i.cy_px:.3f} +/- {s[3]:.3f} px")
    log("  distortion " + ", ".join(f"{d:.6g}" for d in i.distortion))


def camera_toml(cal: CameraCalibration, board: Board, images: int) -> str:
    i, s = cal.intrinsics, cal.std_px
    used = sum(v.used for v in cal.views)
    terms = "k1, k2, p1, p2, k3" if i.model == "pinhole" else "k1, k2, k3, k4"
    return "\n".join([
        f"# endoservo calibrate camera: {used} of {images} images of a {board.rows}x"
        f"{board.cols} {board.kind} of {board.square_mm:g} mm squares",
        f"# RMS reprojection {cal.rms_px:.4f} px; 1-sigma fx {s[0]:.3f}, fy {s[1]:.3f}, "
        f"cx {s[2]:.3f}, cy {s[3]:.3f} px",
        "[camera]", f'model = "{i.model}"', f"width_px = {i.width_px}",
        f"height_px = {i.height_px}", f"fx_px = {i.fx_px!r}", f"fy_px = {i.fy_px!r}",
        f"cx_px = {i.cx_px!r}", f"cy_px = {i.cy_px!r}",
        f"distortion = {list(i.distortion)!r}      # {terms}", ""])


# -- exit ----------------------------------------------------------------------------------
def read_sides(joints: Path, frames: int) -> np.ndarray:
    """Per frame, the side its joints approached from: the ``approach`` column (+1 from
    below, -1 from above; one value per frame), +1 for all when the column is absent."""
    sides: dict[int, int] = {}
    with open(joints, newline="") as f:
        reader = csv.DictReader(f)
        if "approach" not in (reader.fieldnames or []):
            return np.ones(frames)
        for row in reader:
            k = int(row["frame"])
            try:
                side = int(row["approach"])
            except ValueError:
                side = 0
            if side not in (1, -1) or sides.get(k, side) != side:
                raise InputError(f"{joints}: frame {k}: approach {row['approach']!r}, expected "
                                 "+1 (from below) or -1 (from above), the same for the frame")
            sides[k] = side
    return np.array([sides[k] for k in range(frames)], float)


def read_exit_input(config: Config, images: Path, joints: Path):
    """Colour images, per image every instrument's joint reading, and the side the joints
    approached from; refuses readings that do not match the images one to one."""
    files = image_files(images)
    names = [g.name for g in config.instruments]
    readings = read_encoders(joints, names)
    frames = sorted({k for k, _ in readings})
    if frames != list(range(len(files))):
        extra = sorted(set(frames) - set(range(len(files))))
        missing = sorted(set(range(len(files))) - set(frames))
        raise InputError(f"{joints}: frames do not match the {len(files)} images in {images}"
                         + (f"; readings for frames {extra[:5]} beyond the images" if extra
                            else "") + (f"; no readings for frames {missing[:5]}" if missing
                                        else ""))
    rows, pictures = [], []
    size = (config.camera.width_px, config.camera.height_px)
    for k, f in enumerate(files):
        lacking = [n for n in names if (k, n) not in readings]
        if lacking:
            raise InputError(f"{joints}: frame {k} ({f.name}) has no reading for {lacking}")
        image = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{f}: unreadable image")
        if (image.shape[1], image.shape[0]) != size:
            raise InputError(f"{f}: {image.shape[1]}x{image.shape[0]}, the camera is "
                             f"{size[0]}x{size[1]}")
        pictures.append(image)
        rows.append([readings[(k, n)] for n in names])
    return pictures, rows, read_sides(joints, len(files))


def exit_command(config: Config, images: Path, joints: Path, out: Path,
                 options: ExitOptions | None = None, log=print) -> int:
    pictures, rows, sides = read_exit_input(config, images, joints)
    results = calibrate_exits(make_camera(config.camera), list(config.instruments),
                              list(config.markers), pictures, rows, sides,
                              options or ExitOptions())
    for r in results:
        _print_exit(r, config, log)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(exit_toml(config, results, len(pictures)))
    log(f"instrument sections written to {out}")
    return 0


def _print_exit(r: ExitCalibration, config: Config, log) -> None:
    g = r.geometry
    nominal = next(x for x in config.instruments if x.name == g.name)
    moved = np.linalg.solve(nominal.T_cam_exit, g.T_cam_exit)
    angle = math.degrees(math.acos(float(np.clip((np.trace(moved[:3, :3]) - 1) / 2, -1, 1))))
    p, ps, rs = g.T_cam_exit[:3, 3], r.position_std_mm, r.rotation_std_deg
    log(f"{g.name}: {r.frames_used} images, {r.markers_used} markers, RMS {r.rms_px:.3f} px")
    log(f"  exit position {p[0]:.3f} {p[1]:.3f} {p[2]:.3f} mm (+/- {ps[0]:.3f} {ps[1]:.3f} "
        f"{ps[2]:.3f}); rotation +/- {rs[0]:.3f} {rs[1]:.3f} {rs[2]:.3f} deg")
    log(f"  moved {np.linalg.norm(moved[:3, 3]):.3f} mm and {angle:.3f} deg from the config")
    log(f"  bending reading offset {math.degrees(r.bending_offset_rad):+.3f} deg"
        + "".join(f"; {k} +/- {v:.4f}" for k, v in r.other_std.items()))
    log(f"  {_bending_length_note(r, nominal)}")
    if np.all(np.isfinite(r.backlash)):
        b = r.backlash
        log(f"  backlash insertion {b[0]:.3f} mm, roll {math.degrees(b[1]):.2f} deg, bending "
            f"{math.degrees(b[2]):.2f} deg")
    else:
        log("  every pose from one side: the exit is biased by half the insertion and roll "
            "backlash (see the README's procedure)")
    worst = np.nanargmax(r.frame_rms_px) if np.isfinite(r.frame_rms_px).any() else None
    if worst is not None:
        log(f"  worst frame {worst}: RMS {r.frame_rms_px[worst]:.3f} px")


def _bending_length_note(r: ExitCalibration, nominal) -> str:
    tested = (f" (the config's {nominal.bending_length_mm:.3f} mm lay {r.bending_length_z:.1f} "
              "standard deviations off)" if math.isfinite(r.bending_length_z) else "")
    if r.bending_length_fitted:
        return f"bending length fitted: {r.geometry.bending_length_mm:.3f} mm{tested}"
    return f"bending length kept at {r.geometry.bending_length_mm:.3f} mm{tested}"


def exit_toml(config: Config, results: list[ExitCalibration], images: int) -> str:
    """The calibrated ``[[instruments]]`` blocks, complete, to replace the config's own."""
    by_name = {r.geometry.name: r for r in results}
    lines = [f"# endoservo calibrate exit: {images} images; replace the [[instruments]] "
             "blocks of the config with these"]
    for k, g0 in enumerate(config.instruments):
        r = by_name[g0.name]
        g = r.geometry
        R, p = g.T_cam_exit[:3, :3], g.T_cam_exit[:3, 3]
        lo, hi = g.limits.lower, g.limits.upper
        markers = [m.name for m in config.markers[k].markers] if config.markers else None
        lines += ["", "[[instruments]]", f'name = "{g.name}"',
                  f"bending_length_mm = {g.bending_length_mm!r}",
                  f"distal_length_mm = {g.distal_length_mm!r}",
                  f"tip_offset_mm = {g.tip_offset_mm!r}", f"b_offset_mm = {g.b_offset_mm!r}",
                  f"diameter_mm = {g.diameter_mm!r}",
                  *([f"markers = {markers!r}".replace("'", '"')] if markers else []),
                  f"# RMS {r.rms_px:.4f} px over {r.markers_used} markers in "
                  f"{r.frames_used} images; bending reading offset "
                  f"{math.degrees(r.bending_offset_rad):+.3f} deg",
                  f"# {_bending_length_note(r, g0)}",
                  *([f"# backlash measured: insertion {r.backlash[0]:.3f} mm, roll "
                     f"{math.degrees(r.backlash[1]):.2f} deg, bending "
                     f"{math.degrees(r.backlash[2]):.2f} deg"]
                    if np.all(np.isfinite(r.backlash)) else []),
                  "", "[instruments.exit]", f"position_mm = {p.tolist()!r}",
                  f"rotation = {R.tolist()!r}",
                  "# 1-sigma position " + " ".join(f"{v:.4f}" for v in r.position_std_mm)
                  + " mm, rotation " + " ".join(f"{v:.4f}" for v in r.rotation_std_deg)
                  + " deg",
                  "", "[instruments.limits]", f"insertion_mm = {[lo[0], hi[0]]!r}",
                  f"roll_rad = {[lo[1], hi[1]]!r}", f"bending_rad = {[lo[2], hi[2]]!r}"]
    return "\n".join(lines) + "\n"


def with_exits(config: Config, results: list[ExitCalibration]) -> Config:
    """``config`` with the calibrated instrument geometries."""
    by_name = {r.geometry.name: r.geometry for r in results}
    return replace(config, instruments=tuple(by_name.get(g.name, g)
                                             for g in config.instruments))


# -- markers -------------------------------------------------------------------------------
def locate_markerless(config: Config, pictures: list[np.ndarray], rows) -> list[list]:
    """Each image's joints per instrument from the marker-less tracker (None where it gives
    no valid estimate): the bands are then found by geometry, whatever their colour."""
    from .images import ImagePipeline

    located = []
    for image, row in zip(pictures, rows, strict=True):
        pipeline = ImagePipeline(config, "markerless")  # stills: no warm start between them
        estimates = pipeline.step(image, list(row), 0.0)
        located.append([e.q.copy() if e.valid else None for e in estimates])
    return located


def learn_marker_colours(config: Config, pictures: list[np.ndarray], rows):
    """Each colour of the config's markers learnt from the images at their joint readings:
    (results, the per-image sample masks, the marker-less joints located per image)."""
    located = locate_markerless(config, pictures, rows)
    camera = make_camera(config.camera)
    models = [InstrumentModel(g) for g in config.instruments]
    masks = [sample_masks(camera, models, list(config.markers), q) for q in located]
    names: list[str] = []
    for ms in config.markers:
        names += [m.name for m in ms.markers if m.name not in names]
    return learn_colours(pictures, masks, names), masks, located


def markers_command(config: Config, images: Path, joints: Path | None, out: Path,
                    preview: Path | None = None, log=print) -> int:
    if joints is None:
        joints = next((p for p in (images / "joints.csv", images / "encoders.csv")
                       if p.is_file()), None)
        if joints is None:
            raise InputError(f"{images}: no joints.csv or encoders.csv beside the images; "
                             "give --joints")
    pictures, rows, _ = read_exit_input(config, images, joints)
    results, masks, located = learn_marker_colours(config, pictures, rows)
    found = sum(q is not None for row in located for q in row)
    log(f"located {found} of {len(located) * len(config.instruments)} instruments in "
        f"{len(pictures)} images (marker-less)")
    preview = preview or out.parent / (out.stem + "_preview")
    preview.mkdir(parents=True, exist_ok=True)
    for r in results:
        s = r.spec
        log(f"  {s.name:<8} HSV {s.hsv_low} .. {s.hsv_high}  from {r.samples} px: selects "
            f"{100 * r.true_positive:.1f} % of its bands, {100 * r.tissue_false_positive:.3f} % "
            f"of tissue, {100 * r.metal_false_positive:.3f} % of metal, "
            f"{100 * r.other_bands_false_positive:.2f} % of other bands")
        cv2.imwrite(str(preview / f"{s.name}.png"),
                    _preview(pictures[r.best_image], masks[r.best_image][0].get(s.name), s))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(markers_toml(config, results, len(pictures)))
    log(f"[markers] section written to {out}; previews in {preview}")
    return 0


def _preview(image: np.ndarray, band: np.ndarray | None, spec) -> np.ndarray:
    """The image dimmed, what the range selects in magenta, the band samples outlined."""
    sel = hsv_mask(cv2.cvtColor(image, cv2.COLOR_BGR2HSV), spec)
    view = (image * 0.45).astype(np.uint8)
    view[sel] = (255, 0, 255)
    if band is not None:
        contours, _ = cv2.findContours(band.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(view, contours, -1, (0, 255, 0), 1)
    return view


def markers_toml(config: Config, results, images: int) -> str:
    first = config.markers[0]
    lines = [f"# endoservo calibrate markers: {images} images", "[markers]",
             f"width_mm = {first.width_mm!r}", f"min_area_px = {first.min_area_px}"]
    for r in results:
        s = r.spec
        lines += ["", f"[markers.palette.{s.name}]", f"color_bgr = {list(s.color_bgr)}",
                  f"hsv_low = {list(s.hsv_low)}", f"hsv_high = {list(s.hsv_high)}",
                  f"# selects {100 * r.true_positive:.1f} % of its bands, "
                  f"{100 * r.tissue_false_positive:.3f} % of tissue, "
                  f"{100 * r.metal_false_positive:.3f} % of metal ({r.samples} samples)"]
    return "\n".join(lines) + "\n"


def with_colours(config: Config, results) -> Config:
    """``config`` with every marker's colour replaced by the learnt one of its name."""
    specs = {r.spec.name: r.spec for r in results}
    sets = tuple(replace(ms, markers=tuple(specs.get(m.name, m) for m in ms.markers))
                 for ms in config.markers)
    return replace(config, markers=sets)


# -- rendered data -------------------------------------------------------------------------
def render_board_dir(config: Config, out: Path, board: Board, count: int, seed: int,
                     blurred: int = 0, camera: CameraIntrinsics | None = None) -> list[Path]:
    """``count`` board views through ``camera`` (default the config's) in ``out/frames``,
    the last ``blurred`` of them out of focus; ``truth.csv`` gives each view's pose."""
    intrinsics = camera or config.camera
    cam = make_camera(intrinsics)
    renderer = BoardRenderer(cam, board, seed)
    poses = board_poses(cam, board, count, seed, whole=board.kind == "chessboard")
    frames = out / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    files = []
    with open(out / "truth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image"] + [f"T{r}{c}" for r in range(3) for c in range(4)])
        for k, T in enumerate(poses):
            blur = 4.0 if k >= count - blurred else 0.7
            view = renderer.render(T, k, blur_sigma_px=blur)
            path = frames / f"board_{k:03d}.png"
            cv2.imwrite(str(path), view.image)
            files.append(path)
            w.writerow([path.name] + [f"{v:.9f}" for v in T[:3].ravel()])
    (out / "camera_truth.toml").write_text(_intrinsics_toml(intrinsics))
    return files


def _intrinsics_toml(i: CameraIntrinsics) -> str:
    return "\n".join(["[camera]", f'model = "{i.model}"', f"width_px = {i.width_px}",
                      f"height_px = {i.height_px}", f"fx_px = {i.fx_px!r}",
                      f"fy_px = {i.fy_px!r}", f"cx_px = {i.cx_px!r}", f"cy_px = {i.cy_px!r}",
                      f"distortion = {list(i.distortion)!r}", ""])


def render_exit_views(config: Config, seed: int, poses: np.ndarray | None = None,
                      mismatch: ShapeMismatch | None = None, both_sides: bool = True):
    """The instruments at the calibration poses (``poses`` (K, 3) for all, or by default
    `calibration_poses`, mirrored for every other instrument), each pose taken from below
    and, with ``both_sides``, again from above, every joint driven through the simulated
    transmission, rendered as stills. Returns (images, motor readings, true joints, sides):
    readings and truth (frames, instruments, 3), sides (frames,) +1 below, -1 above."""
    if poses is None:  # every other instrument mirrored: they bend apart
        base = np.stack([calibration_poses(g.limits, roll_sign=(-1.0) ** i)
                         for i, g in enumerate(config.instruments)], axis=1)
    else:
        base = np.repeat(np.asarray(poses, float)[:, None, :], len(config.instruments), axis=1)
    repeats = 2 if both_sides else 1
    readings = np.repeat(base, repeats, axis=0)
    sides = np.tile([1, -1][:repeats], len(base))
    true = np.empty_like(readings)
    for j, params in enumerate(config.sim.transmissions):
        overshoot = 2.0 * params.backlash + 2.0 * params.friction + 1e-3
        for i in range(readings.shape[1]):
            true[:, i, j] = approach(params, list(readings[:, i, j]), list(sides), overshoot)
    renderer = make_renderer(config, seed, mismatch=mismatch)
    images = [renderer.render(list(true[k]), k, at_rest=True)[0] for k in range(len(readings))]
    return images, readings, true, sides


def render_exit_dir(config: Config, out: Path, seed: int, poses: np.ndarray | None = None,
                    both_sides: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """`render_exit_views` written as a recording: ``frames/``, the motor readings with the
    side each pose was approached from in ``joints.csv``, the true joints in ``truth.csv``;
    returns (readings, true joints)."""
    names = [g.name for g in config.instruments]
    images, readings, true, sides = render_exit_views(config, seed, poses,
                                                      both_sides=both_sides)
    frames = out / "frames"
    frames.mkdir(parents=True, exist_ok=True)
    with open(out / "joints.csv", "w", newline="") as jf, \
            open(out / "truth.csv", "w", newline="") as tf:
        jw, tw = csv.writer(jf), csv.writer(tf)
        header = ["frame", "time_s", "instrument", "q1_mm", "q2_rad", "q3_rad"]
        jw.writerow(header + ["approach"])
        tw.writerow(header)
        for k, image in enumerate(images):
            cv2.imwrite(str(frames / f"frame_{k:06d}.png"), image)
            for i, n in enumerate(names):
                jw.writerow([k, f"{k:.1f}", n, *(f"{v:.6f}" for v in readings[k, i]),
                             int(sides[k])])
                tw.writerow([k, f"{k:.1f}", n, *(f"{v:.6f}" for v in true[k, i])])
    (out / "config.toml").write_text(format_config(config))
    return readings, true
