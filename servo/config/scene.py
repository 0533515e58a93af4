"""``[camera]``, ``[[instruments]]``, ``[tracker]`` and ``[markers]``: what the camera sees and
how the estimator reads it."""

from __future__ import annotations

import math

import numpy as np

from estimator import CameraIntrinsics, InstrumentGeometry, JointLimits, TrackerSettings
from estimator.camera import make_camera
from estimator.errors import EstimatorError
from estimator.markers import PALETTE, MarkerSet, MarkerSpec, default_markers
from estimator.modelerror import ModelError
from estimator.se3 import is_rotation, rotation_from_euler_xyz, transform

from .keys import REQUIRED, Key, build, read_keys
from .reader import Table, is_number, show

__all__ = ["CAMERA_KEYS", "INSTRUMENT_KEYS", "MARKERS_KEYS", "TRACKER_KEYS", "default_tracker",
           "read_camera", "read_instrument", "read_markers", "read_tracker"]

_DISTORTION_TERMS = {"pinhole": 5, "fisheye": 4}


CAMERA_KEYS = (
    Key("model", "", '`"fisheye"` (Kannala–Brandt, as `cv2.fisheye`; wide-angle endoscopes) '
        "or `\"pinhole\"` (OpenCV's `projectPoints` model)", "model", kind="choice",
        choices=tuple(_DISTORTION_TERMS), default=REQUIRED),
    Key("width_px", "pixels", "sensor width", "width_px", kind="integer", lo=16, hi=16384,
        default=REQUIRED),
    Key("height_px", "pixels", "sensor height", "height_px", kind="integer", lo=16, hi=16384,
        default=REQUIRED),
    Key("fx_px", "pixels", "focal length along x", "fx_px", lo=0, hi=1e5, lo_open=True,
        default=REQUIRED),
    Key("fy_px", "pixels", "focal length along y", "fy_px", lo=0, hi=1e5, lo_open=True,
        default=REQUIRED),
    Key("cx_px", "pixels", "principal point x, from 0 to `width_px`", "cx_px", lo=0,
        hi="width_px", default=REQUIRED),
    Key("cy_px", "pixels", "principal point y, from 0 to `height_px`", "cy_px", lo=0,
        hi="height_px", default=REQUIRED),
    Key("distortion", "", "fisheye: `[k1, k2, k3, k4]`; pinhole: `[k1, k2, p1, p2, k3]`. "
        "Must be one-to-one out to the image corners", "distortion", kind="custom",
        default=REQUIRED),
)


def read_camera(t: Table) -> CameraIntrinsics | None:
    v = read_keys(t, CAMERA_KEYS)
    model = t.data.get("model") if v is None else v["model"]
    n_terms = _DISTORTION_TERMS.get(model, 0) if isinstance(model, str) else 0
    names = "(k1, k2, p1, p2, k3)" if model == "pinhole" else "(k1, k2, k3, k4)"
    distortion = t.vector("distortion", n_terms, names) if n_terms else t.raw("distortion")
    t.finish()
    if v is None or distortion is None or not n_terms:
        return None
    intrinsics = CameraIntrinsics(v["model"], v["width_px"], v["height_px"], v["fx_px"],
                                  v["fy_px"], v["cx_px"], v["cy_px"], distortion)
    try:
        camera = make_camera(intrinsics)
    except EstimatorError as exc:
        t.error("", t.data, f"a usable camera ({exc})")
        return None
    if not math.isfinite(camera.diagonal_fov_deg()):
        t.error("distortion", list(distortion),
                "a distortion that is one-to-one out to the image corners")
        return None
    return intrinsics


def _exit_pose(t: Table) -> np.ndarray | None:
    position = t.vector("position_mm", 3, "mm")
    has_matrix, has_euler = "rotation" in t.data, "euler_xyz_deg" in t.data
    R = None
    if has_matrix == has_euler:
        t.error("", t.data, "exactly one of 'rotation' (3x3 matrix) or 'euler_xyz_deg'")
        t.used.update({"rotation", "euler_xyz_deg"})
    elif has_matrix:
        value = t.raw("rotation")
        ok = (isinstance(value, list) and len(value) == 3
              and all(isinstance(r, list) and len(r) == 3 and all(
                  is_number(v) for v in r) for r in value))
        if ok and is_rotation(np.array(value, dtype=float)):
            R = np.array(value, dtype=float)
        else:
            t.error("rotation", value, "a 3x3 rotation matrix (orthonormal rows, det +1, "
                                       "to 1e-6)")
    else:
        angles = t.vector("euler_xyz_deg", 3, "degrees (intrinsic x-y'-z'')")
        if angles is not None:
            R = rotation_from_euler_xyz(np.radians(angles))
    t.finish()
    if position is None or R is None:
        return None
    return transform(R, np.array(position))


INSTRUMENT_KEYS = (
    Key("name", "", "the instrument's name in logs, CSV and reports", "name", kind="string",
        default=REQUIRED),
    Key("bending_length_mm", "mm", "arc length L of the constant-curvature bending section",
        "bending_length_mm", lo=0, hi=500, lo_open=True, default=REQUIRED),
    Key("distal_length_mm", "mm", "length of the rigid distal part after the bend",
        "distal_length_mm", lo=0, hi=500, default=REQUIRED),
    Key("tip_offset_mm", "mm", "point C (the tip marker, \"the tip\") along the distal part "
        "from the end of the bend, from 0 to `distal_length_mm`", "tip_offset_mm", lo=0,
        hi="distal_length_mm", default=REQUIRED),
    Key("b_offset_mm", "mm", "point B along the distal part, from 0 to `tip_offset_mm`; 0 "
        "puts B at the end of the bend as in the reference method", "b_offset_mm", lo=0,
        hi="tip_offset_mm", default=0.0),
    Key("diameter_mm", "mm", "instrument diameter (rendering, marker bands)", "diameter_mm",
        lo=0, hi=50, lo_open=True, default=REQUIRED),
    Key("markers", "names", "the band colours at A, B, C, from the `[markers]` palette; the "
        "default shifts green, blue, yellow cyclically per instrument so that bands meeting "
        "where instruments cross differ in colour", kind="custom",
        shown="palette shifted by the instrument's index"),
)


def read_instrument(t: Table, index: int) -> InstrumentGeometry | None:
    v = read_keys(t, INSTRUMENT_KEYS)
    t.used.add("markers")  # read with [markers]
    T = _exit_pose(t.table("exit"))
    lt = t.table("limits")
    q1 = lt.interval("insertion_mm", "mm", 0, 1000)
    q2 = lt.interval("roll_rad", "rad", -2 * math.pi, 2 * math.pi)
    q3 = lt.interval("bending_rad", "rad", -math.pi, math.pi)
    lt.finish()
    t.finish()
    if v is None or T is None or q1 is None or q2 is None or q3 is None:
        return None
    limits = JointLimits((q1[0], q2[0], q3[0]), (q1[1], q2[1], q3[1]))
    try:
        return InstrumentGeometry(v["name"], v["bending_length_mm"], v["distal_length_mm"],
                                  v["tip_offset_mm"], v["diameter_mm"], T, limits,
                                  v["b_offset_mm"])
    except EstimatorError as exc:
        t.error("", t.data, f"a consistent geometry ({exc})")
        return None


TRACKER_KEYS = (
    Key("pixel_sigma_px", "pixels", "detection noise (1σ) assumed when a detector reports none",
        "pixel_sigma_px", lo=0, hi=100, lo_open=True),
    Key("prior_insertion_std_mm", "mm", "1σ backlash uncertainty of the encoder-predicted "
        "insertion q1", "settings.prior_std.0", lo=0, hi=100, lo_open=True),
    Key("prior_roll_std_rad", "rad", "same for roll q2; holds roll where it is unobservable "
        "(straight instrument) and keeps the branch", "settings.prior_std.1", lo=0, hi=10,
        lo_open=True),
    Key("prior_bending_std_rad", "rad", "same for the bending angle q3",
        "settings.prior_std.2", lo=0, hi=10, lo_open=True),
    Key("offset_correlation_s", "s", "how long the encoders' error (backlash, tendon stretch) "
        "stays correlated: a frame too uncertain to be valid (the tip's end hidden) is fitted "
        "again with the offset the last valid fit of the same points measured, fading with "
        "this time constant to the plain prior, if its own fit agrees with it (99 % "
        "chi-square) and, marker-less, C is not predicted behind the other instrument; 0 "
        "turns this off (the shipped configs use 0.5)", "settings.offset_correlation_s",
        lo=0, hi=3600),
    Key("max_iterations", "", "Levenberg–Marquardt iterations per frame; an estimate that has "
        "not converged is invalid", "settings.max_iterations", kind="integer", lo=1, hi=1000),
    Key("gate_probability", "", "chi-square (2 dof) quantile of the outlier gates: before the "
        "fit against the encoder prediction, after it on each point's residual",
        "settings.gate_probability", lo=0.5, hi=1.0 - 1e-12),
    Key("gate_prior_scale", "", "the pre-fit gate widens the prior spread by this factor "
        "(backlash is a dead band with heavy tails; the projection is not linear over "
        "several sigmas of roll)", "settings.gate_prior_scale", lo=1, hi=100),
    Key("max_tip_std_mm", "mm", "an estimate whose tip spread `sqrt(trace(cov_tip))` exceeds "
        "this is invalid (reason `UNCERTAIN`): the servo must not act on a worse one",
        "settings.max_tip_std_mm", lo=0, hi=1000, lo_open=True),
    Key("model_focal_std", "", "what the model may be off by, counted in every estimate's "
        "covariance (estimator/modelerror.py), 1σ: the focal lengths' common scale, as a "
        "fraction (a calibration leaves about 1 %); 0 for all five claims an exact model",
        "settings.model_error.focal", lo=0, hi=0.5),
    Key("model_centre_std_px", "pixels", "same for each axis of the principal point",
        "settings.model_error.centre_px", lo=0, hi=100),
    Key("model_exit_std_deg", "degrees", "same for each axis of the channel exit's rotation "
        "(its calibration, the play of the instrument in its channel)",
        "settings.model_error.exit_deg", lo=0, hi=10),
    Key("model_exit_std_mm", "mm", "same for each axis of the channel exit's position",
        "settings.model_error.exit_mm", lo=0, hi=10),
    Key("model_curvature_std", "", "same for each of the two Legendre coefficients of the "
        "curvature's profile along the bend (a fraction of its mean: 0.1 is a 10 % tilt of "
        "the profile)", "settings.model_error.curvature", lo=0, hi=1),
    Key("learn_model", "", "learn those parameters online from what the fits leave "
        "unexplained (three points over-determine three joints) and correct each estimate "
        "by them; false counts them in the covariance only", "settings.learn_model",
        kind="bool"),
)

# a platform's calibration leaves about this much (the product's default; the estimator's
# own default is the exact model)
PLATFORM_MODEL_ERROR = ModelError(focal=0.01, centre_px=1.5, exit_deg=0.5, exit_mm=0.2,
                                  curvature=0.1)


def default_tracker() -> dict:
    """The ``[tracker]`` section's settings: the tracker's, and the pixel noise assumed."""
    return {"settings": TrackerSettings(model_error=PLATFORM_MODEL_ERROR),
            "pixel_sigma_px": 0.5}


def read_tracker(t: Table) -> tuple[TrackerSettings, float] | None:
    base = default_tracker()
    values = read_keys(t, TRACKER_KEYS, base)
    t.finish()
    if values is None:
        return None
    section = build(base, TRACKER_KEYS, values)
    return section["settings"], section["pixel_sigma_px"]


MARKERS_KEYS = (
    Key("width_mm", "mm", "band width along the instrument", "width_mm", lo=0, hi=20,
        lo_open=True),
    Key("min_area_px", "pixels", "smallest blob the detector considers", "min_area_px",
        kind="integer", lo=1, hi=10_000),
)


def _int3(v: tuple) -> tuple[int, int, int]:
    return int(v[0]), int(v[1]), int(v[2])


def read_markers(t: Table, raw_instruments) -> tuple[MarkerSet, ...] | None:
    """``[markers]``: band width, blob size, the palette; each instrument's colours at A, B, C
    by name (``instruments[i].markers``), by default the palette cyclically shifted by i."""
    v = read_keys(t, MARKERS_KEYS, default_markers())
    palette = dict(PALETTE)
    if "palette" in t.data:
        pt = t.table("palette")
        for name in list(pt.data):
            ct = pt.table(name)
            bgr = ct.vector("color_bgr", 3, "BGR 0-255")
            lo = ct.vector("hsv_low", 3, "H 0-179, S 0-255, V 0-255")
            hi = ct.vector("hsv_high", 3, "H 0-179, S 0-255, V 0-255")
            ct.finish()
            if bgr is None or lo is None or hi is None:
                continue
            if all(0 <= x <= 255 for vec in (bgr, lo, hi) for x in vec) and \
                    lo[0] <= 179 and hi[0] <= 179:
                palette[name] = MarkerSpec(name, _int3(bgr), _int3(lo), _int3(hi))
            else:
                ct.error("", ct.data, "colour values in range (H <= 179, others <= 255)")
        pt.finish()
    t.finish()
    if v is None:
        return None
    width, min_area = v["width_mm"], v["min_area_px"]
    names = tuple(palette)
    sets = []
    for i, item in enumerate(raw_instruments):
        chosen = item.get("markers") if isinstance(item, dict) else None
        if chosen is None:
            base = ("green", "blue", "yellow")
            chosen = [base[(k + i) % 3] for k in range(3)]
        if not (isinstance(chosen, list) and len(chosen) == 3 and all(
                isinstance(c, str) and c in palette for c in chosen)):
            t.errors.append(f"{t.source}: instruments[{i}].markers = {show(chosen)}: expected "
                            f"3 colour names for A, B, C from {list(names)}")
            return None
        a, b, c = (palette[c] for c in chosen)
        sets.append(MarkerSet(width, (a, b, c), min_area))
    return tuple(sets)

