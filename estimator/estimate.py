"""What the tracker reports (`PoseEstimate`, with a reason and each point's status as values)
and how it is tuned (`TrackerSettings`)."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .consistency import CHI2_3_99
from .model import POINT_NAMES
from .modelerror import PARAMETERS, ModelError

__all__ = ["EstimateReason", "LearntModel", "PointStatus", "PoseEstimate", "TrackerSettings",
           "agrees", "chi2_2dof_threshold", "chi2_3dof_threshold",
           "encoder_reading"]


def chi2_2dof_threshold(probability: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom (closed form)."""
    return -2.0 * math.log1p(-probability)


def encoder_reading(q_encoder, lower, upper, std) -> tuple[float, float, float] | None:
    """An encoder reading (3,) as the tracker takes it, None when there is none or it is
    broken: not finite, or beyond a joint's ``lower``/``upper`` limit by more than 3 of its
    prior's ``std`` (the fit, held within the limits, would sit at one against it: a roll
    read at -4.57 rad for a joint limited to [-pi, pi])."""
    if q_encoder is None:
        return None
    q = tuple(float(x) for x in q_encoder)
    if len(q) != 3:  # not a reading: the caller's error
        raise ValueError(f"encoder reading {q_encoder!r}: expected the 3 joints")
    if not all(lo - 3.0 * s <= x <= hi + 3.0 * s
               for x, lo, hi, s in zip(q, lower, upper, std, strict=True)):
        return None
    return q[0], q[1], q[2]


def chi2_3dof_threshold(probability: float) -> float:
    """Quantile of the chi-square distribution with 3 degrees of freedom: its distribution
    function ``erf(sqrt(x / 2)) - sqrt(2 x / pi) exp(-x / 2)`` inverted by bisection."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability {probability}: must lie in (0, 1)")
    lo, hi = 0.0, 200.0
    for _ in range(100):
        x = 0.5 * (lo + hi)
        cdf = math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)
        lo, hi = (x, hi) if cdf < probability else (lo, x)
    return 0.5 * (lo + hi)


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
    learn_model: bool = False  # learn model_error's parameters online (`selfcal`)
    # without encoders, a frame is fitted with the joints predicted from the last estimates
    # as its prior (`Tracker._motion_prior`): a constant velocity, changed by an
    # acceleration of this spread (1 sigma; mm/s^2, rad/s^2, rad/s^2), the first velocity
    # as uncertain as ``motion_speed``; the servo's limits. A zero fits each frame alone.
    motion_speed: tuple[float, float, float] = (15.0, 1.5, 1.5)
    motion_acceleration: tuple[float, float, float] = (300.0, 40.0, 40.0)


class LearntModel(NamedTuple):
    """What the tracker has learnt of its model (`selfcal`), per parameter in `PARAMETERS`
    order: the value, its 1 sigma, whether it is pinned at its bound; and how many fits
    taught it since the last reset."""

    value: tuple[float, ...]
    std: tuple[float, ...]
    pinned: tuple[bool, ...]
    frames: int
    applied: bool = True  # whether the estimates are corrected by it (`ModelLearner.trusted`)

    def flat(self) -> list[float]:
        """Value, std and pinned (0 / 1), one after the other, then applied (0 / 1): a
        telemetry record's form."""
        return [*self.value, *self.std, *(float(p) for p in self.pinned), float(self.applied)]

    @classmethod
    def from_flat(cls, values, frames: int = -1) -> LearntModel:
        n = len(PARAMETERS)
        v = [float(x) for x in values]
        if len(v) != 3 * n + 1:
            raise ValueError(f"learnt model: {len(v)} values, expected {3 * n + 1}")
        return cls(tuple(v[:n]), tuple(v[n:2 * n]), tuple(x != 0.0 for x in v[2 * n:3 * n]),
                   frames, v[3 * n] != 0.0)

    def as_dict(self) -> dict:
        """``{parameter: {"value", "std", "pinned"}}``, ``"frames"`` and ``"applied"``:
        report.json's."""
        out: dict = {name: {"value": v, "std": s, "pinned": p} for name, v, s, p in
                     zip(PARAMETERS, self.value, self.std, self.pinned, strict=True)}
        out["frames"] = self.frames
        out["applied"] = self.applied
        return out


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One instrument in one frame.

    ``q`` (3,) [mm, rad, rad]; ``cov_q`` (3, 3); ``p_cam_tip`` (3,) mm, point C in C0;
    ``cov_tip`` (3, 3) mm^2; ``residual_px`` RMS reprojection error of the used points;
    ``point_status`` for A, B, C; ``time_s`` the capture time passed in; ``model`` what
    the tracker has learnt of its model by then (None unless it learns, `selfcal`).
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
    model: LearntModel | None = None  # what is learnt of the model, when it is learnt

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
        return float(d @ np.linalg.solve(estimate.cov_q + C, d)) <= CHI2_3_99
    except np.linalg.LinAlgError:
        return False
