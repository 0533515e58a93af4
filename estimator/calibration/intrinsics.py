"""Camera intrinsics from board views: OpenCV's calibration, checked view by view.

``calibrate_camera`` takes every view's detection (None where the board was not found) and:

1. sets aside views without a board, with too few corners, or blurred (`board.sharpness`
   below ``min_sharpness``), each with its reason;
2. calibrates the model: ``cv2.calibrateCamera`` for the pinhole with distortion (k1, k2, p1,
   p2, k3; Zhang, IEEE TPAMI 22(11), 2000), ``cv2.fisheye.calibrate`` for the Kannala-Brandt
   model (k1..k4) that wide-angle endoscopes need;
3. reprojects every view through this package's own camera model (`estimator.camera`, the one
   the tracker uses) and rejects as outliers the views whose RMS exceeds
   ``outlier_factor`` times the median (and ``outlier_floor_px``), then calibrates again,
   until none is rejected;
4. refuses a result it cannot trust: fewer than ``min_views`` views left, or views that all
   face the camera alike (the focal length and the distance then trade off, and the
   distortion is seen at one field angle only).

The standard deviations of fx, fy, cx, cy come from the Gauss-Newton information of all
reprojection residuals (intrinsics and every view's pose together), scaled by the residual
variance: what the data determine, not what OpenCV's optimiser happened to return.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraIntrinsics, make_camera
from ..errors import CameraModelError
from ..se3 import exp_twist, transform
from .board import BoardDetection
from .errors import CalibrationError

__all__ = ["CameraCalibration", "ViewResult", "calibrate_camera"]

MODELS = ("pinhole", "fisheye")


@dataclass(frozen=True)
class ViewResult:
    """What became of one image: ``used``, or the ``reason`` it was set aside; its corners
    and its reprojection RMS (px, NaN when it was never calibrated with)."""

    name: str
    used: bool
    reason: str
    corners: int
    rms_px: float


@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """The calibrated ``intrinsics``, their 1-sigma ``std_px`` (fx, fy, cx, cy), the RMS
    reprojection error over the used views, every view's fate, the used views' board poses
    ``T_cam_board`` by name, and the spread of the board orientations (deg)."""

    intrinsics: CameraIntrinsics
    std_px: tuple[float, float, float, float]
    rms_px: float
    views: tuple[ViewResult, ...]
    T_cam_board: dict
    tilt_spread_deg: float


def calibrate_camera(views: list[tuple[str, BoardDetection | None]], image_size: tuple[int, int],
                     model: str, min_views: int = 6, min_corners: int = 8,
                     min_sharpness: float = 0.06, outlier_factor: float = 3.0,
                     outlier_floor_px: float = 0.5,
                     min_tilt_spread_deg: float = 10.0) -> CameraCalibration:
    """Calibrate ``model`` from named board detections of ``image_size`` (width, height) px."""
    if model not in MODELS:
        raise CalibrationError(f"model {model!r}: expected one of {list(MODELS)}")
    fate: dict[str, tuple[str, int]] = {}
    usable: dict[str, BoardDetection] = {}
    for name, det in views:
        if det is None:
            fate[name] = ("board not found", 0)
        elif len(det.ids) < min_corners:
            fate[name] = (f"{len(det.ids)} corners, fewer than {min_corners}", len(det.ids))
        elif det.sharpness < min_sharpness:
            fate[name] = (f"blurred (sharpness {det.sharpness:.3f} < {min_sharpness})",
                          len(det.ids))
        else:
            usable[name] = det
    while True:
        _enough(usable, fate, len(views), min_views)
        intrinsics, poses = _calibrate(usable, image_size, model)
        rms = {n: _view_rms(intrinsics, poses[n], usable[n]) for n in usable}
        limit = max(outlier_factor * float(np.median(list(rms.values()))), outlier_floor_px)
        outliers = [n for n, r in rms.items() if r > limit]
        if not outliers:
            break
        for n in outliers:
            fate[n] = (f"outlier (RMS {rms[n]:.2f} px > {limit:.2f} px)", len(usable[n].ids))
            del usable[n]
    spread = _tilt_spread_deg(poses)
    if spread < min_tilt_spread_deg:
        raise CalibrationError(
            f"degenerate views: the {len(usable)} boards face the camera within {spread:.1f} deg "
            f"of each other (need {min_tilt_spread_deg:g}); tilt the board 20-40 deg in "
            "different directions between images")
    std = _intrinsic_std(intrinsics, poses, usable)
    total = math.sqrt(sum(rms[n] ** 2 * len(usable[n].ids) for n in usable)
                      / sum(len(usable[n].ids) for n in usable))
    results = []
    for name, _ in views:
        if name in usable:
            results.append(ViewResult(name, True, "", len(usable[name].ids), rms[name]))
        else:
            reason, corners = fate[name]
            results.append(ViewResult(name, False, reason, corners,
                                      rms.get(name, math.nan)))
    return CameraCalibration(intrinsics, std, total, tuple(results), poses, spread)


def _enough(usable: dict, fate: dict, total: int, min_views: int) -> None:
    if len(usable) >= min_views:
        return
    reasons: dict[str, int] = {}
    for reason, _ in fate.values():
        key = reason.split(" (")[0]
        reasons[key] = reasons.get(key, 0) + 1
    why = ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items()))
    raise CalibrationError(f"too few usable images: {len(usable)} of {total} "
                           f"(need {min_views}{'; ' + why if why else ''})")


def _calibrate(usable: dict[str, BoardDetection], image_size, model: str):
    names = list(usable)
    obj = [usable[n].object_points.astype(np.float64).reshape(-1, 1, 3) for n in names]
    img = [usable[n].image_points.astype(np.float64).reshape(-1, 1, 2) for n in names]
    w, h = image_size
    try:
        if model == "pinhole":
            obj32 = [o.astype(np.float32) for o in obj]
            img32 = [i.astype(np.float32) for i in img]
            _, K, D, rvecs, tvecs = cv2.calibrateCamera(obj32, img32, (w, h), None, None)
            distortion = tuple(float(x) for x in D.ravel()[:5])
        else:
            flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
            criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
            _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
                obj, img, (w, h), np.eye(3), np.zeros(4), flags=flags, criteria=criteria)
            distortion = tuple(float(x) for x in D.ravel()[:4])
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV's {model} calibration failed on these views: "
                               f"{str(exc).strip().splitlines()[-1]}") from None
    intrinsics = CameraIntrinsics(model, w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                                  float(K[1, 2]), distortion)
    try:
        make_camera(intrinsics)
    except CameraModelError as exc:
        raise CalibrationError(f"the calibrated {model} model is unusable: {exc}") from None
    poses = {}
    for n, r, t in zip(names, rvecs, tvecs, strict=True):
        R, _ = cv2.Rodrigues(np.asarray(r, float).reshape(3))
        poses[n] = transform(R, np.asarray(t, float).reshape(3))
    return intrinsics, poses


def _view_rms(intrinsics: CameraIntrinsics, T_cam_board: np.ndarray,
              det: BoardDetection) -> float:
    camera = make_camera(intrinsics)
    p = det.object_points @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
    uv, valid = camera.project(p)
    if not np.all(valid):
        return math.inf
    return float(np.sqrt(np.mean(np.sum((uv - det.image_points) ** 2, axis=1))))


def _tilt_spread_deg(poses: dict[str, np.ndarray]) -> float:
    """Largest angle between two boards' normals, deg."""
    normals = np.array([T[:3, 2] for T in poses.values()])
    cosines = np.clip(normals @ normals.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))


def _intrinsic_std(intrinsics: CameraIntrinsics, poses: dict, usable: dict) -> tuple:
    """1-sigma of (fx, fy, cx, cy) from the information of all residuals: numerical
    Jacobian over the intrinsics and every view's pose (a small twist on each)."""
    names = list(usable)
    k0 = np.array([intrinsics.fx_px, intrinsics.fy_px, intrinsics.cx_px, intrinsics.cy_px,
                   *intrinsics.distortion])
    n_k = len(k0)

    def camera(k: np.ndarray):
        return make_camera(CameraIntrinsics(intrinsics.model, intrinsics.width_px,
                                            intrinsics.height_px, k[0], k[1], k[2], k[3],
                                            tuple(k[4:])))

    def view_residual(cam, i: int, T: np.ndarray) -> np.ndarray:
        det = usable[names[i]]
        uv, _ = cam.project(det.object_points @ T[:3, :3].T + T[:3, 3])
        return (uv - det.image_points).ravel()

    def residuals(k: np.ndarray) -> np.ndarray:
        cam = camera(k)
        return np.concatenate([view_residual(cam, i, poses[n]) for i, n in enumerate(names)])

    cam0 = camera(k0)
    sizes = [2 * len(usable[n].ids) for n in names]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    J = np.zeros((offsets[-1], n_k + 6 * len(names)))
    for j in range(n_k):
        h = 1e-6 * max(abs(k0[j]), 1.0)
        kp, km = k0.copy(), k0.copy()
        kp[j] += h
        km[j] -= h
        J[:, j] = (residuals(kp) - residuals(km)) / (2 * h)
    for i, n in enumerate(names):
        for j in range(6):
            xi = np.zeros(6)
            xi[j] = 1e-6
            rp = view_residual(cam0, i, poses[n] @ exp_twist(xi))
            rm = view_residual(cam0, i, poses[n] @ exp_twist(-xi))
            J[offsets[i]:offsets[i + 1], n_k + 6 * i + j] = (rp - rm) / 2e-6
    r0 = residuals(k0)
    r = r0
    dof = max(len(r) - J.shape[1], 1)
    sigma2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * sigma2
    except np.linalg.LinAlgError:
        raise CalibrationError("the views do not determine the intrinsics (singular "
                               "information matrix)") from None
    std = np.sqrt(np.maximum(np.diag(cov)[:4], 0.0))
    return tuple(float(s) for s in std)
