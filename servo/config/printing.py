"""The resolved config printed as TOML in the file's own keys, defaults filled in."""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch
from estimator.camera import make_camera

from .can import JOINT_DEFAULTS, JOINT_UNITS
from .model import Config, ServoConfig

__all__ = ["format_config"]


def format_config(config: Config) -> str:
    """The resolved config as TOML in the file's own keys, defaults filled in, with derived
    figures as comments; `parse_config` reads it back to an equal config."""
    c, t = config.camera, config.tracker
    fov = make_camera(c).diagonal_fov_deg()
    lines = [f"# resolved from {config.source}", "", "[camera]",
             f"model = {c.model!r}".replace("'", '"'),
             f"width_px = {c.width_px}", f"height_px = {c.height_px}",
             f"fx_px = {c.fx_px!r}", f"fy_px = {c.fy_px!r}",
             f"cx_px = {c.cx_px!r}", f"cy_px = {c.cy_px!r}",
             f"distortion = {list(c.distortion)!r}",
             f"# diagonal field of view {fov:.1f} deg",
             "", "[tracker]",
             f"pixel_sigma_px = {config.pixel_sigma_px!r}",
             f"prior_insertion_std_mm = {t.prior_std[0]!r}",
             f"prior_roll_std_rad = {t.prior_std[1]!r}",
             f"prior_bending_std_rad = {t.prior_std[2]!r}",
             f"offset_correlation_s = {t.offset_correlation_s!r}",
             f"max_iterations = {t.max_iterations}",
             f"gate_probability = {t.gate_probability!r}",
             f"gate_prior_scale = {t.gate_prior_scale!r}",
             f"max_tip_std_mm = {t.max_tip_std_mm!r}"]
    for k, g in enumerate(config.instruments):
        R, p = g.T_cam_exit[:3, :3], g.T_cam_exit[:3, 3]
        tilt = math.degrees(math.acos(float(np.clip(R[2, 2], -1, 1))))
        lo, hi = g.limits.lower, g.limits.upper
        lines += ["", "[[instruments]]", f'name = "{g.name}"',
                  f"bending_length_mm = {g.bending_length_mm!r}",
                  f"distal_length_mm = {g.distal_length_mm!r}",
                  f"tip_offset_mm = {g.tip_offset_mm!r}",
                  f"b_offset_mm = {g.b_offset_mm!r}",
                  f"diameter_mm = {g.diameter_mm!r}",
                  *([f"markers = {[m.name for m in config.markers[k].markers]!r}".replace(
                      "'", '"')] if config.markers else []),
                  "", "[instruments.exit]",
                  f"position_mm = {p.tolist()!r}",
                  f"rotation = {R.tolist()!r}",
                  f"# exit axis {tilt:.2f} deg from the optical axis",
                  "", "[instruments.limits]",
                  f"insertion_mm = {[lo[0], hi[0]]!r}",
                  f"roll_rad = {[lo[1], hi[1]]!r}",
                  f"bending_rad = {[lo[2], hi[2]]!r}"]
    lines += _format_can(config) + _format_sim(config.sim, config.shape)
    lines += _format_markers(config) + _format_servo(config.servo)
    return "\n".join(lines) + "\n"


def _format_servo(s: ServoConfig) -> list[str]:
    law, m, sup = s.law, s.motion, s.supervisor
    return ["", "[servo]", f"rate_hz = {s.rate_hz!r}", f'law = "{law.kind.value}"',
            f"gain = {law.gain!r}",
            f"damping = {law.damping!r}",
            f"backlash_compensation = {str(law.backlash_compensation).lower()}",
            f"backlash_gain = {law.backlash_gain!r}",
            f"offset_drift = {list(law.offset_drift)!r}",
            f"backlash = {list(law.backlash)!r}", f"tendon_lag_s = {list(law.lag_s)!r}",
            f"tendon_friction = {list(law.friction)!r}",
            f"max_velocity = {list(m.max_velocity)!r}",
            f"max_acceleration = {list(m.max_acceleration)!r}",
            f"max_jerk = {list(m.max_jerk)!r}", f"limit_margin = {list(m.margin)!r}",
            f"crossing_velocity = {list(m.crossing_velocity)!r}",
            f"crossing_acceleration = {list(m.crossing_acceleration)!r}",
            f"crossing_jerk = {list(m.crossing_jerk)!r}",
            f"estimate_timeout_s = {sup.estimate_timeout_s!r}",
            f"teleop_timeout_s = {sup.teleop_timeout_s!r}",
            f"tip_speed_mm_s = {sup.tip_speed_mm_s!r}",
            f"singular_low = {sup.singular_low!r}", f"singular_high = {sup.singular_high!r}"]


def _format_markers(config: Config) -> list[str]:
    if not config.markers:
        return []
    first = config.markers[0]
    lines = ["", "[markers]", f"width_mm = {first.width_mm!r}",
             f"min_area_px = {first.min_area_px}"]
    seen = {}
    for ms in config.markers:
        for spec in ms.markers:
            seen[spec.name] = spec
    for name, spec in seen.items():
        lines += ["", f"[markers.palette.{name}]", f"color_bgr = {list(spec.color_bgr)}",
                  f"hsv_low = {list(spec.hsv_low)}", f"hsv_high = {list(spec.hsv_high)}"]
    return lines


def _format_can(config: Config) -> list[str]:
    b, c = config.bus, config.can
    first = {d.joint: d for d in config.drives}
    lines = ["", "[can]", f'interface = "{b.interface}"', f'channel = "{b.channel}"',
             f"bitrate = {b.bitrate}", f"allow_non_loopback = {str(b.allow_non_loopback).lower()}",
             f'eds = "{c.eds_path.as_posix()}"',
             f"heartbeat_period_ms = {c.heartbeat_period_ms}",
             f"heartbeat_timeout_ms = {c.heartbeat_timeout_ms!r}",
             f"feedback_timeout_ms = {c.feedback_timeout_ms!r}",
             f"max_missed_feedback = {c.max_missed_feedback}",
             f"sdo_timeout_s = {c.sdo_timeout_s!r}",
             f'log = "{c.log_path.as_posix() if c.log_path else ""}"']
    if first:
        any_drive = next(iter(first.values()))
        lines += [f"encoder_counts_per_rev = {any_drive.encoder_counts_per_rev}",
                  f"following_error_timeout_ms = {any_drive.following_error_timeout_ms}"]
    for kind, d in first.items():
        unit = JOINT_UNITS[kind]
        lines += ["", f"[can.joints.{kind.value}]", f"gear_ratio = {d.gear_ratio!r}",
                  f"max_speed_rpm = {d.max_speed_rpm!r}",
                  f"following_error_window_{unit} = {d.following_error_window!r}",
                  f"# {d.counts_per_unit:.6g} counts per {unit}"]
        for key in ("lead_mm_per_rev", "tendon_offset_mm", "pulley_radius_mm"):
            if key in JOINT_DEFAULTS[kind]:
                lines.insert(len(lines) - 1, f"{key} = {getattr(d, key)!r}")
    lines += ["", "[can.nodes]"]
    for g in config.instruments:
        ids = [d.node_id for d in config.drives if d.instrument == g.name]
        lines.append(f"{g.name} = {ids}")
    return lines


def _format_sim(s: SimSettings, shape: ShapeMismatch) -> list[str]:
    t1, t2, t3 = s.transmissions
    return ["", "[sim.shape]", f"curvature_variation = {shape.curvature_variation!r}",
            f"exit_play_deg = {shape.exit_play_deg!r}", f"exit_play_mm = {shape.exit_play_mm!r}",
            "", "[sim]", f"seed = {s.seed}", f"initial_q = {list(s.initial_q)!r}",
            f"motor_bandwidth_hz = {s.motor_bandwidth_hz!r}",
            f"motor_damping = {s.motor_damping!r}",
            f"motor_max_accel_rev_s2 = {s.motor_max_accel_rev_s2!r}",
            f"backlash_insertion_mm = {t1.backlash!r}",
            f"backlash_roll_deg = {math.degrees(t2.backlash):.12g}",
            f"backlash_bending_deg = {math.degrees(t3.backlash):.12g}",
            f"bending_time_constant_s = {t3.time_constant_s!r}",
            f"bending_friction_deg = {math.degrees(t3.friction):.12g}",
            f"drift_bending_deg_per_min = {math.degrees(t3.drift_per_s) * 60.0:.12g}",
            f"drop_tpdo_probability = {s.drop_tpdo_probability!r}"]
