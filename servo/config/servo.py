"""``[servo]``: the control rate, the law, ruckig's limits per joint, the supervisor's
thresholds."""

from __future__ import annotations

from servo.law import LawKind, LawSettings
from servo.smoothing import MotionLimits
from servo.supervisor import SupervisorSettings

from .keys import Key, build, read_keys
from .model import ServoConfig
from .reader import Table

__all__ = ["SERVO_KEYS", "default_servo", "read_servo"]

_MM_RAD = "[mm, rad, rad]"


def default_servo() -> ServoConfig:
    return ServoConfig(law=LawSettings(), motion=MotionLimits(),
                       supervisor=SupervisorSettings())


SERVO_KEYS = (
    Key("rate_hz", "Hz", "the control rate: the loop's cycle, the SYNC on the bus and one "
        "setpoint per drive; earlier releases' `[can] cycle_rate_hz` is refused with a line "
        "naming this key", "rate_hz", lo=1, hi=2000),
    Key("realtime_priority", "", "1–98: `run` and `drives-sim` run their processes "
        "(the loop, the CAN receive threads) under SCHED_FIFO at this priority, their side "
        "processes (the camera's estimator, the recording, the simulated endoscope) at the "
        "ordinary one behind them; needs CAP_SYS_NICE or an rtprio limit, else a warning "
        "and the ordinary scheduling. 0: the ordinary scheduling",
        "realtime_priority", kind="integer", lo=0, hi=98),
    Key("law", "", '`"ibvs"`: the image error of A, B, C through the image Jacobian; `"tip"`: '
        'the tip error through the 3×3 tip Jacobian; `"image"`: the tip\'s pixel and its '
        "range along the line of sight (docs/servo.md)", "law.kind", kind="choice",
        choices=tuple(k.value for k in LawKind)),
    Key("gain", "per frame", "fraction of the measured offset error corrected per camera "
        "frame (when `offset_drift` is 0)", "law.gain", lo=0, hi=1, lo_open=True),
    Key("damping", "", "damped least squares, each joint damped by its own diagonal",
        "law.damping", lo=0, hi=10),
    Key("backlash_compensation", "", "backlash as a play operator per joint, its width learnt "
        "online and inverted in the reference", "law.backlash_compensation", kind="bool"),
    Key("backlash_gain", "per frame", "learning rate of the backlash width",
        "law.backlash_gain", lo=0, hi=1),
    Key("offset_drift", _MM_RAD + " per frame", "the offset as a random walk with this drift, "
        "corrected by a Kalman gain that weighs each feature by its detector's pixel sigma (a "
        "weakly seen joint takes little of the noise); all 0: the fixed `gain`. With the "
        "transmission modelled (`backlash`, `tendon_*`) what is left is slow: "
        "`configs/sim.toml` uses [0.005, 0.0005, 0.0005], which averages the camera's noise "
        "over more frames", "law.offset_drift", kind="vector", lo=0),
    Key("backlash", _MM_RAD, "the band widths the law starts from, then learns online: "
        "`calibrate exit` measures the static band, which is this plus twice "
        "`tendon_friction`", "law.backlash", kind="vector", lo=0,
        hi=LawSettings().max_backlash),
    Key("tendon_lag_s", "[s, s, s]", "each joint's first-order lag behind its band (the "
        "tendon's elasticity: a step's 63 % time); the law predicts the joints through it "
        "and leads a moving target by it", "law.lag_s", kind="vector", lo=0,
        hi=(1.0, 1.0, 1.0)),
    Key("tendon_friction", _MM_RAD, "each joint's static friction: the output sticks while "
        "the pull stays inside it; the law pushes that much further in the direction of "
        "motion", "law.friction", kind="vector", lo=0, hi=(1.0, 0.2, 0.2)),
    Key("max_velocity", "[mm/s, rad/s, rad/s]", "ruckig's velocity limit per joint "
        "(insertion, roll, bending)", "motion.max_velocity", kind="vector", lo=0,
        lo_open=True),
    Key("max_acceleration", "[mm/s², rad/s², rad/s²]", "ruckig's acceleration limit",
        "motion.max_acceleration", kind="vector", lo=0, lo_open=True),
    Key("max_jerk", "[mm/s³, rad/s³, rad/s³]", "ruckig's jerk limit", "motion.max_jerk",
        kind="vector", lo=0, lo_open=True),
    Key("limit_margin", _MM_RAD, "kept from each end of the instrument's joint range "
        "(enforced by the smoother, which ruckig does not do)", "motion.margin",
        kind="vector", lo=0),
    Key("crossing_velocity", "[mm/s, rad/s, rad/s]", "on a joint above 0, the backlash "
        "crossing (the motor's move from one side of the band to the other, which leaves "
        "the tip where it is) is smoothed by a ruckig of its own with these limits and added "
        "to the rest; its velocity adds to `max_velocity`, so the sum must stay within the "
        "motor's; 0: the crossing goes with the rest", "motion.crossing_velocity",
        kind="vector", lo=0),
    Key("crossing_acceleration", "[mm/s², rad/s², rad/s²]", "its acceleration limit (above 0 "
        "where `crossing_velocity` is)", "motion.crossing_acceleration", kind="vector", lo=0),
    Key("crossing_jerk", "[mm/s³, rad/s³, rad/s³]", "its jerk limit (above 0 where "
        "`crossing_velocity` is)", "motion.crossing_jerk", kind="vector", lo=0),
    Key("estimate_timeout_s", "s", "an estimate older than this holds the instrument",
        "supervisor.estimate_timeout_s", lo=0, hi=10, lo_open=True),
    Key("teleop_timeout_s", "s", "a teleop command older than this holds it",
        "supervisor.teleop_timeout_s", lo=0, hi=10, lo_open=True),
    Key("tip_speed_mm_s", "mm/s", "the tip target moves no faster",
        "supervisor.tip_speed_mm_s", lo=0, hi=1000, lo_open=True),
    Key("singular_low", "", "condition number of the length-scaled tip Jacobian where roll "
        "starts to slow (near a straight instrument)", "supervisor.singular_low", lo=1,
        hi=1e6),
    Key("singular_high", "", "and where it stops (above `singular_low`)",
        "supervisor.singular_high", lo=1, hi=1e6),
)


def read_servo(t: Table) -> ServoConfig | None:
    base = default_servo()
    v = read_keys(t, SERVO_KEYS, base)
    t.finish()
    if v is None:
        return None
    c_vel, c_acc, c_jerk = v["crossing_velocity"], v["crossing_acceleration"], v["crossing_jerk"]
    if any(x > 0 and not (a > 0 and j > 0) for x, a, j in zip(c_vel, c_acc, c_jerk,
                                                              strict=True)):
        t.error("crossing_acceleration", list(c_acc), "a number > 0 (and crossing_jerk too) "
                "for every joint with a crossing_velocity above 0")
        return None
    if not v["singular_low"] < v["singular_high"]:
        t.error("singular_high", v["singular_high"],
                f"a condition number above singular_low = {v['singular_low']:g}")
        return None
    return build(base, SERVO_KEYS, v)
