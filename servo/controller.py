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

from estimator import InstrumentModel, PoseEstimate
from estimator.camera import CameraModel

from .law import LawSettings, ServoLaw
from .smoothing import JointSmoother, MotionLimits
from .supervisor import ServoState, Supervisor, SupervisorSettings, roll_scale

__all__ = ["InstrumentController", "MotorHistory"]


class MotorHistory:
    """Motor joint positions over the last seconds, to look up the motors at a frame's
    capture time (latency-aware correction). Preallocated ring buffer."""

    WINDOW = 10  # cycles: motion judged over 40 ms, above the encoders' quantisation

    def __init__(self, capacity: int = 1024,
                 threshold: tuple[float, float, float] = (0.002, 0.001, 0.002)) -> None:
        self.t = np.full(capacity, -np.inf)
        self.q = np.zeros((capacity, 3))
        self.d = np.ones((capacity, 3), int)  # direction each motor last moved in: 0 -, 1 +
        self.n = 0
        self._threshold = np.asarray(threshold)

    def push(self, t: float, q: np.ndarray) -> None:
        i = self.n % self.t.size
        if self.n:
            prev = (self.n - 1) % self.t.size
            back = (self.n - min(self.n, self.WINDOW)) % self.t.size
            moved = q - self.q[back]
            self.d[i] = np.where(np.abs(moved) > self._threshold, moved > 0, self.d[prev])
        self.t[i] = t
        self.q[i] = q
        self.n += 1

    def direction_at(self, t: float) -> np.ndarray:
        """The direction (0/1 per joint) the motors last moved in at time ``t``."""
        m = min(self.n, self.t.size)
        if m == 0:
            return np.ones(3, int)
        k = int(np.argmin(np.abs(self.t[:m] - t)))
        return self.d[k].copy()

    def at(self, t: float) -> np.ndarray:
        """Linear interpolation at ``t`` (clamped to the stored span)."""
        m = min(self.n, self.t.size)
        if m == 0:
            return np.full(3, np.nan)
        order = np.argsort(self.t[:m]) if self.n > self.t.size else np.arange(m)
        ts, qs = self.t[:m][order], self.q[:m][order]
        return np.array([np.interp(t, ts, qs[:, j]) for j in range(3)])


class InstrumentController:
    def __init__(self, model: InstrumentModel, camera: CameraModel, law: LawSettings,
                 limits: MotionLimits, supervisor: SupervisorSettings, period_s: float,
                 q0: np.ndarray) -> None:
        self.model = model
        self.law = ServoLaw(model, camera, law, q0)
        self.smoother = JointSmoother(limits, period_s, q0)
        self.supervisor = Supervisor(supervisor)
        self.history = MotorHistory()
        self.period_s = period_s
        self.estimate_time_s = math.nan if law.feedback else 0.0
        self.target: np.ndarray | None = None  # the rate-limited tip target
        self.reference = np.asarray(q0, float).copy()
        self.roll_scaled = 0
        self._servoing = False

    def on_estimate(self, estimate: PoseEstimate, pixels: np.ndarray) -> None:
        """A processed frame: correct the law with it, compared with the motors at its
        capture time."""
        if not estimate.valid:
            return
        self.law.correct(estimate, pixels, self.history.at(estimate.time_s),
                         self.history.direction_at(estimate.time_s))
        self.estimate_time_s = estimate.time_s

    def step(self, t: float, tip_target: np.ndarray, teleop_time_s: float, deadman: bool,
             q_motor: np.ndarray) -> np.ndarray:
        """The setpoint (3,) for this cycle."""
        self.history.push(t, q_motor)
        sup = self.supervisor
        estimate_time = self.estimate_time_s if self.law.settings.feedback else t
        state = sup.update(t, estimate_time, teleop_time_s, deadman) \
            if sup.state in (ServoState.HOLD, ServoState.SERVOING) else sup.state
        if self.target is None:
            self.target = np.asarray(tip_target, float).copy()
        if state is ServoState.SERVOING:
            # the tip target moves no faster than the tip speed limit (floats: per cycle)
            t0, t1, t2 = self.target
            d0, d1, d2 = tip_target[0] - t0, tip_target[1] - t1, tip_target[2] - t2
            norm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            limit = sup.settings.tip_speed_mm_s * self.period_s
            f = 1.0 if norm <= limit else limit / norm
            self.target = np.array((t0 + f * d0, t1 + f * d1, t2 + f * d2))
            q_before = self.law.q_star.copy()
            q_star = self.law.target_joints(self.target)
            reference = self.law.reference()
            # the condition number only climbs near straight; far from it roll moves the tip
            scale = 1.0 if abs(q_star[2]) > 0.3 else roll_scale(
                self.model.tip_jacobian(q_star), sup.settings.singular_low,
                sup.settings.singular_high, self.model.geometry.bending_length_mm)
            if scale < 1.0:
                self.roll_scaled += 1
                reference[1] = self.reference[1] + scale * (reference[1] - self.reference[1])
            # feed-forward: the target's own motion; the camera's corrections of the offset
            # are steps ruckig takes as positions
            velocity = (q_star - q_before) / self.period_s if self._servoing else None
            self.reference = reference
            self._servoing = True
            return self.smoother.step(self.reference, velocity)
        # HOLD and the rest: brake to rest within the limits, no reversal, and stay there
        self._servoing = False
        setpoint = self.smoother.brake()
        self.reference = setpoint.copy()
        return setpoint

    def hold_here(self, q: np.ndarray) -> None:
        """After enabling or a reset: everything starts from rest at the motors."""
        self.smoother.reset(q)
        self.reference = self.smoother.position.copy()
        self.law.q_star = np.asarray(q, float) + self.law.offset
