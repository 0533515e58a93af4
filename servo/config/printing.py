"""The resolved config printed as TOML in the file's own keys, defaults filled in: each
section's keys from its declaration (`keys.Key`), the structure (exit pose, limits, nodes,
palette) and the derived figures written here."""

from __future__ import annotations

import math

import numpy as np

from estimator.camera import make_camera

from .can import CAN_KEYS, JOINT_KEYS, JOINT_UNITS
from .keys import format_keys, toml_value
from .model import Config
from .ros2 import ROS2_KEYS
from .scene import CAMERA_KEYS, INSTRUMENT_KEYS, MARKERS_KEYS, TRACKER_KEYS
from .servo import SERVO_KEYS
from .sim import CAMERA_ERROR_KEYS, SHAPE_KEYS, SIM_KEYS

__all__ = ["format_config"]


def format_config(config: Config) -> str:
    """The resolved config as TOML in the file's own keys, defaults filled in, with derived
    figures as comments; `parse_config` reads it back to an equal config."""
    c = config.camera
    fov = make_camera(c).diagonal_fov_deg()
    lines = [f"# resolved from {config.source}", "", "[camera]",
             *format_keys(CAMERA_KEYS, c, {"distortion": list(c.distortion)}),
             f"# diagonal field of view {fov:.1f} deg", "", "[tracker]",
             *format_keys(TRACKER_KEYS, {"settings": config.tracker,
                                         "pixel_sigma_px": config.pixel_sigma_px})]
    for k, g in enumerate(config.instruments):
        R, p = g.T_cam_exit[:3, :3], g.T_cam_exit[:3, 3]
        tilt = math.degrees(math.acos(float(np.clip(R[2, 2], -1, 1))))
        lo, hi = g.limits.lower, g.limits.upper
        markers = {"markers": [m.name for m in config.markers[k].markers]} \
            if config.markers else {}
        lines += ["", "[[instruments]]", *format_keys(INSTRUMENT_KEYS, g, markers),
                  "", "[instruments.exit]",
                  f"position_mm = {p.tolist()!r}",
                  f"rotation = {R.tolist()!r}",
                  f"# exit axis {tilt:.2f} deg from the optical axis",
                  "", "[instruments.limits]",
                  f"insertion_mm = {[lo[0], hi[0]]!r}",
                  f"roll_rad = {[lo[1], hi[1]]!r}",
                  f"bending_rad = {[lo[2], hi[2]]!r}"]
    lines += _format_can(config)
    lines += ["", "[sim.shape]", *format_keys(SHAPE_KEYS, config.shape),
              "", "[sim.camera]", *format_keys(CAMERA_ERROR_KEYS, config.camera_error),
              "", "[sim]", *format_keys(SIM_KEYS, config.sim)]
    lines += _format_markers(config)
    lines += ["", "[servo]", *format_keys(SERVO_KEYS, config.servo)]
    lines += ["", "[ros2]", *format_keys(ROS2_KEYS, config.ros2)]
    return "\n".join(lines) + "\n"


def _format_markers(config: Config) -> list[str]:
    if not config.markers:
        return []
    lines = ["", "[markers]", *format_keys(MARKERS_KEYS, config.markers[0])]
    seen = {}
    for ms in config.markers:
        for spec in ms.markers:
            seen[spec.name] = spec
    for name, spec in seen.items():
        lines += ["", f"[markers.palette.{name}]", f"color_bgr = {list(spec.color_bgr)}",
                  f"hsv_low = {list(spec.hsv_low)}", f"hsv_high = {list(spec.hsv_high)}"]
    return lines


def _format_can(config: Config) -> list[str]:
    c = config.can
    first = {d.joint: d for d in config.drives}
    view = {"bus": config.bus, "can": c, "drive": config.drives[0] if config.drives else None}
    extra = {"eds": c.eds_path.as_posix(), "log": c.log_path.as_posix() if c.log_path else ""}
    keys = CAN_KEYS if config.drives else tuple(k for k in CAN_KEYS
                                                if not (k.attr or "").startswith("drive."))
    lines = ["", "[can]", *format_keys(keys, view, extra)]
    if config.bus.options:
        lines += ["", "[can.options]",
                  *(f"{k} = {toml_value(v)}" for k, v in config.bus.options)]
    for kind, d in first.items():
        lines += ["", f"[can.joints.{kind.value}]", *format_keys(JOINT_KEYS[kind], d),
                  f"# {d.counts_per_unit:.6g} counts per {JOINT_UNITS[kind]}"]
    lines += ["", "[can.nodes]"]
    for g in config.instruments:
        ids = [d.node_id for d in config.drives if d.instrument == g.name]
        lines.append(f"{g.name} = {toml_value(ids)}")
    return lines
