"""Joint references to jerk-limited setpoints with ruckig, one generator per instrument.

Each cycle the reference (3,) becomes ruckig's target position and the previous setpoint
its current state; the new setpoint respects each joint's velocity, acceleration and jerk
limit. Two things ruckig (community) does not do are done here: the reference is clamped
into the joint range with its margin before ruckig sees it (ruckig ignores position
limits), and the output is clamped again, its velocity zeroed at a limit, so no setpoint
ever leaves the range.

Ruckig's own calculation fails, rarely, on states it should solve (a target a few
microradians ahead of a decelerating joint, for one). Such a cycle brakes instead, within
the same limits, and is counted in ``failures``; the next cycle plans from the braked state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    RuckigError,
    Synchronization,
)

__all__ = ["JointSmoother", "MotionLimits"]


@dataclass(frozen=True)
class MotionLimits:
    """Per joint (insertion mm, roll rad, bending rad): velocity, acceleration, jerk, and the
    range with the margin kept from each end."""

    max_velocity: tuple[float, float, float] = (15.0, 1.5, 1.5)
    max_acceleration: tuple[float, float, float] = (100.0, 10.0, 10.0)
    max_jerk: tuple[float, float, float] = (2000.0, 200.0, 200.0)
    lower: tuple[float, float, float] = (5.0, -3.14159265, -1.6)
    upper: tuple[float, float, float] = (35.0, 3.14159265, 1.6)
    margin: tuple[float, float, float] = (0.5, 0.05, 0.05)
    # crossing the backlash band the tip does not move: on a joint with a crossing velocity
    # above 0 that part of the motion is smoothed on its own, with these limits, and added
    # (the sum of both velocities must stay within the motor's); 0: it goes with the rest
    crossing_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crossing_acceleration: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crossing_jerk: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def split(self) -> np.ndarray:
        """The joints whose band crossing is smoothed on its own (3,) bool."""
        return np.asarray(self.crossing_velocity, float) > 0.0

    def crossing(self, reach: np.ndarray) -> MotionLimits:
        """The limits of the band-crossing part, which stays within ``reach`` (3,) of 0 (a
        joint not split keeps it at 0, its limits then the joint's own)."""
        split = self.split
        r0, r1, r2 = (float(x) for x in reach)

        def pick(own, other) -> tuple[float, float, float]:
            a, b, c = (float(o if s else x) for s, o, x in zip(split, own, other, strict=True))
            return a, b, c

        return MotionLimits(max_velocity=pick(self.crossing_velocity, self.max_velocity),
                            max_acceleration=pick(self.crossing_acceleration,
                                                  self.max_acceleration),
                            max_jerk=pick(self.crossing_jerk, self.max_jerk),
                            lower=(-r0, -r1, -r2), upper=(r0, r1, r2), margin=(0.0, 0.0, 0.0))


class JointSmoother:
    def __init__(self, limits: MotionLimits, period_s: float, q0: np.ndarray) -> None:
        self.limits = limits
        self._lo = np.asarray(limits.lower) + np.asarray(limits.margin)
        self._hi = np.asarray(limits.upper) - np.asarray(limits.margin)
        self._lo_t, self._hi_t = tuple(self._lo.tolist()), tuple(self._hi.tolist())
        self._otg = Ruckig(3, period_s)
        self._in = InputParameter(3)
        self._out = OutputParameter(3)
        self._in.max_velocity = list(limits.max_velocity)
        self._in.max_acceleration = list(limits.max_acceleration)
        self._in.max_jerk = list(limits.max_jerk)
        # each joint as fast as its own limits allow: the reference moves every cycle, a
        # common arrival time would only slow the quick joints
        self._in.synchronization = Synchronization.No
        self.reset(q0)
        self.clamped = 0
        self.failures = 0  # cycles ruckig could not plan, braked instead

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` inside the joint range with its margin."""
        return np.clip(q, self._lo, self._hi)

    def clip_floats(self, q: list[float]) -> list[float]:
        """`clip` on a list of floats."""
        lo, hi = self._lo_t, self._hi_t
        return [min(max(q[j], lo[j]), hi[j]) for j in range(3)]

    def reset(self, q: np.ndarray) -> None:
        """Start from rest at ``q`` (after enabling, after a fault)."""
        q = self.clip(np.asarray(q, float))
        self._in.current_position = q.tolist()
        self._in.current_velocity = [0.0, 0.0, 0.0]
        self._in.current_acceleration = [0.0, 0.0, 0.0]
        self._p, self._v = q.tolist(), [0.0, 0.0, 0.0]  # the setpoint and its velocity
        self._at_rest = False  # standing still there after a position target

    @property
    def setpoint(self) -> list[float]:
        """The last setpoint as floats (the smoother's own list: read it, do not keep it)."""
        return self._p

    @property
    def position(self) -> np.ndarray:
        """The last setpoint (3,)."""
        return np.array(self._p)

    @property
    def velocity(self) -> np.ndarray:
        """Its velocity (3,)."""
        return np.array(self._v)

    def step(self, reference: np.ndarray,
             reference_velocity: np.ndarray | None = None) -> np.ndarray:
        """The next setpoint (3,) toward ``reference``, arriving with ``reference_velocity``
        (the reference's own motion, so a moving target is followed without lag; clamped to
        the velocity limits, and zero at a range limit)."""
        return np.array(self.step_floats(reference, reference_velocity))

    def step_floats(self, reference, reference_velocity=None) -> list[float]:
        """`step` in plain floats (lists or arrays in, a list out): once per cycle."""
        (lo0, lo1, lo2), (hi0, hi1, hi2) = self._lo_t, self._hi_t
        r0, r1, r2 = reference.tolist() if isinstance(reference, np.ndarray) else reference
        isfinite = math.isfinite
        if not (isfinite(r0) and isfinite(r1) and isfinite(r2)):
            r0, r1, r2 = self._p  # a broken reference holds position
        t0 = lo0 if r0 < lo0 else hi0 if r0 > hi0 else r0
        t1 = lo1 if r1 < lo1 else hi1 if r1 > hi1 else r1
        t2 = lo2 if r2 < lo2 else hi2 if r2 > hi2 else r2
        target = [t0, t1, t2]
        if reference_velocity is None:
            vel = [0.0, 0.0, 0.0]
        else:
            v0, v1, v2 = (reference_velocity.tolist()
                          if isinstance(reference_velocity, np.ndarray)
                          else [float(x) for x in reference_velocity])
            if not (isfinite(v0) and isfinite(v1) and isfinite(v2)):
                v0 = v1 = v2 = 0.0
            m0, m1, m2 = self.limits.max_velocity
            # clamped to the limits, and zero where the target sits at a range limit
            vel = [0.0 if t0 <= lo0 or t0 >= hi0 else -m0 if v0 < -m0 else m0 if v0 > m0
                   else v0,
                   0.0 if t1 <= lo1 or t1 >= hi1 else -m1 if v1 < -m1 else m1 if v1 > m1
                   else v1,
                   0.0 if t2 <= lo2 or t2 >= hi2 else -m2 if v2 < -m2 else m2 if v2 > m2
                   else v2]
        if self._at_rest and target == self._p and vel == [0.0, 0.0, 0.0]:
            return self._p  # standing at the target: what ruckig would return
        self._in.control_interface = ControlInterface.Position
        self._in.target_position = target
        self._in.target_velocity = vel
        return self._advance()

    def brake(self) -> np.ndarray:
        """The next setpoint of a stop: velocity to zero within the acceleration and jerk
        limits, no reversal (ruckig's velocity interface), then rest where it stopped."""
        return np.array(self.brake_floats())

    def brake_floats(self) -> list[float]:
        """`brake` in plain floats."""
        self._in.control_interface = ControlInterface.Velocity
        self._in.target_velocity = [0.0, 0.0, 0.0]
        self._in.target_acceleration = [0.0, 0.0, 0.0]
        return self._advance()

    def _update(self) -> bool:
        try:
            result = self._otg.update(self._in, self._out)
        except RuckigError:
            return False
        return result in (Result.Working, Result.Finished)

    def _advance(self) -> list[float]:
        if not self._update():
            self.failures += 1
            # this cycle brakes (ruckig's velocity interface, the same limits); if even
            # that fails, the setpoint stays where it is, at rest
            self._in.control_interface = ControlInterface.Velocity
            self._in.target_velocity = [0.0, 0.0, 0.0]
            self._in.target_acceleration = [0.0, 0.0, 0.0]
            if not self._update():
                self.reset(np.array(self._p))
                return self._p
        out, lo, hi = self._out, self._lo_t, self._hi_t
        p, v = out.new_position, out.new_velocity
        if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]):
            # ours: ruckig does not know the range
            outside = [p[j] < lo[j] or p[j] > hi[j] for j in range(3)]
            self.clamped += 1
            a = out.new_acceleration
            p = [min(max(p[j], lo[j]), hi[j]) for j in range(3)]
            v = [0.0 if outside[j] else v[j] for j in range(3)]
            a = [0.0 if outside[j] else a[j] for j in range(3)]
            self._in.current_position = p
            self._in.current_velocity = v
            self._in.current_acceleration = a
        else:
            out.pass_to_input(self._in)  # the new state becomes the next cycle's current
            a = out.new_acceleration
        # at rest there: the next cycle with the same target needs no ruckig
        self._at_rest = (v == [0.0, 0.0, 0.0] and a == [0.0, 0.0, 0.0]
                         and self._in.control_interface is ControlInterface.Position)
        self._p, self._v = list(p), list(v)
        return self._p
