"""The visual-servoing laws: where the motors must go so that the tip goes to the target.

The motors are commanded to ``q_ref = q*(t) - d``: ``q*`` the joints that put the model's
tip at the teleop target (tip IK, every cycle, on the branch of the previous one: the
feed-forward of the target's motion), ``d`` the estimated offset between the true joints and
the motors' (backlash, slack, cable stretch), which the camera measures.

Each new estimate corrects ``d``, latency-aware: it is compared with the motors at the
frame's *capture* time, ``q_m(t_c) + d``, not with the motors now.

- ``tip`` law: the tip error ``e = p_est - f_C(q_m(t_c) + d)`` through the damped inverse of
  the 3x3 tip Jacobian, ``d += gain J^+ e``;
- ``ibvs`` law (image-based, Chaumette & Hutchinson 2006): the feature error
  ``e = s - s_hat`` of the measured A, B, C against their projections at
  ``q_m(t_c) + d``, through the damped pseudo-inverse of the image Jacobian
  ``J = d pi(f(q)) / dq`` at the estimate, ``d += gain J^+ e`` (the classic
  ``q_dot = -lambda J^+ (s* - s)`` with the target's features moved into ``q*``).

Damped least squares (Nakamura 1991) keeps both finite at the straight-roll singularity, where
roll is neither seen nor corrected.

Backlash (beyond the reference method): the offset of a joint with a dead band depends on
the direction it was last driven, by the band's width. So each joint keeps two offsets, one
per direction: an estimate corrects the one of the direction the motor moved in at the
frame's capture time, and the reference uses the one of the direction the target is heading.
Their difference is the online estimate of the backlash (`backlash`), and on a reversal the
reference jumps across the band at once (inverse compensation) instead of waiting for the
camera to see the tip lag. Measured in ``endoservo sim --camera points``: tracking 0.91 /
0.80 mm RMS with it against 0.74 / 0.63 mm without, because crossing the band takes the
motor up to a second at teleoperation speeds, and meanwhile the camera sees the old side's
offset while the motor already moves the new way; a two-state model does not describe a
play operator. So it is off by default (one offset per joint); the model that fits is the
play operator itself, with its width and position estimated online.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from estimator import InstrumentModel, PoseEstimate, solve_tip
from estimator.camera import CameraModel

__all__ = ["LawKind", "LawSettings", "ServoLaw"]


class LawKind(enum.Enum):
    IBVS = "ibvs"
    TIP = "tip"


@dataclass(frozen=True)
class LawSettings:
    kind: LawKind = LawKind.IBVS
    gain: float = 0.5  # of the measured offset error corrected per camera frame
    damping: float = 0.02  # DLS: lambda^2 relative to the largest squared singular value
    max_offset: tuple[float, float, float] = (3.0, 0.4, 0.5)  # mm, rad, rad
    feedback: bool = True  # False: the open-loop baseline, motors driven by the IK alone
    backlash_compensation: bool = False  # see the module text: measured worse, off
    direction_threshold: tuple[float, float, float] = (1e-4, 2e-5, 2e-5)  # per cycle


def _dls(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares solution of ``J x = e``, each joint damped by its own diagonal
    (insertion in mm and the angles in rad differ in scale by orders of magnitude: a common
    damping would all but freeze the joint with the small column), plus a floor so a column
    that vanishes (roll of a straight instrument) gets no correction."""
    JTJ = J.T @ J
    d = np.diag(JTJ)
    floor = 1e-6 * max(float(d.max()), 1e-12)
    return np.linalg.solve(JTJ + damping * np.diag(d) + floor * np.eye(J.shape[1]), J.T @ e)


class ServoLaw:
    """One instrument's law: ``target_joints`` (IK, feed-forward), ``reference`` and the
    camera correction ``correct``."""

    def __init__(self, model: InstrumentModel, camera: CameraModel, settings: LawSettings,
                 q0: np.ndarray) -> None:
        self.model = model
        self.camera = camera
        self.settings = settings
        self.offsets = np.zeros((2, 3))  # row 0: moving down (-), row 1: moving up (+)
        self.direction = np.ones(3, int)  # the target's direction per joint (0 -, 1 +)
        self.q_star = np.asarray(q0, float).copy()
        self.unreachable = 0
        self._max = np.asarray(settings.max_offset)
        self._threshold = np.asarray(settings.direction_threshold)

    @property
    def offset(self) -> np.ndarray:
        """The offset in use: per joint, the one of the target's direction."""
        return self.offsets[self.direction, np.arange(3)]

    @property
    def backlash(self) -> np.ndarray:
        """Estimated dead band per joint (mm, rad, rad): up-offset minus down-offset is
        minus the band, as the output trails the motor by half of it either way."""
        return self.offsets[0] - self.offsets[1]

    def target_joints(self, p_target: np.ndarray) -> np.ndarray:
        """q* for a tip target, on the branch of the last one; the closest reachable pose
        when the target is out of reach (counted)."""
        result = solve_tip(self.model, p_target, self.q_star, max_iterations=20,
                           same_branch=True)
        if not result.converged:
            self.unreachable += 1
        moved = result.q - self.q_star
        if self.settings.backlash_compensation:
            big = np.abs(moved) > self._threshold
            self.direction[big] = (moved[big] > 0).astype(int)
        self.q_star = result.q
        return result.q

    def reference(self) -> np.ndarray:
        return self.q_star - self.offset

    def correct(self, estimate: PoseEstimate, pixels: np.ndarray,
                q_motor_at_capture: np.ndarray,
                direction_at_capture: np.ndarray | None = None) -> None:
        """Update the offsets from one valid estimate (and its detected pixels, for IBVS).
        ``direction_at_capture`` (3,) 0/1: which way each motor was moving then."""
        s = self.settings
        if not (s.feedback and estimate.valid):
            return
        rows = self.direction if direction_at_capture is None else \
            np.asarray(direction_at_capture, int)
        cols = np.arange(3)
        q_pred = q_motor_at_capture + self.offsets[rows, cols]
        if s.kind is LawKind.TIP:
            e = estimate.p_cam_tip - self.model.tip(q_pred)
            J = self.model.tip_jacobian(estimate.q)
        else:
            seen = np.all(np.isfinite(pixels), axis=1)
            if not seen.any():
                return
            P_pred = self.model.points(q_pred)
            uv_pred, ok = self.camera.project(P_pred)
            P, Jq = self.model.points_and_jacobian(estimate.q)
            _, Jpx, ok2 = self.camera.project_jacobian(P)
            use = seen & ok & ok2
            if not use.any():
                return
            e = (pixels[use] - uv_pred[use]).ravel()
            J = np.concatenate([Jpx[i] @ Jq[3 * i:3 * i + 3] for i in np.nonzero(use)[0]])
        step = _dls(J, e, s.damping)
        if s.backlash_compensation:
            self.offsets[rows, cols] = np.clip(self.offsets[rows, cols] + s.gain * step,
                                               -self._max, self._max)
        else:
            self.offsets[:] = np.clip(self.offsets[0] + s.gain * step, -self._max, self._max)
