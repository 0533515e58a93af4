"""``[sim]`` and ``[sim.shape]``: the simulated plant and the true shape's mismatch."""

from __future__ import annotations

import math

from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch
from drivers.sim.transmission import JointTransmission

from .reader import Table

__all__ = ["read_shape", "read_sim"]

def read_sim(t: Table) -> SimSettings | None:
    t.used.add("shape")
    seed = t.number("seed", "", 0, 2**32 - 1, integer=True, default=0)
    q0 = t.vector("initial_q", 3, "[mm, rad, rad]", default=[15.0, 0.0, 0.3])
    bw = t.number("motor_bandwidth_hz", "Hz", 0, 1000, lo_open=True, default=40.0)
    damping = t.number("motor_damping", "", 0, 10, lo_open=True, default=1.0)
    accel = t.number("motor_max_accel_rev_s2", "rev/s^2", 0, 1e6, lo_open=True, default=5000.0)
    b1 = t.number("backlash_insertion_mm", "mm", 0, 20, default=1.0)
    b2 = t.number("backlash_roll_deg", "deg", 0, 90, default=6.0)
    b3 = t.number("backlash_bending_deg", "deg", 0, 90, default=8.0)
    tau = t.number("bending_time_constant_s", "s", 0, 10, default=0.06)
    friction = t.number("bending_friction_deg", "deg", 0, 45, default=0.5)
    drift = t.number("drift_bending_deg_per_min", "deg/min", -60, 60, default=0.0)
    drop = t.number("drop_tpdo_probability", "", 0, 1, default=0.0)
    t.finish()
    parts = (seed, q0, bw, damping, accel, b1, b2, b3, tau, friction, drift, drop)
    if any(p is None for p in parts):
        return None
    transmissions = (JointTransmission(backlash=b1),
                     JointTransmission(backlash=math.radians(b2)),
                     JointTransmission(backlash=math.radians(b3), time_constant_s=tau,
                                       friction=math.radians(friction),
                                       drift_per_s=math.radians(drift) / 60.0))
    return SimSettings(seed=seed, motor_bandwidth_hz=bw, motor_damping=damping,
                       motor_max_accel_rev_s2=accel, transmissions=transmissions,
                       initial_q=q0, drop_tpdo_probability=drop)


def read_shape(t: Table) -> ShapeMismatch | None:
    e = t.number("curvature_variation", "fraction", 0, 0.9, default=0.0)
    deg = t.number("exit_play_deg", "deg", 0, 10, default=0.0)
    mm = t.number("exit_play_mm", "mm", 0, 5, default=0.0)
    t.finish()
    return None if None in (e, deg, mm) else ShapeMismatch(e, deg, mm)

