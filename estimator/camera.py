"""Camera models: pinhole with OpenCV's distortion, and the Kannala-Brandt fisheye.

Both map a point ``p_cam`` (X, Y, Z) in the camera frame (OpenCV convention, mm) through the
normalised coordinates ``n = (X/Z, Y/Z)`` to pixels ``uv = distort(n)``:

- ``PinholeCamera``: OpenCV's ``projectPoints`` model, distortion ``(k1, k2, p1, p2, k3)``
  (Brown-Conrady radial and tangential terms).
- ``FisheyeCamera``: ``cv2.fisheye``'s model, ``theta = atan(|n|)``,
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``, distortion
  ``(k1, k2, k3, k4)``; the model of wide-angle endoscopes (Kannala & Brandt, IEEE TPAMI
  28(8), 2006).

A point is valid when it lies in front of the camera (Z > ``MIN_DEPTH_MM``) and inside the
domain where the distortion is one-to-one (radius below the first turning point of the
radial profile, field angle below 90 degrees for the fisheye). Invalid points project to NaN
and are flagged in the returned mask, never silently wrapped.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from .errors import CameraModelError

__all__ = ["CameraIntrinsics", "CameraModel", "FisheyeCamera", "PinholeCamera", "make_camera"]

MIN_DEPTH_MM = 1e-6
_NEWTON_ITERATIONS = 30
_NEWTON_TOL = 1e-13


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics as calibrated. ``model`` is ``"pinhole"`` or ``"fisheye"``;
    ``distortion`` has 5 terms (k1, k2, p1, p2, k3) or 4 (k1..k4) respectively."""

    model: str
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...]

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, shape (3, 3)."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px],
                         [0.0, 0.0, 1.0]])


class CameraModel(ABC):
    """Projection, its Jacobian and undistortion; subclasses give the distortion map."""

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        if not (intrinsics.fx_px > 0 and intrinsics.fy_px > 0):
            raise CameraModelError("focal lengths must be > 0")
        self.intrinsics = intrinsics
        self.fx, self.fy = float(intrinsics.fx_px), float(intrinsics.fy_px)
        self.cx, self.cy = float(intrinsics.cx_px), float(intrinsics.cy_px)
        self.width_px, self.height_px = intrinsics.width_px, intrinsics.height_px
        self.max_radius = self._max_radius()

    # -- the distortion map, normalised -> pixels ---------------------------------------
    @abstractmethod
    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (x, y) -> distorted normalised (xd, yd), same shapes."""

    @abstractmethod
    def _distort_jacobian(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """d(xd, yd)/d(x, y), shape (..., 2, 2)."""

    @abstractmethod
    def _undistort(self, xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised -> normalised (NaN where there is no preimage)."""

    @abstractmethod
    def undistort_point(self, u: float, v: float) -> tuple[float, ...] | None:
        """One pixel -> ``(x, y, d00, d01, d10, d11)``: normalised coordinates and
        ``D = d uv / d n`` there (row-major), in plain floats; None without a preimage.

        The per-frame path of the tracker: the same maps as `undistort` and
        `distortion_jacobian`, without numpy's per-call cost on a handful of points.
        """

    @abstractmethod
    def _distort_point(self, x: float, y: float) -> tuple[float, ...]:
        """`_distort` and `_distort_jacobian` at one point in plain floats:
        ``(xd, yd, d00, d01, d10, d11)``."""

    @abstractmethod
    def _max_radius(self) -> float:
        """Largest normalised radius at which the distortion is still one-to-one."""

    # -- public API ------------------------------------------------------------------------
    def distort(self, n: np.ndarray) -> np.ndarray:
        """Normalised coordinates (..., 2) -> pixels (..., 2); NaN outside the domain."""
        n = np.asarray(n, dtype=float)
        x, y = n[..., 0], n[..., 1]
        xd, yd = self._distort(x, y)
        uv = np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)
        uv[~self._in_domain(x, y)] = np.nan
        return uv

    def distortion_jacobian(self, n: np.ndarray) -> np.ndarray:
        """d uv / d n at normalised coordinates (..., 2); shape (..., 2, 2), pixels."""
        n = np.asarray(n, dtype=float)
        D = self._distort_jacobian(n[..., 0], n[..., 1])
        D[..., 0, :] *= self.fx
        D[..., 1, :] *= self.fy
        return D

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (..., 3) in the camera frame -> (pixels (..., 2), valid (...,) bool)."""
        p_cam = np.asarray(p_cam, dtype=float)
        n, valid = self._normalise(p_cam)
        uv = self.distort(n)
        valid &= np.all(np.isfinite(uv), axis=-1)
        uv[~valid] = np.nan
        return uv, valid

    def project_jacobian(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixels (..., 2), d uv / d p_cam (..., 2, 3) and the valid mask (...,)."""
        p_cam = np.asarray(p_cam, dtype=float)
        n, valid = self._normalise(p_cam)
        uv = self.distort(n)
        valid &= np.all(np.isfinite(uv), axis=-1)
        z = np.where(valid, p_cam[..., 2], 1.0)
        dn = np.zeros(p_cam.shape[:-1] + (2, 3))
        dn[..., 0, 0] = 1.0 / z
        dn[..., 1, 1] = 1.0 / z
        dn[..., 0, 2] = -n[..., 0] / z
        dn[..., 1, 2] = -n[..., 1] / z
        J = self.distortion_jacobian(np.where(valid[..., None], n, 0.0)) @ dn
        uv[~valid] = np.nan
        J[~valid] = np.nan
        return uv, J, valid

    def project_point(self, px: float, py: float, pz: float,
                      jacobian: bool = False) -> tuple[float, ...] | None:
        """One point in the camera frame -> ``(u, v)``, with ``jacobian`` ``(u, v, j00, j01,
        j02, j10, j11, j12)`` (d uv / d p, row-major); None where `project` says invalid.

        The per-frame path of the servo law: the same maps as `project` and
        `project_jacobian`, without numpy's per-call cost on a handful of points.
        """
        if not (math.isfinite(px) and math.isfinite(py) and pz > MIN_DEPTH_MM
                and math.isfinite(pz)):
            return None
        x, y = px / pz, py / pz
        if not x * x + y * y < self.max_radius**2:
            return None
        xd, yd, d00, d01, d10, d11 = self._distort_point(x, y)
        u, v = self.fx * xd + self.cx, self.fy * yd + self.cy
        if not (math.isfinite(u) and math.isfinite(v)):
            return None
        if not jacobian:
            return u, v
        fx, fy = self.fx / pz, self.fy / pz
        return (u, v, fx * d00, fx * d01, -fx * (d00 * x + d01 * y),
                fy * d10, fy * d11, -fy * (d10 * x + d11 * y))

    def undistort(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) -> (normalised coordinates (..., 2), valid (...,) bool).

        Exact inverse of `distort` inside the domain (Newton iterations to 1e-13), NaN and
        invalid where a pixel has no preimage or is not finite.
        """
        uv = np.asarray(uv, dtype=float)
        xd = (uv[..., 0] - self.cx) / self.fx
        yd = (uv[..., 1] - self.cy) / self.fy
        with np.errstate(invalid="ignore"):
            x, y = self._undistort(xd, yd)
        n = np.stack([x, y], axis=-1)
        valid = np.all(np.isfinite(n), axis=-1)
        valid[valid] &= self._in_domain(x[valid], y[valid])
        n[~valid] = np.nan
        return n, valid

    def in_image(self, uv: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """True for finite pixels (..., 2) inside the sensor, ``margin_px`` from its edge."""
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return ((u >= margin_px) & (u <= self.width_px - 1 - margin_px)
                    & (v >= margin_px) & (v <= self.height_px - 1 - margin_px))

    def diagonal_fov_deg(self) -> float:
        """Field of view across the image diagonal, degrees (NaN past the model's domain)."""
        corners = np.array([[0.0, 0.0], [self.width_px - 1.0, self.height_px - 1.0]])
        n, valid = self.undistort(corners)
        if not np.all(valid):
            return float("nan")
        d = np.concatenate([n, np.ones((2, 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return math.degrees(math.acos(float(np.clip(d[0] @ d[1], -1.0, 1.0))))

    # -- helpers ---------------------------------------------------------------------------
    def _normalise(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = p_cam[..., 2]
        with np.errstate(invalid="ignore"):
            valid = np.all(np.isfinite(p_cam), axis=-1) & (z > MIN_DEPTH_MM)
        zs = np.where(valid, z, 1.0)
        n = p_cam[..., :2] / zs[..., None]
        n[~valid] = np.nan
        return n, valid

    def _in_domain(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.isfinite(x) & np.isfinite(y) & (x * x + y * y < self.max_radius**2)


def _first_turning_point(profile, r_stop: float) -> float:
    """Smallest r where d profile / dr stops being positive, scanned up to ``r_stop``."""
    r = np.linspace(0.0, r_stop, 200001)
    d = np.diff(profile(r))
    bad = np.nonzero(d <= 0.0)[0]
    return float(r[bad[0]]) if bad.size else r_stop


def _pinhole(x, y, k1, k2, k3, p1, p2, jacobian: bool = True):
    """OpenCV's pinhole distortion at normalised (x, y), plain floats or arrays alike:
    ``(xd, yd, d00, d01, d11)``, the distorted point and ``d(xd, yd)/d(x, y)`` (symmetric:
    ``d10 = d01``); ``(xd, yd)`` alone without ``jacobian``. The one definition every map
    of `PinholeCamera` uses."""
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    if not jacobian:
        return xd, yd
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    return (xd, yd, radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x,
            2.0 * xy * dradial + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x)


def _kb_theta_d(t, k1, k2, k3, k4):
    """The fisheye's ``theta_d(theta)``, plain floats or arrays alike."""
    t2 = t * t
    return t * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def _kb_theta_d_prime(t, k1, k2, k3, k4):
    """``d theta_d / d theta``, plain floats or arrays alike."""
    t2 = t * t
    return 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))


class PinholeCamera(CameraModel):
    """OpenCV's pinhole model with distortion ``(k1, k2, p1, p2, k3)``."""

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        if len(intrinsics.distortion) != 5:
            raise CameraModelError("pinhole distortion needs 5 terms (k1, k2, p1, p2, k3)")
        self.k1, self.k2, self.p1, self.p2, self.k3 = map(float, intrinsics.distortion)
        self._terms = (self.k1, self.k2, self.k3, self.p1, self.p2)
        super().__init__(intrinsics)

    def _max_radius(self) -> float:
        # One-to-one along every ray from the centre: the radial profile still rising and the
        # 2D Jacobian's determinant still positive (tangential terms fold the map earlier in
        # some directions than the radial profile alone says). Field angles up to ~89.4 deg.
        # radius 5 is a field angle of 78.7 deg, past any pinhole lens; 2e-3 steps, 5 deg apart
        r = np.linspace(0.0, 5.0, 2501)[1:]
        k1, k2, k3 = self.k1, self.k2, self.k3
        limit = _first_turning_point(lambda s: _pinhole(s, 0.0, k1, k2, k3, 0.0, 0.0,
                                                        jacobian=False)[0],
                                     100.0)
        angles = np.linspace(0.0, 2 * np.pi, 72, endpoint=False)
        x = r[None, :] * np.cos(angles)[:, None]
        y = r[None, :] * np.sin(angles)[:, None]
        D = self._distort_jacobian(x, y)
        det = D[..., 0, 0] * D[..., 1, 1] - D[..., 0, 1] * D[..., 1, 0]
        folded = np.nonzero(np.any(det <= 0.0, axis=0))[0]
        if folded.size:
            limit = min(limit, float(r[max(folded[0] - 1, 0)]))
        return limit

    def _distort(self, x, y):
        return _pinhole(x, y, *self._terms, jacobian=False)

    def _distort_jacobian(self, x, y):
        _, _, d00, d01, d11 = _pinhole(x, y, *self._terms)
        D = np.empty(np.shape(x) + (2, 2))
        D[..., 0, 0] = d00
        D[..., 0, 1] = d01
        D[..., 1, 0] = d01
        D[..., 1, 1] = d11
        return D

    def _distort_point(self, x, y):
        xd, yd, d00, d01, d11 = _pinhole(x, y, *self._terms)
        return xd, yd, d00, d01, d01, d11

    def _undistort(self, xd, yd):
        x, y = np.array(xd, dtype=float), np.array(yd, dtype=float)
        for _ in range(_NEWTON_ITERATIONS):
            fx, fy = self._distort(x, y)
            ex, ey = fx - xd, fy - yd
            D = self._distort_jacobian(x, y)
            det = D[..., 0, 0] * D[..., 1, 1] - D[..., 0, 1] * D[..., 1, 0]
            dx = (D[..., 1, 1] * ex - D[..., 0, 1] * ey) / det
            dy = (D[..., 0, 0] * ey - D[..., 1, 0] * ex) / det
            x, y = x - dx, y - dy
            if np.all(np.abs(dx) + np.abs(dy) < _NEWTON_TOL) or not np.any(np.isfinite(x)):
                break
        fx, fy = self._distort(x, y)
        bad = ~(np.abs(fx - xd) + np.abs(fy - yd) < 1e-9)
        x[bad] = np.nan
        y[bad] = np.nan
        return x, y


    def undistort_point(self, u, v):
        xd, yd = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        terms = self._terms
        x, y = xd, yd
        ex = ey = math.inf
        for _ in range(_NEWTON_ITERATIONS):
            fx, fy, a, b, d = _pinhole(x, y, *terms)
            ex, ey = fx - xd, fy - yd
            det = a * d - b * b
            if det == 0.0:
                return None
            x, y = x - (d * ex - b * ey) / det, y - (a * ey - b * ex) / det
            if abs(ex) + abs(ey) < 1e-15:
                break
        if not (abs(ex) + abs(ey) < 1e-9 and x * x + y * y < self.max_radius**2):
            return None
        _, _, a, b, d = _pinhole(x, y, *terms)
        return x, y, self.fx * a, self.fx * b, self.fy * b, self.fy * d


class FisheyeCamera(CameraModel):
    """``cv2.fisheye``'s Kannala-Brandt model with distortion ``(k1, k2, k3, k4)``."""

    def __init__(self, intrinsics: CameraIntrinsics) -> None:
        if len(intrinsics.distortion) != 4:
            raise CameraModelError("fisheye distortion needs 4 terms (k1, k2, k3, k4)")
        self.k = tuple(map(float, intrinsics.distortion))
        super().__init__(intrinsics)

    def _theta_d(self, t):
        return _kb_theta_d(t, *self.k)

    def _theta_d_prime(self, t):
        return _kb_theta_d_prime(t, *self.k)

    def _max_radius(self) -> float:
        theta_max = _first_turning_point(self._theta_d, math.pi / 2 - 1e-6)
        self.theta_max = theta_max
        return math.tan(theta_max)

    def _distort(self, x, y):
        r = np.sqrt(x * x + y * y)
        t = np.arctan(r)
        small = r < 1e-8
        scale = np.where(small, 1.0, self._theta_d(t) / np.where(small, 1.0, r))
        return x * scale, y * scale

    def _distort_jacobian(self, x, y):
        r = np.sqrt(x * x + y * y)
        small = r < 1e-8
        rs = np.where(small, 1.0, r)
        t = np.arctan(r)
        td = self._theta_d(t)
        scale = np.where(small, 1.0, td / rs)
        # d scale / dr / r; its limit at r -> 0 is 2 (k1 - 1/3)
        dscale = (self._theta_d_prime(t) / (1.0 + r * r) * r - td) / (rs**3)
        dscale = np.where(small, 2.0 * (self.k[0] - 1.0 / 3.0), dscale)
        D = np.empty(np.shape(x) + (2, 2))
        D[..., 0, 0] = scale + dscale * x * x
        D[..., 0, 1] = dscale * x * y
        D[..., 1, 0] = dscale * x * y
        D[..., 1, 1] = scale + dscale * y * y
        return D

    def _distort_point(self, x, y):
        r = math.sqrt(x * x + y * y)
        if r < 1e-8:
            scale, dscale = 1.0, 2.0 * (self.k[0] - 1.0 / 3.0)
        else:
            t = math.atan(r)
            td, tdp = _kb_theta_d(t, *self.k), _kb_theta_d_prime(t, *self.k)
            scale = td / r
            dscale = (tdp / (1.0 + r * r) * r - td) / (r**3)
        xy = dscale * x * y
        return x * scale, y * scale, scale + dscale * x * x, xy, xy, scale + dscale * y * y

    def _undistort(self, xd, yd):
        td = np.sqrt(xd * xd + yd * yd)
        t = np.minimum(td, self.theta_max)
        for _ in range(_NEWTON_ITERATIONS):
            step = (self._theta_d(t) - td) / self._theta_d_prime(t)
            t = t - step
            if np.all(np.abs(step) < _NEWTON_TOL) or not np.any(np.isfinite(t)):
                break
        ok = (np.abs(self._theta_d(t) - td) < 1e-9) & (t >= 0.0) & (t < self.theta_max)
        small = td < 1e-12
        scale = np.where(small, 1.0, np.tan(np.where(ok, t, 0.0)) / np.where(small, 1.0, td))
        scale = np.where(ok, scale, np.nan)
        return xd * scale, yd * scale


    def undistort_point(self, u, v):
        xd, yd = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        td = math.hypot(xd, yd)
        k = self.k
        t = min(td, self.theta_max)
        f = fp = math.nan
        for _ in range(_NEWTON_ITERATIONS):
            f, fp = _kb_theta_d(t, *k) - td, _kb_theta_d_prime(t, *k)
            t -= f / fp
            if abs(f) < 1e-15:
                break
        if not (abs(f) < 1e-9 and 0.0 <= t < self.theta_max):
            return None
        if td < 1e-12:
            x, y = xd, yd
            s, ds = 1.0, 2.0 * (k[0] - 1.0 / 3.0)
        else:
            r = math.tan(t)
            x, y = xd * r / td, yd * r / td
            s = td / r
            # d scale / dr / r, scale = theta_d / r, d theta / dr = 1 / (1 + r^2)
            ds = (fp / (1.0 + r * r) * r - td) / (r**3)
        return (x, y, self.fx * (s + ds * x * x), self.fx * ds * x * y,
                self.fy * ds * x * y, self.fy * (s + ds * y * y))


def make_camera(intrinsics: CameraIntrinsics) -> CameraModel:
    """The camera model named by ``intrinsics.model``."""
    models = {"pinhole": PinholeCamera, "fisheye": FisheyeCamera}
    if intrinsics.model not in models:
        raise CameraModelError(f"unknown camera model {intrinsics.model!r}; expected one of "
                               f"{sorted(models)}")
    return models[intrinsics.model](intrinsics)
