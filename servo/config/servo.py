"""``[servo]``: the control rate, the law, ruckig's limits per joint, the supervisor's
thresholds."""

from __future__ import annotations

from servo.law import LawKind, LawSettings
from servo.smoothing import MotionLimits
from servo.supervisor import SupervisorSettings

from .model import ServoConfig
from .reader import Table

__all__ = ["read_servo"]


def read_servo(t: Table) -> ServoConfig | None:
    dl, dm, ds = LawSettings(), MotionLimits(), SupervisorSettings()
    rate = t.number("rate_hz", "Hz", 1, 2000, default=ServoConfig.rate_hz)
    law = t.string("law", tuple(k.value for k in LawKind), default=dl.kind.value)
    gain = t.number("gain", "per frame", 0, 1, lo_open=True, default=dl.gain)
    damping = t.number("damping", "", 0, 10, default=dl.damping)
    backlash = t.raw("backlash_compensation", default=dl.backlash_compensation)
    if not isinstance(backlash, bool):
        t.error("backlash_compensation", backlash, "true or false")
        backlash = None
    b_gain = t.number("backlash_gain", "per frame", 0, 1, default=dl.backlash_gain)
    drift = t.vector("offset_drift", 3, "[mm, rad, rad] per frame",
                     default=list(dl.offset_drift))
    width = t.vector("backlash", 3, "[mm, rad, rad]", default=list(dl.backlash))
    lag = t.vector("tendon_lag_s", 3, "[s, s, s]", default=list(dl.lag_s))
    friction = t.vector("tendon_friction", 3, "[mm, rad, rad]", default=list(dl.friction))
    vel = t.vector("max_velocity", 3, "[mm/s, rad/s, rad/s]", default=list(dm.max_velocity))
    acc = t.vector("max_acceleration", 3, "[mm/s^2, rad/s^2, rad/s^2]",
                   default=list(dm.max_acceleration))
    jerk = t.vector("max_jerk", 3, "[mm/s^3, rad/s^3, rad/s^3]", default=list(dm.max_jerk))
    margin = t.vector("limit_margin", 3, "[mm, rad, rad]", default=list(dm.margin))
    c_vel = t.vector("crossing_velocity", 3, "[mm/s, rad/s, rad/s] (0: not split)",
                     default=list(dm.crossing_velocity))
    c_acc = t.vector("crossing_acceleration", 3, "[mm/s^2, rad/s^2, rad/s^2]",
                     default=list(dm.crossing_acceleration))
    c_jerk = t.vector("crossing_jerk", 3, "[mm/s^3, rad/s^3, rad/s^3]",
                      default=list(dm.crossing_jerk))
    est_to = t.number("estimate_timeout_s", "s", 0, 10, lo_open=True,
                      default=ds.estimate_timeout_s)
    tel_to = t.number("teleop_timeout_s", "s", 0, 10, lo_open=True, default=ds.teleop_timeout_s)
    tip_speed = t.number("tip_speed_mm_s", "mm/s", 0, 1000, lo_open=True,
                         default=ds.tip_speed_mm_s)
    low = t.number("singular_low", "", 1, 1e6, default=ds.singular_low)
    high = t.number("singular_high", "", 1, 1e6, default=ds.singular_high)
    t.finish()
    for key, v in (("max_velocity", vel), ("max_acceleration", acc), ("max_jerk", jerk)):
        if v is not None and not all(x > 0 for x in v):
            t.error(key, list(v), "three numbers > 0")
            return None
    if c_vel is not None and c_acc is not None and c_jerk is not None:
        for key, v in (("crossing_velocity", c_vel), ("crossing_acceleration", c_acc),
                       ("crossing_jerk", c_jerk)):
            if not all(x >= 0 for x in v):
                t.error(key, list(v), "three numbers >= 0")
                return None
        if any(v > 0 and not (a > 0 and j > 0) for v, a, j in zip(c_vel, c_acc, c_jerk,
                                                                  strict=True)):
            t.error("crossing_acceleration", list(c_acc), "a number > 0 (and crossing_jerk "
                    "too) for every joint with a crossing_velocity above 0")
            return None
    if margin is not None and not all(x >= 0 for x in margin):
        t.error("limit_margin", list(margin), "three numbers >= 0")
        return None
    if low is not None and high is not None and not low < high:
        t.error("singular_high", high, f"a condition number above singular_low = {low:g}")
        return None
    if drift is not None and not all(x >= 0 for x in drift):
        t.error("offset_drift", list(drift), "three numbers >= 0")
        return None
    for key, v, hi in (("backlash", width, dl.max_backlash), ("tendon_lag_s", lag, (1.0,) * 3),
                       ("tendon_friction", friction, (1.0, 0.2, 0.2))):
        if v is not None and not all(0 <= x <= h for x, h in zip(v, hi, strict=True)):
            t.error(key, list(v), "three numbers from 0 to " + ", ".join(f"{h:g}" for h in hi))
            return None
    parts = (rate, law, gain, damping, backlash, b_gain, drift, width, lag, friction, vel, acc,
             jerk, margin, c_vel, c_acc, c_jerk, est_to, tel_to, tip_speed, low, high)
    if any(p is None for p in parts):
        return None
    return ServoConfig(
        rate_hz=rate,
        law=LawSettings(kind=LawKind(law), gain=gain, damping=damping,
                        backlash_compensation=backlash, backlash_gain=b_gain,
                        offset_drift=drift, backlash=tuple(width), lag_s=tuple(lag),
                        friction=tuple(friction)),
        motion=MotionLimits(max_velocity=vel, max_acceleration=acc, max_jerk=jerk,
                            margin=margin, crossing_velocity=tuple(c_vel),
                            crossing_acceleration=tuple(c_acc), crossing_jerk=tuple(c_jerk)),
        supervisor=SupervisorSettings(estimate_timeout_s=est_to, teleop_timeout_s=tel_to,
                                      tip_speed_mm_s=tip_speed, singular_low=low,
                                      singular_high=high))

