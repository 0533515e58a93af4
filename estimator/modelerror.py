"""What the model may be off by, in the tip's covariance.

The tracker's covariance from the fit alone (the inverse information at the solution) says
how far the pixel noise moves the estimate. It says nothing of the model: a camera whose
calibration is off by a percent in focal length and a pixel or two in its centre, a channel
exit a fraction of a degree and of a millimetre from where its calibration put it, a bend
whose curvature is not constant. Each of these moves the estimate the same way frame after
frame: a bias, not noise, so no number of frames averages it out, and an estimate whose
reported spread leaves it out is overconfident by as much as the bias is large against the
noise (a NEES of 10 to 100 where 3 is consistent, measured in the realistic world).

So each of these parameters ``theta`` is given a spread (`ModelError`, 1 sigma each, the
calibration's stated accuracy) and carried into the tip's covariance as a *consider*
parameter (Schmidt's considered covariance; Bierman, *Factorization Methods for Discrete
Sequential Estimation*, 1977, ch. VIII): not estimated, but its effect on the estimate
counted. For a fit at ``q`` with whitened Jacobian ``H`` (``H = W d(pi)/dq``) and
information ``S = H^T H + P`` (P: the encoders' prior), a parameter error ``d theta``
shifts the points' images by ``D d theta`` (whitened), the fit absorbs ``dq = S^-1 H^T D
d theta`` of it, and the tip it reports is off from the true one by

    G d theta,   G = J_tip dq/dtheta - d(tip)/d(theta),

so the tip's covariance gains ``G diag(sigma^2) G^T``. The parameters (11):

- the camera: a common scale of the focal lengths (fraction) and the principal point (x, y,
  px); they move where a seen point lies, not the instrument;
- the channel exit's pose: a rotation and a translation in its own frame (3 + 3);
- the curvature's profile along the bend: ``kappa(u) = (q3 / L) (1 + a1 P1(x) + a2 P2(x))``,
  ``x = 2 u / L - 1``, Legendre's first two (zero-mean, so the total bend stays q3).

The effects are first order around the calibrated model, from the model's own kinematics
(the exit's by the adjoint, the profile's by Gauss–Legendre quadrature of the bend).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .camera import CameraModel
from .fit import Evaluation
from .model import InstrumentModel

__all__ = ["ModelError", "PARAMETERS", "model_covariance", "residual_spread", "sensitivity"]

PARAMETERS = ("focal_scale", "centre_x_px", "centre_y_px", "exit_rx", "exit_ry", "exit_rz",
              "exit_x_mm", "exit_y_mm", "exit_z_mm", "curvature_p1", "curvature_p2")

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(8)  # on [-1, 1]
TABLE_ROWS = 513  # the profile's effect tabulated over the bending range


@dataclass(frozen=True)
class ModelError:
    """The model's spread, 1 sigma per parameter: ``focal`` (fraction of the focal
    lengths), ``centre_px`` (each axis of the principal point), ``exit_deg`` and
    ``exit_mm`` (each axis of the exit's rotation and translation), ``curvature`` (each
    of the profile's two Legendre coefficients). All zero: the model is exact."""

    focal: float = 0.0
    centre_px: float = 0.0
    exit_deg: float = 0.0
    exit_mm: float = 0.0
    curvature: float = 0.0

    def __post_init__(self) -> None:
        for name in ("focal", "centre_px", "exit_deg", "exit_mm", "curvature"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"model error {name} = {v}: must be finite and >= 0")

    @property
    def exact(self) -> bool:
        return not any((self.focal, self.centre_px, self.exit_deg, self.exit_mm,
                        self.curvature))

    def variances(self) -> np.ndarray:
        """The 11 parameters' variances, in `PARAMETERS` order (rad for the rotation)."""
        r = math.radians(self.exit_deg)
        return np.square(np.array([self.focal, self.centre_px, self.centre_px, r, r, r,
                                   self.exit_mm, self.exit_mm, self.exit_mm,
                                   self.curvature, self.curvature]))


def _profile_effect(q3: np.ndarray, L: float) -> np.ndarray:
    """d(X, Z)/d(a1, a2) of the bend's points at arc lengths L/2 (A) and L (the bend's end:
    B and C) in c2's x-z plane, for each bend ``q3`` (n,): (n, 2 points, 2 rows X Z, 2
    coefficients). ``theta(s) = (q3 / L) (s + a1 F1(s) + a2 F2(s))``, F the profile's
    integrals; X = int sin theta, Z = int cos theta, differentiated at a = 0."""
    u = np.array([[0.5 * L], [L]])
    s = 0.5 * u * (_NODES + 1.0)  # (2, nodes)
    w = 0.5 * u * _WEIGHTS
    x = 2.0 * s / L - 1.0
    F = np.stack([s * s / L - s, 0.25 * L * (x ** 3 - x)], axis=1)  # (2, 2 coeff, nodes)
    k = (np.asarray(q3, float) / L)[:, None, None, None]
    theta = k * s[None, :, None, :]
    cw, sw = np.cos(theta) * w[None, :, None, :], np.sin(theta) * w[None, :, None, :]
    return k[:, :, :, 0][..., None] * np.stack([(F * cw).sum(-1), -(F * sw).sum(-1)], axis=2)


@functools.lru_cache(maxsize=16)
def _profile_table(L: float, lo: float, hi: float) -> tuple[float, float, tuple]:
    """`_profile_effect` over the bending range, tabulated for `_profile_at` (its 8 values
    per row: A's dX/da1, dX/da2, dZ/da1, dZ/da2, then the bend end's)."""
    q3 = np.linspace(lo, hi, TABLE_ROWS)
    rows = _profile_effect(q3, L).reshape(TABLE_ROWS, 8)
    return lo, (hi - lo) / (TABLE_ROWS - 1), tuple(tuple(r) for r in rows.tolist())


def _profile_at(table, q3: float) -> tuple[float, ...]:
    lo, step, rows = table
    f = min(max((q3 - lo) / step, 0.0), TABLE_ROWS - 1.000001)
    k = int(f)
    a = f - k
    r0, r1 = rows[k], rows[k + 1]
    return tuple(x + a * (y - x) for x, y in zip(r0, r1, strict=True))


def model_covariance(model: InstrumentModel, camera: CameraModel, error: ModelError,
                     ev: Evaluation, obs: list[tuple], pixels: list, pixel_whitening: list,
                     cov_q: np.ndarray) -> np.ndarray:
    """The tip's covariance from the model's spread (3, 3), for the fit ``ev`` at its q of
    the points ``obs`` (the tracker's: index, normalised x, y, whitening W) seen at
    ``pixels`` (3 rows of u, v), with ``pixel_whitening`` (per point, the 2x2 row-major
    whitening of a pixel displacement: 1/sigma, or the inverse Cholesky factor of its
    covariance), the fit's noise-only covariance ``cov_q`` (= S^-1)."""
    G = sensitivity(model, camera, ev, obs, pixels, pixel_whitening, cov_q)
    return (G * error.variances()) @ G.T


def sensitivity(model: InstrumentModel, camera: CameraModel, ev: Evaluation,
                obs: list[tuple], pixels: list, pixel_whitening: list, cov_q: np.ndarray,
                effects: list | None = None) -> np.ndarray:
    """``G`` (3, 11): how far the reported tip is from the true one per unit of each
    parameter's error (`PARAMETERS` order), to first order. The rows of E in plain floats
    (numpy's per-call cost on these 2x3 blocks would be most of the tracker's frame), the
    products of the whole matrices in numpy. ``effects``, when given,
    gets the rows of E (each whitened residual's change per unit of each parameter), two
    per used point, in the order of ``ev.r``."""
    q1, q2, q3 = ev.q
    geometry = model.geometry
    lo, hi = model.limits.lower[2], model.limits.upper[2]
    prof = _profile_at(_profile_table(geometry.bending_length_mm, lo, hi), q3)
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = \
        geometry.T_cam_exit.tolist()
    c, s = math.cos(q2), math.sin(q2)
    e0 = (c * r00 + s * r01, c * r10 + s * r11, c * r20 + s * r21)  # x of c2 in C0
    e2 = (r02, r12, r22)  # z of c2: the exit's
    R_cols = ((r00, r10, r20), (r01, r11, r21), (r02, r12, r22))
    cx, cy = camera.cx, camera.cy

    def shape_columns(i: int, p) -> list[tuple[float, float, float]]:
        """d p / d(exit rotation x y z, translation x y z, a1, a2): 8 columns in C0."""
        dx, dy, dz = p[0] - tx, p[1] - ty, p[2] - tz
        cols = [(-(dy * rz - dz * ry), -(dz * rx - dx * rz), -(dx * ry - dy * rx))
                for rx, ry, rz in R_cols]  # -(d x R_j)
        cols += R_cols
        xa1, xa2, za1, za2 = prof[:4] if i == 0 else prof[4:]
        cols.append(tuple(e0[k] * xa1 + e2[k] * za1 for k in range(3)))
        cols.append(tuple(e0[k] * xa2 + e2[k] * za2 for k in range(3)))
        return cols

    rows: list[list[float]] = []  # E, two rows per used point
    H_rows: list = []
    for (i, _nx, _ny, w00, w01, w10, w11), (h0, h1) in zip(obs, ev.H, strict=True):
        X, Y, Z = ev.points[i]
        iz = 1.0 / Z
        ux, uy = X * iz, Y * iz
        # the camera's: a seen pixel moved by the focal scale (radially from the centre)
        # and by the centre; then the shape's through the projection. Where the pixel
        # lies is the fit's projection, not the measurement: a regressor made of the
        # measured pixel holds its noise, and the noise's own square would then read as
        # evidence of a focal scale (`selfcal`)
        uv = camera.project_point(X, Y, Z)
        u, v = pixels[i] if uv is None else uv
        l00, l01, l10, l11 = pixel_whitening[i]
        du, dv = u - cx, v - cy
        row0 = [l00 * du + l01 * dv, -l00, -l01]
        row1 = [l10 * du + l11 * dv, -l10, -l11]
        for col in shape_columns(i, (X, Y, Z)):
            a = (col[0] - ux * col[2]) * iz
            b = (col[1] - uy * col[2]) * iz
            row0.append(w00 * a + w01 * b)
            row1.append(w10 * a + w11 * b)
        rows += [row0, row1]
        H_rows += [h0, h1]
    if effects is not None:
        effects += rows
    E, H = np.array(rows), np.array(H_rows)
    # what the fit takes of each parameter's effect, through the tip's Jacobian
    G = np.array(ev.columns[2]).T @ (cov_q @ (H.T @ E))
    G[:, 3:] -= np.array(shape_columns(2, ev.points[2])).T  # the true tip moves too
    return G


def residual_spread(model: InstrumentModel, camera: CameraModel, error: ModelError,
                    ev: Evaluation, obs: list[tuple], pixels: list, pixel_whitening: list,
                    cov_q: np.ndarray) -> list[np.ndarray]:
    """Per used point, the 2x2 covariance (whitened: in units of its pixel noise) of the
    residual the model's spread leaves after the fit: ``M E Sigma E^T M^T``, ``M = I - H
    S^-1 H^T`` (the joints take up the rest). What a point's residual may be without it
    being an outlier: a calibration a percent off leaves pixels, not tenths."""
    effects: list = []
    sensitivity(model, camera, ev, obs, pixels, pixel_whitening, cov_q, effects)
    E = np.array(effects)
    H = np.array([row for pair in ev.H for row in pair])
    ME = E - H @ (cov_q @ (H.T @ E))
    C = (ME * error.variances()) @ ME.T
    return [C[2 * k:2 * k + 2, 2 * k:2 * k + 2] for k in range(len(obs))]
