"""Without encoders, a tracker's prior from its own estimates: a constant-velocity model of
the joints.

State ``x = (q, dq/dt)`` (6,), covariance ``P`` (6, 6). Between frames ``dt`` apart the
velocity is constant but for a white acceleration of spread ``a`` per joint (one sigma):
``F = [[I, dt I], [0, I]]``, ``Q = a^2 [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]`` per joint. The
prediction's joints are the frame's prior; the frame's fit is then the Kalman update of
the joints, and the velocities follow through their correlation with them. A position-only
prior trailed a moving tip by several frames; this one does not.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .fit import Prior

__all__ = ["ConstantVelocity"]


class ConstantVelocity:
    """The motion state of one instrument's joints between fits without encoders."""

    def __init__(self, acceleration, speed, clip: Callable[[tuple], tuple]) -> None:
        """``acceleration``: the white acceleration's spread per joint (a zero: no motion
        prior at all); ``speed``: the first velocity's spread; ``clip``: the joint limits."""
        self.acceleration = tuple(float(a) for a in acceleration)
        self.speed = tuple(float(v) for v in speed)
        self.clip = clip
        self.state: tuple[float, np.ndarray, np.ndarray] | None = None  # (time, x, P)
        self._predicted: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self.state = None
        self._predicted = None

    def prior(self, time_s: float) -> Prior | None:
        """The joints predicted at ``time_s`` as a fit's prior; None without a state, or
        when the time is unknown or runs back. The prediction is kept for `update`."""
        self._predicted = None
        if self.state is None or not all(a > 0 for a in self.acceleration):
            return None
        t0, x, P = self.state
        dt = time_s - t0
        if not (math.isfinite(dt) and dt >= 0.0):
            return None
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        a2 = np.square(self.acceleration)
        Q = np.zeros((6, 6))
        Q[:3, :3] = np.diag(a2 * dt ** 4 / 4)
        Q[:3, 3:] = Q[3:, :3] = np.diag(a2 * dt ** 3 / 2)
        Q[3:, 3:] = np.diag(a2 * dt ** 2)
        x_pred = F @ x
        x_pred[:3] = self.clip(tuple(x_pred[:3]))
        P_pred = F @ P @ F.T + Q
        try:
            info = np.linalg.inv(P_pred[:3, :3])
        except np.linalg.LinAlgError:
            return None
        self._predicted = (x_pred, P_pred, info)
        return Prior(tuple(x_pred[:3].tolist()), (info[0, 0], info[0, 1], info[0, 2],
                                                   info[1, 1], info[1, 2], info[2, 2]))

    def update(self, time_s: float, q, cov_q: np.ndarray) -> None:
        """The state after a fit at ``time_s`` of joints ``q`` (3,), covariance ``cov_q``,
        whose prior was `prior`'s (module's note); without one, the fit starts the state,
        at rest, its velocities at ``speed``'s spread."""
        pred = self._predicted
        self._predicted = None
        if pred is None or not math.isfinite(time_s):
            P = np.zeros((6, 6))
            P[:3, :3] = cov_q
            P[3:, 3:] = np.diag(np.square(self.speed))
            self.state = (time_s, np.concatenate([np.asarray(q, float), np.zeros(3)]), P)
            return
        x_pred, P_pred, info = pred
        M = P_pred[:, :3] @ info
        x = x_pred + M @ (np.asarray(q, float) - x_pred[:3])
        P = P_pred - M @ (P_pred[:3, :3] - cov_q) @ M.T
        self.state = (time_s, x, 0.5 * (P + P.T))
