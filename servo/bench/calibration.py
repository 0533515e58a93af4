"""``endoservo bench calibration``: the three calibrations on rendered data, against truth.

- **camera**: 20 board views (the last 2 out of focus, which must not be used) through the
  configured fisheye and through a distorted pinhole, for a chessboard and a ChArUco board;
  the recovered focal lengths (%), principal point (px) and RMS;
- **exit**: the instruments rendered at the calibration poses, each pose taken from below
  and from above through the simulated backlash, the estimator's config started 0.8 mm and
  1.5 deg (1 sigma per axis) off each exit; the recovered exit against the true one, the
  measured backlash against the transmission's;
- **markers**: the colour ranges learnt from those images (bands located by the marker-less
  tracker), their rates on the bands, tissue and metal;
- the exit fitted the same way to the true projections of A, B, C (no detection): what the
  constant-curvature model alone can do in that world;
- **end to end**: the `bench images` sequence through the configured fisheye, in two worlds
  (the true shape equal to the model; the realistic one of curvature +/-15 % and exit play),
  with the estimator given the true configs (the exact camera, the true exits with their
  play, the configured colours), then the configs calibrated as a user would: camera from
  the ChArUco views, exits and colours from images rendered in the same world. The ratio of
  tip RMS per axis, calibrated over true, over the estimates both arms report valid (the
  target's figure: the same frames), beside each arm's RMS over its own valid estimates and
  how many estimates only one arm gave. Over their own frames, an arm that is valid more
  often is charged for the harder frames the other declined.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys

import numpy as np

from drivers.sim.board import BoardRenderer, board_poses
from estimator import make_camera
from estimator.calibration.board import Board, detect_board
from estimator.calibration.exit import ExitOptions, calibrate_exits, fit_exit
from estimator.calibration.intrinsics import calibrate_camera
from estimator.camera import CameraIntrinsics
from estimator.se3 import exp_twist
from servo.app.calibrate import learn_marker_colours, render_exit_views, with_colours, with_exits
from servo.app.images import ShapeMismatch, make_renderer
from servo.bench.images import AXES, run_sequence
from servo.config import Config

TARGET_FOCAL_PCT, TARGET_PP_PX = 0.5, 1.0
TARGET_EXIT_MM, TARGET_EXIT_DEG = 0.2, 0.2
TARGET_RATIO = 1.10
REALISTIC = ShapeMismatch(0.15, 0.8, 0.3)


def distorted_pinhole(config: Config) -> CameraIntrinsics:
    c = config.camera
    return CameraIntrinsics("pinhole", c.width_px, c.height_px, 420.0, 418.0,
                            (c.width_px - 1) / 2 + 2.5, (c.height_px - 1) / 2 - 3.0,
                            (-0.25, 0.08, 0.001, -0.0005, -0.01))


def camera_case(intrinsics: CameraIntrinsics, kind: str, seed: int, views: int = 20,
                blurred: int = 2) -> dict:
    cam = make_camera(intrinsics)
    board = Board(kind, 7, 9, 2.0)
    renderer = BoardRenderer(cam, board, seed)
    poses = board_poses(cam, board, views, seed, whole=kind == "chessboard")
    detections = []
    for k, T in enumerate(poses):
        view = renderer.render(T, k, blur_sigma_px=2.0 if k >= views - blurred else 0.7)
        detections.append((f"view{k:02d}", detect_board(view.image, board)))
    cal = calibrate_camera(detections, (intrinsics.width_px, intrinsics.height_px),
                           intrinsics.model)
    i = cal.intrinsics
    return {"model": intrinsics.model, "board": kind, "intrinsics": i,
            "fx_pct": 100 * (i.fx_px / intrinsics.fx_px - 1),
            "fy_pct": 100 * (i.fy_px / intrinsics.fy_px - 1),
            "cx_px": i.cx_px - intrinsics.cx_px, "cy_px": i.cy_px - intrinsics.cy_px,
            "rms_px": cal.rms_px, "used": sum(v.used for v in cal.views),
            "rejected": {v.name: v.reason for v in cal.views if not v.used},
            "blurred_used": sum(1 for v in cal.views[views - blurred:] if v.used),
            "blurred_flagged": sum(1 for v in cal.views[views - blurred:]
                                   if v.reason.startswith("blurred"))}


def perturbed(config: Config, seed: int) -> Config:
    """The config with each exit 0.8 mm and 1.5 deg (1 sigma per axis) off: a CAD guess."""
    rng = np.random.default_rng(seed + 101)
    inst = []
    for g in config.instruments:
        xi = np.concatenate([np.radians(rng.normal(0.0, 1.5, 3)), rng.normal(0.0, 0.8, 3)])
        inst.append(dataclasses.replace(g, T_cam_exit=g.T_cam_exit @ exp_twist(xi)))
    return dataclasses.replace(config, instruments=tuple(inst))


def true_exits(config: Config, shapes) -> Config:
    """``config`` with the exits of the renderer's true ``shapes`` (the play included):
    what a perfect calibration would find."""
    return dataclasses.replace(config, instruments=tuple(
        dataclasses.replace(g, T_cam_exit=s.T_cam_exit)
        for g, s in zip(config.instruments, shapes, strict=True)))


def exit_case(truth: Config, start: Config, seed: int, mismatch: ShapeMismatch | None,
              camera: CameraIntrinsics) -> dict:
    images, readings, true, sides = render_exit_views(truth, seed, mismatch=mismatch)
    results = calibrate_exits(make_camera(camera), list(start.instruments), list(start.markers),
                              images, list(readings), sides)
    shapes = make_renderer(truth, seed, mismatch=mismatch).shapes
    physical = true_exits(truth, shapes)
    # the same fit on the true projections of A, B, C, with the configured bending length:
    # what the model alone can do with it
    cam = make_camera(camera)
    ideal_fit = []
    for i, shape in enumerate(shapes):
        uv = np.array([cam.project(shape.points(q))[0] for q in true[:, i]])
        ideal_fit.append(fit_exit(cam, start.instruments[i], start.instruments[i], None,
                                  readings[:, i], sides, uv, np.full(uv.shape[:2], 0.5),
                                  ExitOptions(fit_bending_length=False)))
    # the backlash the transmission leaves, from both sides: half a band each way
    band = np.array([2 * (t.backlash / 2 + t.friction) for t in truth.sim.transmissions])
    rows = []
    for i, (g, r) in enumerate(zip(physical.instruments, results, strict=True)):
        err = np.linalg.solve(g.T_cam_exit, r.geometry.T_cam_exit)
        start_err = np.linalg.solve(g.T_cam_exit, start.instruments[i].T_cam_exit)
        pure = np.linalg.solve(g.T_cam_exit, ideal_fit[i].geometry.T_cam_exit)
        rows.append({"name": g.name, "position_mm": float(np.linalg.norm(err[:3, 3])),
                     "true_pixels_position_mm": float(np.linalg.norm(pure[:3, 3])),
                     "true_pixels_angle_deg": _angle_deg(pure[:3, :3]),
                     "angle_deg": _angle_deg(err[:3, :3]),
                     "start_position_mm": float(np.linalg.norm(start_err[:3, 3])),
                     "start_angle_deg": _angle_deg(start_err[:3, :3]),
                     "bending_offset_error_deg": math.degrees(r.bending_offset_rad),
                     "backlash": r.backlash.tolist(), "true_backlash": band.tolist(),
                     "rms_px": r.rms_px, "markers": r.markers_used,
                     "position_std_mm": float(r.position_std_mm.max()),
                     "angle_std_deg": float(r.rotation_std_deg.max())})
    return {"instruments": rows, "results": results, "images": images,
            "readings": readings, "truth": physical}


def paired_rms(a: np.ndarray, b: np.ndarray) -> tuple[dict, dict]:
    """Per-axis tip RMS of two arms' errors (frames, instruments, 3), NaN where an arm gave
    no valid estimate, over the estimates both gave."""
    both = np.isfinite(a[..., 0]) & np.isfinite(b[..., 0])
    if not both.any():
        nan = dict.fromkeys(AXES, math.nan)
        return nan, dict(nan)
    def rms(e: np.ndarray) -> dict:
        return dict(zip(AXES, np.sqrt(np.mean(e[both] ** 2, axis=0)).tolist(), strict=True))

    return rms(a), rms(b)


def _angle_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def colour_case(config: Config, images, readings) -> list:
    return learn_marker_colours(config, images, list(readings))[0]


def run(config: Config, seed: int = 0, frames: int = 300, log=print) -> dict:
    out: dict = {"seed": seed, "camera": [], "frames": frames}
    for intrinsics in (config.camera, distorted_pinhole(config)):
        for kind in ("chessboard", "charuco"):
            log(f"  camera: {intrinsics.model}, {kind} ...")
            out["camera"].append(camera_case(intrinsics, kind, seed))
    calibrated_camera = next(c["intrinsics"] for c in out["camera"]
                             if c["model"] == config.camera.model and c["board"] == "charuco")
    start = perturbed(config, seed)
    log("  exit: rendered at the calibration poses, the true shape equal to the model ...")
    ideal = exit_case(config, start, seed, None, config.camera)
    out["exit"] = ideal["instruments"]
    out["end_to_end"] = {}
    for world_name, mismatch in (("model", None), ("realistic", REALISTIC)):
        log(f"  end to end, {world_name} world: calibrating exits and colours with the "
            "calibrated camera ...")
        cal_config = dataclasses.replace(start, camera=calibrated_camera)
        world = exit_case(config, cal_config, seed, mismatch, calibrated_camera)
        cal_config = with_exits(cal_config, world["results"])
        colours = colour_case(cal_config, world["images"], world["readings"])
        if world_name == "realistic":
            out["markers"] = [{"name": r.spec.name, "hsv_low": r.spec.hsv_low,
                               "hsv_high": r.spec.hsv_high, "true_positive": r.true_positive,
                               "tissue_false_positive": r.tissue_false_positive,
                               "metal_false_positive": r.metal_false_positive}
                              for r in colours]
        cal_config = with_colours(cal_config, colours)
        truth_spec = {"camera": config.camera, "estimator_camera": config.camera,
                      "mismatch": mismatch or ShapeMismatch()}
        cal_spec = {**truth_spec, "estimator_camera": calibrated_camera}
        log(f"  end to end, {world_name} world: {frames} frames with the true configs, then "
            "the calibrated ones ...")
        arms = {"true": run_sequence(config, truth_spec, seed, frames,
                                     estimator_config=world["truth"]),
                "calibrated": run_sequence(config, cal_spec, seed, frames,
                                           estimator_config=cal_config)}
        for method in ("marker", "markerless"):
            t = arms["true"]["methods"][method]
            c = arms["calibrated"]["methods"][method]
            et, ec = t["errors_by_frame_mm"], c["errors_by_frame_mm"]
            both = np.isfinite(et[..., 0]) & np.isfinite(ec[..., 0])
            paired = dict(zip(("true", "cal"), paired_rms(et, ec), strict=True))
            out["end_to_end"][f"{world_name}, {method}"] = {
                "true_rms_mm": t["rms_mm"], "calibrated_rms_mm": c["rms_mm"],
                "ratio_own_frames": {a: c["rms_mm"][a] / t["rms_mm"][a] for a in AXES},
                "paired_estimates": int(both.sum()),
                "only_true_valid": int(np.sum(np.isfinite(et[..., 0]) & ~both)),
                "only_calibrated_valid": int(np.sum(np.isfinite(ec[..., 0]) & ~both)),
                "true_paired_rms_mm": paired["true"], "calibrated_paired_rms_mm": paired["cal"],
                "ratio": {a: paired["cal"][a] / paired["true"][a] for a in AXES},
                "true_valid": t["valid_fraction"], "calibrated_valid": c["valid_fraction"],
                "exit_error_mm": [e["position_mm"] for e in world["instruments"]],
                "exit_error_deg": [e["angle_deg"] for e in world["instruments"]],
                "true_pixels_exit_error_mm": [e["true_pixels_position_mm"]
                                              for e in world["instruments"]],
                "true_pixels_exit_error_deg": [e["true_pixels_angle_deg"]
                                               for e in world["instruments"]]}
    return out


def print_table(r: dict) -> None:
    ok = lambda c: "ok" if c else "MISSED"  # noqa: E731
    print(f"\ncalibration benchmark, seed {r['seed']}")
    print(f"\n{'camera':<24}{'fx %':>9}{'fy %':>9}{'cx px':>8}{'cy px':>8}{'RMS px':>8}"
          f"{'used':>6}  rejected")
    for c in r["camera"]:
        reasons = sorted({v.split(" (")[0] for v in c["rejected"].values()})
        print(f"{c['model'] + ', ' + c['board']:<24}{c['fx_pct']:9.3f}{c['fy_pct']:9.3f}"
              f"{c['cx_px']:8.3f}{c['cy_px']:8.3f}{c['rms_px']:8.3f}{c['used']:6d}  "
              f"{len(c['rejected'])}: {', '.join(reasons)}")
    print(f"\n{'exit error':<12}{'mm':>8}{'deg':>8}{'start mm':>10}{'start deg':>10}"
          f"{'d3 deg':>8}{'RMS px':>8}   backlash measured (true): mm, deg, deg")
    for e in r["exit"]:
        b, t = e["backlash"], e["true_backlash"]
        print(f"{e['name']:<12}{e['position_mm']:8.3f}{e['angle_deg']:8.3f}"
              f"{e['start_position_mm']:10.3f}{e['start_angle_deg']:10.3f}"
              f"{e['bending_offset_error_deg']:8.3f}{e['rms_px']:8.3f}   "
              f"{b[0]:.3f} ({t[0]:.3f}), {math.degrees(b[1]):.2f} ({math.degrees(t[1]):.2f}), "
              f"{math.degrees(b[2]):.2f} ({math.degrees(t[2]):.2f})")
    print(f"\n{'markers':<10}{'HSV low':>16}{'HSV high':>18}{'bands %':>9}{'tissue %':>10}"
          f"{'metal %':>9}")
    for m in r["markers"]:
        print(f"{m['name']:<10}{str(m['hsv_low']):>16}{str(m['hsv_high']):>18}"
              f"{100 * m['true_positive']:9.1f}{100 * m['tissue_false_positive']:10.3f}"
              f"{100 * m['metal_false_positive']:9.3f}")
    print(f"\n{'end to end, tip RMS mm':<40}{'x':>8}{'y':>8}{'z':>8}{'valid':>8}"
          "   calibrated exits' error")
    for key, e in r["end_to_end"].items():
        for arm in ("true", "calibrated"):
            v = e[f"{arm}_rms_mm"]
            extra = ("   " + ", ".join(f"{a:.2f} mm {b:.2f} deg" for a, b in zip(
                e["exit_error_mm"], e["exit_error_deg"], strict=True))
                if arm == "calibrated" else "")
            print(f"{key + ', ' + arm:<40}" + "".join(f"{v[a]:8.3f}" for a in AXES)
                  + f"{100 * e[f'{arm}_valid']:7.1f}%" + extra)
        print(f"{'  ratio, each over its own valid frames':<40}"
              + "".join(f"{e['ratio_own_frames'][a]:8.3f}" for a in AXES)
              + "   exits fitted to the true pixels, configured bending length: "
              + ", ".join(
                  f"{a:.2f} mm {b:.2f} deg" for a, b in zip(
                      e["true_pixels_exit_error_mm"], e["true_pixels_exit_error_deg"],
                      strict=True)))
        for arm, name in (("true", "true"), ("calibrated", "calibrated")):
            v = e[f"{arm}_paired_rms_mm"]
            print(f"{'  ' + name + ', frames valid in both':<40}"
                  + "".join(f"{v[a]:8.3f}" for a in AXES))
        print(f"{'  ratio, frames valid in both':<40}"
              + "".join(f"{e['ratio'][a]:8.3f}" for a in AXES)
              + f"   {e['paired_estimates']} estimates; valid in one arm only: true "
                f"{e['only_true_valid']}, calibrated {e['only_calibrated_valid']}")
    print(f"\n{'target':<58}{'measured':>10}  status")
    focal = max(max(abs(c["fx_pct"]), abs(c["fy_pct"])) for c in r["camera"])
    pp = max(max(abs(c["cx_px"]), abs(c["cy_px"])) for c in r["camera"])
    blur = all(c["blurred_used"] == 0 for c in r["camera"])
    flagged = sum(c["blurred_flagged"] for c in r["camera"])
    print(f"{'focal length within 0.5 %, both models, both boards':<58}{focal:>9.3f}%  "
          f"{ok(focal <= TARGET_FOCAL_PCT)}")
    print(f"{'principal point within 1 px':<58}{pp:>8.3f}px  {ok(pp <= TARGET_PP_PX)}")
    print(f"{'out-of-focus views never used (blurred or not found)':<58}"
          f"{'none used' if blur else 'USED':>10}  {ok(blur)}  ({flagged} flagged blurred)")
    mm = max(e["position_mm"] for e in r["exit"])
    deg = max(e["angle_deg"] for e in r["exit"])
    print(f"{'exit position within 0.2 mm':<58}{mm:>8.3f}mm  {ok(mm <= TARGET_EXIT_MM)}")
    print(f"{'exit rotation within 0.2 deg':<58}{deg:>7.3f}deg  {ok(deg <= TARGET_EXIT_DEG)}")
    for key, e in r["end_to_end"].items():
        worst = max(e["ratio"].values())
        print(f"{f'{key}: calibrated within 10 % of true, every axis':<58}"
              f"{worst:>10.3f}  {ok(worst <= TARGET_RATIO)}")


def main(config: Config, as_json: bool, seed: int = 0) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench calibration: config {config.source}, seed {seed}")
    result = run(config, seed, log=log)
    if as_json:
        def plain(v):
            if isinstance(v, CameraIntrinsics):
                return v.__dict__
            return str(v)
        print(json.dumps(result, indent=2, default=plain))
    else:
        print_table(result)
    return 0
