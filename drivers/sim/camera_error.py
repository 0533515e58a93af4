"""The simulated endoscope's true camera, which differs from its calibration.

A calibration is off by a percent in focal length and a pixel or two in the principal point
on any real platform; the estimator only ever has the calibrated figures (the config's
``[camera]``). Here the world's camera has the focal lengths times ``1 + s * focal_error``
(``s`` = ±1, drawn per seed) and its principal point ``centre_error_px`` away from the
calibrated one in a direction drawn per seed; the distortion is kept. The renderer and the
points camera of the simulation draw through it; nothing of the estimator or the controller
reads it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from estimator.camera import CameraIntrinsics

__all__ = ["CameraMismatch", "true_intrinsics"]

CAMERA_STREAM = 104729  # the seed's own random stream for the camera's error


@dataclass(frozen=True)
class CameraMismatch:
    """How the true camera differs from the calibrated one: focal length (fraction),
    principal point (px)."""

    focal_error: float = 0.0
    centre_error_px: float = 0.0


def true_intrinsics(calibrated: CameraIntrinsics, mismatch: CameraMismatch,
                    seed: int) -> CameraIntrinsics:
    """The camera the world of ``seed`` has (``calibrated`` itself when there is no
    mismatch)."""
    if mismatch.focal_error == 0.0 and mismatch.centre_error_px == 0.0:
        return calibrated
    rng = np.random.default_rng([seed, CAMERA_STREAM])
    sign = 1.0 if rng.random() < 0.5 else -1.0
    direction = rng.uniform(0.0, 2.0 * math.pi)
    scale = 1.0 + sign * mismatch.focal_error
    r = mismatch.centre_error_px
    return dataclasses.replace(
        calibrated, fx_px=calibrated.fx_px * scale, fy_px=calibrated.fy_px * scale,
        cx_px=calibrated.cx_px + r * math.cos(direction),
        cy_px=calibrated.cy_px + r * math.sin(direction))
