"""A frame's points as the tracker's fit uses them: undistorted to normalised coordinates,
each with the whitening of its pixel noise carried through the distortion."""

from __future__ import annotations

import math

from .camera import CameraModel
from .estimate import PointStatus

__all__ = ["observations"]


def observations(camera: CameraModel, uv, sigma, status, whitening: list,
                 cov=None) -> list[tuple]:
    """Usable points as ``(index, nx, ny, w00, w01, w10, w11)``: normalised coordinates
    and the whitening ``W = D / sigma`` (D = d uv / d n there), or ``W = L^-1 D`` with
    ``L L^T`` the pixel covariance. ``status`` gets why a point is not usable;
    ``whitening`` each point's whitening of a pixel displacement (row-major 2x2)."""
    obs = []
    for i, ((u, v), s) in enumerate(zip(uv, sigma, strict=True)):
        if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(s) and s > 0):
            status[i] = PointStatus.NOT_FINITE
            continue
        point = camera.undistort_point(u, v)
        if point is None:
            status[i] = PointStatus.OUT_OF_DOMAIN
            continue
        x, y, d00, d01, d10, d11 = point
        if cov is None:
            obs.append((i, x, y, d00 / s, d01 / s, d10 / s, d11 / s))
            whitening[i] = (1.0 / s, 0.0, 0.0, 1.0 / s)
            continue
        a, b, c = cov[i, 0, 0], cov[i, 0, 1], cov[i, 1, 1]
        l11 = math.sqrt(a)
        l21 = b / l11
        l22 = math.sqrt(max(c - l21 * l21, 1e-12))
        # inverse of the Cholesky factor [[l11, 0], [l21, l22]], applied to D
        i00, i10, i11 = 1.0 / l11, -l21 / (l11 * l22), 1.0 / l22
        obs.append((i, x, y, i00 * d00, i00 * d01, i10 * d00 + i11 * d10,
                    i10 * d01 + i11 * d11))
        whitening[i] = (i00, 0.0, i10, i11)
    return obs
