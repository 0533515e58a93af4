"""``[camera]``, ``[[instruments]]``, ``[tracker]`` and ``[markers]``: what the camera sees and
how the estimator reads it."""

from __future__ import annotations

import math

import numpy as np

from estimator import CameraIntrinsics, InstrumentGeometry, JointLimits, TrackerSettings
from estimator.camera import make_camera
from estimator.errors import EstimatorError
from estimator.markers import PALETTE, MarkerSet, MarkerSpec
from estimator.se3 import is_rotation, rotation_from_euler_xyz, transform

from .reader import Table, is_number, show

__all__ = ["read_camera", "read_instrument", "read_markers", "read_tracker"]

_DISTORTION_TERMS = {"pinhole": 5, "fisheye": 4}


def read_camera(t: Table) -> CameraIntrinsics | None:
    model = t.string("model", tuple(_DISTORTION_TERMS))
    width = t.number("width_px", "pixels", 16, 16384, integer=True)
    height = t.number("height_px", "pixels", 16, 16384, integer=True)
    fx = t.number("fx_px", "pixels", 0, 1e5, lo_open=True)
    fy = t.number("fy_px", "pixels", 0, 1e5, lo_open=True)
    cx = t.number("cx_px", "pixels", 0, width or math.inf)
    cy = t.number("cy_px", "pixels", 0, height or math.inf)
    n_terms = _DISTORTION_TERMS.get(model or "", 0)
    names = "(k1, k2, p1, p2, k3)" if model == "pinhole" else "(k1, k2, k3, k4)"
    distortion = t.vector("distortion", n_terms, names) if n_terms else t.raw("distortion")
    t.finish()
    parts = (model, width, height, fx, fy, cx, cy, distortion)
    if any(p is None for p in parts) or not n_terms:
        return None
    intrinsics = CameraIntrinsics(model, width, height, fx, fy, cx, cy, distortion)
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


def read_instrument(t: Table, index: int) -> InstrumentGeometry | None:
    name = t.string("name")
    bending = t.number("bending_length_mm", "mm", 0, 500, lo_open=True)
    distal = t.number("distal_length_mm", "mm", 0, 500)
    tip = t.number("tip_offset_mm", "mm", 0, distal if distal is not None else 500)
    b_offset = t.number("b_offset_mm", "mm", 0, tip if tip is not None else 500, default=0.0)
    diameter = t.number("diameter_mm", "mm", 0, 50, lo_open=True)
    t.used.add("markers")  # read with [markers]
    T = _exit_pose(t.table("exit"))
    lt = t.table("limits")
    q1 = lt.interval("insertion_mm", "mm", 0, 1000)
    q2 = lt.interval("roll_rad", "rad", -2 * math.pi, 2 * math.pi)
    q3 = lt.interval("bending_rad", "rad", -math.pi, math.pi)
    lt.finish()
    t.finish()
    parts = (name, bending, distal, tip, b_offset, diameter, T, q1, q2, q3)
    if any(p is None for p in parts):
        return None
    limits = JointLimits((q1[0], q2[0], q3[0]), (q1[1], q2[1], q3[1]))
    try:
        return InstrumentGeometry(name, bending, distal, tip, diameter, T, limits, b_offset)
    except EstimatorError as exc:
        t.error("", t.data, f"a consistent geometry ({exc})")
        return None


def read_tracker(t: Table) -> tuple[TrackerSettings, float] | None:
    d = TrackerSettings()
    sigma = t.number("pixel_sigma_px", "pixels", 0, 100, lo_open=True, default=0.5)
    s1 = t.number("prior_insertion_std_mm", "mm", 0, 100, lo_open=True, default=d.prior_std[0])
    s2 = t.number("prior_roll_std_rad", "rad", 0, 10, lo_open=True, default=d.prior_std[1])
    s3 = t.number("prior_bending_std_rad", "rad", 0, 10, lo_open=True, default=d.prior_std[2])
    tau = t.number("offset_correlation_s", "s", 0, 3600, default=d.offset_correlation_s)
    iters = t.number("max_iterations", "", 1, 1000, integer=True, default=d.max_iterations)
    gate = t.number("gate_probability", "", 0.5, 1.0 - 1e-12, default=d.gate_probability)
    gate_scale = t.number("gate_prior_scale", "", 1, 100, default=d.gate_prior_scale)
    max_std = t.number("max_tip_std_mm", "mm", 0, 1000, lo_open=True,
                       default=d.max_tip_std_mm)
    t.finish()
    parts = (sigma, s1, s2, s3, tau, iters, gate, gate_scale, max_std)
    if any(p is None for p in parts):
        return None
    settings = TrackerSettings(prior_std=(s1, s2, s3), offset_correlation_s=tau,
                               max_iterations=iters,
                               gate_probability=gate, gate_prior_scale=gate_scale,
                               max_tip_std_mm=max_std)
    return settings, sigma



def read_markers(t: Table, raw_instruments) -> tuple[MarkerSet, ...] | None:
    """``[markers]``: band width, blob size, the palette; each instrument's colours at A, B, C
    by name (``instruments[i].markers``), by default the palette cyclically shifted by i."""
    width = t.number("width_mm", "mm", 0, 20, lo_open=True, default=2.0)
    min_area = t.number("min_area_px", "pixels", 1, 10_000, integer=True, default=6)
    palette = dict(PALETTE)
    if "palette" in t.data:
        pt = t.table("palette")
        for name in list(pt.data):
            ct = pt.table(name)
            bgr = ct.vector("color_bgr", 3, "BGR 0-255")
            lo = ct.vector("hsv_low", 3, "H 0-179, S 0-255, V 0-255")
            hi = ct.vector("hsv_high", 3, "H 0-179, S 0-255, V 0-255")
            ct.finish()
            values = [v for v in (bgr, lo, hi) if v is not None]
            if len(values) == 3 and all(0 <= x <= 255 for v in values for x in v) and \
                    lo[0] <= 179 and hi[0] <= 179:
                palette[name] = MarkerSpec(name, *(tuple(int(x) for x in v) for v in values))
            elif len(values) == 3:
                ct.error("", ct.data, "colour values in range (H <= 179, others <= 255)")
        pt.finish()
    t.finish()
    if width is None or min_area is None:
        return None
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
        sets.append(MarkerSet(width, tuple(palette[c] for c in chosen), min_area))
    return tuple(sets)

