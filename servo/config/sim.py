"""``[sim]``, ``[sim.shape]`` and ``[sim.camera]``: the simulated plant, the true shape's
mismatch and the true camera's."""

from __future__ import annotations

import math

from drivers.sim.camera_error import CameraMismatch
from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch

from .keys import Key, build, read_keys
from .reader import Table

__all__ = ["CAMERA_ERROR_KEYS", "SHAPE_KEYS", "SIM_KEYS", "read_camera_error", "read_shape",
           "read_sim"]

_DEG = math.pi / 180.0

SIM_KEYS = (
    Key("seed", "", "seeds every random choice of the simulation", "seed", kind="integer",
        lo=0, hi=2**32 - 1),
    Key("initial_q", "[mm, rad, rad]", "joint values the instruments (and motors) start at",
        "initial_q", kind="vector"),
    Key("motor_bandwidth_hz", "Hz", "the drives' position loop (second order)",
        "motor_bandwidth_hz", lo=0, hi=1000, lo_open=True),
    Key("motor_damping", "", "its damping ratio", "motor_damping", lo=0, hi=10, lo_open=True),
    Key("motor_max_accel_rev_s2", "rev/s²", "current limit, as motor acceleration",
        "motor_max_accel_rev_s2", lo=0, hi=1e6, lo_open=True),
    Key("backlash_insertion_mm", "mm", "dead band between motor and instrument, insertion",
        "transmissions.0.backlash", lo=0, hi=20),
    Key("backlash_roll_deg", "deg", "the same, roll", "transmissions.1.backlash", lo=0, hi=90,
        scale=_DEG),
    Key("backlash_bending_deg", "deg", "the same, bending", "transmissions.2.backlash", lo=0,
        hi=90, scale=_DEG),
    Key("bending_time_constant_s", "s", "tendon elasticity: the bend follows the motor with "
        "this lag", "transmissions.2.time_constant_s", lo=0, hi=10),
    Key("bending_friction_deg", "deg", "tendon friction: the bend sticks until the tendon "
        "pulls this much further", "transmissions.2.friction", lo=0, hi=45, scale=_DEG),
    Key("drift_bending_deg_per_min", "deg/min", "slow drift of the bend (cable creep)",
        "transmissions.2.drift_per_s", lo=-60, hi=60, scale=_DEG / 60.0),
    Key("drop_tpdo_probability", "", "each simulated TPDO is dropped with this probability "
        "(fault injection)", "drop_tpdo_probability", lo=0, hi=1),
)

SHAPE_KEYS = (
    Key("curvature_variation", "fraction", "curvature varies linearly along the bend by ± "
        "this (0.15 = ±15 %); the total bending angle stays q3", "curvature_variation",
        lo=0, hi=0.9),
    Key("exit_play_deg", "deg", "the exit pose is turned by up to this (drawn per seed)",
        "exit_play_deg", lo=0, hi=10),
    Key("exit_play_mm", "mm", "and shifted by up to this", "exit_play_mm", lo=0, hi=5),
)


CAMERA_ERROR_KEYS = (
    Key("focal_error", "fraction", "the true focal lengths are the configured ones times "
        "1 ± this (the sign drawn per seed): the calibration's error", "focal_error", lo=0,
        hi=0.2),
    Key("centre_error_px", "px", "the true principal point is this far from the configured "
        "one (the direction drawn per seed)", "centre_error_px", lo=0, hi=50),
)


def read_sim(t: Table) -> SimSettings | None:
    t.used.add("shape")
    t.used.add("camera")
    base = SimSettings()
    values = read_keys(t, SIM_KEYS, base)
    t.finish()
    return None if values is None else build(base, SIM_KEYS, values)


def read_camera_error(t: Table) -> CameraMismatch | None:
    base = CameraMismatch()
    values = read_keys(t, CAMERA_ERROR_KEYS, base)
    t.finish()
    return None if values is None else build(base, CAMERA_ERROR_KEYS, values)


def read_shape(t: Table) -> ShapeMismatch | None:
    base = ShapeMismatch()
    values = read_keys(t, SHAPE_KEYS, base)
    t.finish()
    return None if values is None else build(base, SHAPE_KEYS, values)
