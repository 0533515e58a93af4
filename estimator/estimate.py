"""What the tracker reports (`PoseEstimate`, with a reason and each point's status as values)
and how it is tuned (`TrackerSettings`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .model import POINT_NAMES
from .modelerror import ModelError

__all__ = ["EstimateReason", "PointStatus", "PoseEstimate", "TrackerSettings", "agrees",
           "chi2_2dof_threshold"]

_CHI2_3_99 = 11.345  # chi-square, 3 degrees of freedom, 99 %


def chi2_2dof_threshold(probability: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom (closed form)."""
    return -2.0 * math.log1p(-probability)


class PointStatus(enum.Enum):
    """What the tracker did with one of A, B, C in a frame."""

    USED = "used"
    NOT_FINITE = "not finite"  # NaN / inf pixel or sigma: not seen, or broken input
    OUT_OF_DOMAIN = "outside camera model"  # pixel with no preimage through the distortion
    BEHIND_CAMERA = "predicted behind camera"
    GATED = "gated: far from prediction"
    RESIDUAL = "rejected: residual after fit"


class EstimateReason(enum.Enum):
    OK = "ok"
    NO_POINTS = "no usable point"
    TOO_FEW_POINTS = "too few points without an encoder prior"
    NOT_CONVERGED = "not converged"
    RESIDUAL = "residual above what the noise and the model explain"
    NO_START = "marker-less: no start found in the frame"
    SILHOUETTE = "marker-less: the frame's silhouette disagrees with the estimate"
    UNCERTAIN = "tip uncertainty above limit"


@dataclass(frozen=True)
class TrackerSettings:
    """Tuning of the tracker; units in the names.

    ``prior_std`` is the 1-sigma backlash uncertainty of the encoder-predicted q,
    (insertion mm, roll rad, bending rad); ``offset_correlation_s`` how long that error stays
    correlated (see the module's note; 0 takes every frame's prior from the encoders
    alone). The gate tests each point against the prediction
    with that spread widened by ``gate_prior_scale``: backlash is a dead band with heavy
    tails, not a Gaussian, and the projection is far from linear over a few sigmas of roll,
    while the outliers the gate is for (a wrong blob) lie tens of pixels away.
    ``model_error``: what the calibrated model may be off by (`modelerror`), counted in
    each estimate's ``cov_tip``; the validity test (``max_tip_std_mm``) is on the fit's own
    spread, which says whether the points pin the pose down.
    """

    prior_std: tuple[float, float, float] = (0.5, 0.1, 0.08)
    offset_correlation_s: float = 0.0  # 0: no frame is refitted with a carried offset
    max_iterations: int = 20
    gate_probability: float = 0.9999
    gate_prior_scale: float = 3.0
    max_tip_std_mm: float = 1.0
    step_tolerance: float = 1e-6
    model_error: ModelError = ModelError()  # exact
    # without encoders, a frame is fitted with the joints predicted from the last estimates
    # as its prior (`Tracker._motion_prior`): a constant velocity, changed by an
    # acceleration of this spread (1 sigma; mm/s^2, rad/s^2, rad/s^2), the first velocity
    # as uncertain as ``motion_speed``; the servo's limits. A zero fits each frame alone.
    motion_speed: tuple[float, float, float] = (15.0, 1.5, 1.5)
    motion_acceleration: tuple[float, float, float] = (300.0, 40.0, 40.0)


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One instrument in one frame.

    ``q`` (3,) [mm, rad, rad]; ``cov_q`` (3, 3); ``p_cam_tip`` (3,) mm, point C in C0;
    ``cov_tip`` (3, 3) mm^2; ``residual_px`` RMS reprojection error of the used points;
    ``point_status`` for A, B, C; ``time_s`` the capture time passed in.
    """

    q: np.ndarray
    cov_q: np.ndarray
    p_cam_tip: np.ndarray
    cov_tip: np.ndarray
    residual_px: float
    point_status: tuple[PointStatus, PointStatus, PointStatus]
    valid: bool
    reason: EstimateReason
    iterations: int
    time_s: float = math.nan

    @property
    def points_used(self) -> str:
        """Names of the points used, e.g. ``"AC"``."""
        return "".join(n for n, s in zip(POINT_NAMES, self.point_status, strict=True)
                       if s is PointStatus.USED)

    @property
    def tip_std_mm(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov_tip))


def agrees(estimate: PoseEstimate, mean, C: np.ndarray) -> bool:
    """Whether a frame's plain fit is consistent with a carried prior (``mean``, covariance
    ``C``): ``d^T (cov + C)^-1 d`` within the 99 % chi-square bound of 3 degrees of freedom.
    A frame whose points moved its fit away from what the frames before measured (a point
    taken on the other instrument) is left uncertain."""
    d = estimate.q - np.array(mean)
    try:
        return float(d @ np.linalg.solve(estimate.cov_q + C, d)) <= _CHI2_3_99
    except np.linalg.LinAlgError:
        return False
