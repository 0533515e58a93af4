"""One controller cycle for one instrument: target -> law -> limits -> ruckig -> setpoint.

The control core, free of drivers: it takes the teleop sample, the newest estimate (when a
frame was processed), the drives' state and the motor positions, and returns the next
setpoint. Where the supervisor is not SERVOING the reference is held and ruckig brings the
motion to rest; near the straight singularity the roll command is scaled down, then halted;
the tip target moves no faster than the tip speed limit.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import EstimateReason, InstrumentModel, PointStatus, PoseEstimate
from estimator.camera import CameraModel

from .law import LawKind, LawSettings, ServoLaw
from .smoothing import JointSmoother, MotionLimits
from .supervisor import (
    FUTURE_TOLERANCE_S,
    ServoState,
    Supervisor,
    SupervisorSettings,
    roll_scale,
)

__all__ = ["InstrumentController", "MotorHistory"]

MIN_POINTS_UNCERTAIN = 2  # points an uncertain estimate needs to feed the image law


class MotorHistory:
    """Motor positions and the transmission model's state over the last seconds, to look up the
    state at a frame's capture time (latency-aware correction). Preallocated ring buffer."""

    def __init__(self, capacity: int = 1024) -> None:
        # one row per cycle: t, q (3), output (3), engaged (3); the columns as views
        self._rows = np.zeros((capacity, 10))
        self._rows[:, 0] = -np.inf
        self.t = self._rows[:, 0]
        self.q = self._rows[:, 1:4]
        self.output = self._rows[:, 4:7]
        self.engaged = self._rows[:, 7:10]
        self.n = 0

    def push(self, t: float, q, output, engaged) -> None:
        """One cycle's motors, modelled output and engagement (each 3 values)."""
        q0, q1, q2 = q.tolist() if isinstance(q, np.ndarray) else q
        o0, o1, o2 = output.tolist() if isinstance(output, np.ndarray) else output
        e0, e1, e2 = engaged.tolist() if isinstance(engaged, np.ndarray) else engaged
        self._rows[self.n % self._rows.shape[0]] = (t, q0, q1, q2, o0, o1, o2, e0, e1, e2)
        self.n += 1

    def _nearest(self, t: float) -> int:
        m = min(self.n, self.t.size)
        return int(np.argmin(np.abs(self.t[:m] - t)))

    def covers(self, t: float, tolerance_s: float) -> bool:
        """Whether ``t`` lies within the cycles kept, give or take ``tolerance_s``."""
        if self.n == 0:
            return False
        size = self.t.size
        newest = self.t[(self.n - 1) % size]
        oldest = self.t[self.n % size] if self.n >= size else self.t[0]
        return oldest - tolerance_s <= t <= newest + tolerance_s

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(modelled output, engagement) of the transmission model at the cycle nearest
        ``t``; None before the first cycle."""
        if self.n == 0:
            return None
        k = self._nearest(t)
        return self.output[k].copy(), self.engaged[k].copy()


class InstrumentController:
    def __init__(self, model: InstrumentModel, camera: CameraModel, law: LawSettings,
                 limits: MotionLimits, supervisor: SupervisorSettings, period_s: float,
                 q0: np.ndarray) -> None:
        self.model = model
        self.law = ServoLaw(model, camera, law, q0, period_s)
        self.smoother = JointSmoother(limits, period_s, q0)
        # the backlash crossing, added to the smoothed reference, with its own limits
        self.crossing = JointSmoother(limits.crossing(self.law.crossing_reach), period_s,
                                      np.zeros(3))
        self._split = limits.split
        self._split_t = tuple(bool(x) for x in self._split)
        self._any_split = bool(self._split.any())  # else the crossing stays at 0: no update
        self.supervisor = Supervisor(supervisor)
        self.history = MotorHistory()
        self.period_s = period_s
        self.estimate_time_s = math.nan if law.feedback else 0.0
        self.target: np.ndarray | None = None  # the rate-limited tip target
        self._reference = np.asarray(q0, float).tolist()
        self.roll_scaled = 0
        self.confirmed_only = 0  # frames that kept the feedback fresh by one band's check
        self.rejected_stamps = 0  # estimates whose capture time the loop has no state for
        self._servoing = False

    @property
    def smoothing_failures(self) -> int:
        """Cycles ruckig could not plan (braked instead), both smoothers together."""
        return self.smoother.failures + self.crossing.failures

    def on_estimate(self, estimate: PoseEstimate, pixels: np.ndarray,
                    sigma_px: np.ndarray | None = None) -> None:
        """A processed frame: correct the law with the points the tracker used, compared
        with the model's state at its capture time.

        The tip law needs a valid tip estimate. The image law weighs each point by its own
        pixel noise, so a frame whose tip estimate is too uncertain to be reported (a band
        hidden behind the other instrument) still measures the joints and keeps the
        feedback alive when two points were used. One point does not: it leaves a joint
        unmeasured, and a partly covered band's bias, the same frame after frame, would
        walk the offset along that joint."""
        if not self.history.covers(estimate.time_s, FUTURE_TOLERANCE_S + self.period_s):
            # captured before the first cycle, too long ago, or stamped ahead of the loop's
            # clock: no state of the model to compare it with (counted, never applied)
            if self.history.n:
                self.rejected_stamps += 1
            return
        state = self.history.state_at(estimate.time_s)
        if state is None:  # nothing to compare with before the first cycle
            return
        used = [st is PointStatus.USED for st in estimate.point_status]
        n_used = sum(used)
        uncertain = (self.law.settings.kind is not LawKind.TIP
                     and estimate.reason is EstimateReason.UNCERTAIN)
        # the points the tracker did not use as NaN rows (plain floats: the law's own form)
        pixels = [row if u else [math.nan, math.nan]
                  for row, u in zip(np.asarray(pixels, float).tolist(), used, strict=True)]
        if estimate.valid or (uncertain and n_used >= MIN_POINTS_UNCERTAIN):
            self.law.correct(estimate, pixels, *state, sigma_px=sigma_px)
            self.estimate_time_s = estimate.time_s
        elif uncertain and n_used == 1 and self.law.confirms(pixels, state[0], sigma_px):
            # one band in view: it corrects nothing, but it shows the model right where
            # it can see, so the model carries the motion until that check fails
            self.estimate_time_s = estimate.time_s
            self.confirmed_only += 1

    def step(self, t: float, tip_target: np.ndarray, teleop_time_s: float, deadman: bool,
             q_motor: np.ndarray) -> np.ndarray:
        """The setpoint (3,) for this cycle."""
        engaged, output = self.law.advance_floats(q_motor)
        self.history.push(t, q_motor, output, engaged)
        sup = self.supervisor
        estimate_time = self.estimate_time_s if self.law.settings.feedback else t
        state = sup.update(t, estimate_time, teleop_time_s, deadman) \
            if sup.state in (ServoState.HOLD, ServoState.SERVOING) else sup.state
        if self.target is None:
            self.target = np.asarray(tip_target, float).copy()
        if state is ServoState.SERVOING:
            # the tip target moves no faster than the tip speed limit (floats: per cycle)
            t0, t1, t2 = self.target.tolist()
            g0, g1, g2 = (tip_target.tolist() if isinstance(tip_target, np.ndarray)
                          else (float(x) for x in tip_target))
            d0, d1, d2 = g0 - t0, g1 - t1, g2 - t2
            norm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            limit = sup.settings.tip_speed_mm_s * self.period_s
            f = 1.0 if norm <= limit else limit / norm
            self.target = np.array((t0 + f * d0, t1 + f * d1, t2 + f * d2))
            b0, b1, b2 = self.law.q_star.tolist()
            q_star = self.law.target_joints(self.target)
            if self._servoing:
                a0, a1, a2 = q_star.tolist()
                dt = self.period_s
                velocity = [(a0 - b0) / dt, (a1 - b1) / dt, (a2 - b2) / dt]
            else:
                velocity = None
            # the lag is led on a target the master moves within the speed limit; a jump
            # the limit ramps ends abruptly, and a lead there would have to be pulled back
            # through the backlash at the ramp's end: an overshoot
            lead, cross = self.law.reference_floats(velocity if f == 1.0 else None)
            split = self._split_t
            reference = [lead[j] + (0.0 if split[j] else cross[j]) for j in range(3)]
            crossing = [cross[j] if split[j] else 0.0 for j in range(3)]
            # the condition number only climbs near straight; far from it roll moves the tip
            scale = 1.0 if abs(q_star[2]) > 0.3 else roll_scale(
                self.model.tip_jacobian(q_star), sup.settings.singular_low,
                sup.settings.singular_high, self.model.geometry.bending_length_mm)
            if scale < 1.0:
                self.roll_scaled += 1
                previous, held = self._reference[1], self.crossing.setpoint[1]
                reference[1] = previous + scale * (reference[1] - previous)
                crossing[1] = held + scale * (crossing[1] - held)
            # feed-forward: the target's own motion; the camera's corrections of the offset
            # are steps ruckig takes as positions
            self._reference = reference
            self._servoing = True
            return self._sum(self.smoother.step_floats(reference, velocity),
                             self.crossing.step_floats(crossing) if self._any_split
                             else self.crossing.setpoint)
        # HOLD and the rest: brake to rest within the limits, no reversal, and stay there
        self._servoing = False
        setpoint = self.smoother.brake_floats()
        self._reference = list(setpoint)
        return self._sum(setpoint, self.crossing.brake_floats() if self._any_split
                         else self.crossing.setpoint)

    @property
    def reference(self) -> np.ndarray:
        """The joint reference the smoother was last given (3,)."""
        return np.array(self._reference)

    def _sum(self, a: list[float], b: list[float]) -> np.ndarray:
        """The setpoint: the smoothed reference plus the crossing, inside the joint range."""
        return np.array(self.smoother.clip_floats([a[0] + b[0], a[1] + b[1], a[2] + b[2]]))

    def hold_here(self, q: np.ndarray) -> None:
        """After enabling or a reset: everything starts from rest at the motors."""
        self.smoother.reset(q)
        self.crossing.reset(np.zeros(3))
        self._reference = list(self.smoother.setpoint)
        self.law.reset_at(q)
