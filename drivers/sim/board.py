"""Images of a calibration board through the configured camera model, with their truth.

Rendering runs backwards, so every camera model is exact, the fisheye included: each
sub-pixel (2 x 2 per pixel) is undistorted once per camera to its ray; per view the ray meets
the board plane, the board's texture (OpenCV's own ChArUco image, or a chessboard drawn at
the same resolution) is sampled there, and the sub-pixels are averaged to the pixel. The light
sits at the camera, as an endoscope's does: irradiance falls with the square of the distance
and the cosine of incidence; then vignetting, lens blur, sensor noise. A view's truth is the
board pose ``T_cam_board`` and the inner corners projected by the camera model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from estimator.calibration.board import Board
from estimator.camera import CameraModel
from estimator.se3 import exp_twist, transform

__all__ = ["BoardRenderer", "BoardView", "board_poses"]

_SUPERSAMPLE = 2
_TEXTURE_PX_PER_MM = 60.0


@dataclass(frozen=True, eq=False)
class BoardView:
    """One rendered view: grey ``image`` (H, W) uint8, ``T_cam_board`` (4, 4), the inner
    corners in pixels ``corners_uv`` (N, 2) in `Board.object_points` order."""

    image: np.ndarray
    T_cam_board: np.ndarray
    corners_uv: np.ndarray


class BoardRenderer:
    """Renders a board at given poses through ``camera``; deterministic per seed and index."""

    def __init__(self, camera: CameraModel, board: Board, seed: int = 0,
                 light_reference_mm: float = 25.0, vignetting: float = 0.35,
                 noise_sigma: float = 2.0) -> None:
        self.camera, self.board, self.seed = camera, board, seed
        self.light_reference_mm = light_reference_mm
        self.noise_sigma = noise_sigma
        w, h, s = camera.width_px, camera.height_px, _SUPERSAMPLE
        u, v = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
        n, valid = camera.undistort(np.stack([u, v], axis=-1))
        self._rays = np.where(valid[..., None], n, 0.0)  # (hs, ws, 2); z = 1
        self._valid = valid
        r2 = np.sum(self._rays ** 2, axis=-1)
        # vignetting of the field angle, as cos^4 softened by the configured strength
        self._vignette = ((1.0 - vignetting) + vignetting / (1.0 + r2) ** 2).astype(np.float32)
        self._texture, self._margin_px = _texture(board)

    def render(self, T_cam_board: np.ndarray, index: int = 0,
               blur_sigma_px: float = 0.7) -> BoardView:
        """The view of the board at ``T_cam_board`` (4, 4); ``blur_sigma_px`` the lens blur."""
        R, t = T_cam_board[:3, :3], T_cam_board[:3, 3]
        d = self._rays
        normal = R[:, 2]
        denom = d[..., 0] * normal[0] + d[..., 1] * normal[1] + normal[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = float(normal @ t) / denom
            hit = self._valid & (lam > 0) & np.isfinite(lam)
            lam = np.where(hit, lam, 0.0)
        p = np.stack([d[..., 0] * lam - t[0], d[..., 1] * lam - t[1], lam - t[2]], axis=-1)
        xy = p @ R[:, :2]  # board coordinates of each hit, mm
        scale, m = _TEXTURE_PX_PER_MM, self._margin_px
        map_x = np.where(hit, m + xy[..., 0] * scale - 0.5, -1e4).astype(np.float32)
        map_y = np.where(hit, m + xy[..., 1] * scale - 0.5, -1e4).astype(np.float32)
        albedo = cv2.remap(self._texture, map_x, map_y, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        dist2 = lam ** 2 * (1.0 + np.sum(d ** 2, axis=-1))
        cos_in = np.abs(denom) / np.sqrt(1.0 + np.sum(d ** 2, axis=-1))
        with np.errstate(divide="ignore", invalid="ignore"):
            irradiance = np.where(hit, self.light_reference_mm ** 2 * cos_in / dist2, 0.0)
        radiance = albedo * irradiance.astype(np.float32) * self._vignette
        radiance = 1.0 - np.exp(-1.6 * radiance)  # a camera's soft shoulder, never a flat clip
        small = cv2.resize(radiance, (self.camera.width_px, self.camera.height_px),
                           interpolation=cv2.INTER_AREA)
        background = 0.06
        small = np.maximum(small, background * cv2.resize(
            self._vignette, small.shape[::-1], interpolation=cv2.INTER_AREA))
        if blur_sigma_px > 0:
            small = cv2.GaussianBlur(small, (0, 0), blur_sigma_px)
        rng = np.random.default_rng([self.seed, index])
        grey = 235.0 * small + rng.normal(0.0, self.noise_sigma, small.shape)
        image = np.clip(np.rint(grey), 0, 255).astype(np.uint8)
        obj = self.board.object_points()
        uv, _ = self.camera.project(obj @ R.T + t)
        return BoardView(image, np.array(T_cam_board), uv)


def _texture(board: Board) -> tuple[np.ndarray, float]:
    """The board's albedo (float32, 0.05 black to 0.9 white) with one square of white
    margin, and that margin in texture pixels."""
    sq = board.square_mm * _TEXTURE_PX_PER_MM
    margin = int(round(sq))
    w = int(round(board.cols * sq)) + 2 * margin
    h = int(round(board.rows * sq)) + 2 * margin
    if board.kind == "charuco":
        image = board.charuco().generateImage((w, h), marginSize=margin, borderBits=1)
    else:
        x = (np.arange(w) + 0.5 - margin) / sq
        y = (np.arange(h) + 0.5 - margin) / sq
        black = (np.floor(x)[None, :] + np.floor(y)[:, None]) % 2 == 0
        inside = (x >= 0)[None, :] & (x < board.cols)[None, :] & (y >= 0)[:, None] & \
            (y < board.rows)[:, None]
        image = np.where(black & inside, 0, 255).astype(np.uint8)
    albedo = 0.05 + 0.85 * image.astype(np.float32) / 255.0
    return albedo, float(margin)


def board_poses(camera: CameraModel, board: Board, count: int, seed: int = 0,
                distance_mm: tuple[float, float] = (12.0, 30.0), max_tilt_deg: float = 35.0,
                whole: bool = True) -> list[np.ndarray]:
    """``count`` board poses ``T_cam_board`` a calibration would take: distances across
    ``distance_mm``, tilted up to ``max_tilt_deg`` about a random axis in the board plane,
    centres spread over the field of view so the distorted periphery is covered. With
    ``whole`` every corner and a margin of half a square lie inside the image."""
    rng = np.random.default_rng(seed)
    w_mm, h_mm = board.size_mm()
    outline = np.array([[-0.5, -0.5], [w_mm / board.square_mm + 0.5, -0.5],
                        [w_mm / board.square_mm + 0.5, h_mm / board.square_mm + 0.5],
                        [-0.5, h_mm / board.square_mm + 0.5]]) * board.square_mm
    outline = np.hstack([outline, np.zeros((4, 1))])
    poses: list[np.ndarray] = []
    for _ in range(200 * count):
        if len(poses) == count:
            break
        z = rng.uniform(*distance_mm)
        axis = rng.normal(size=2)
        axis /= np.linalg.norm(axis)
        tilt = math.radians(rng.uniform(5.0, max_tilt_deg))
        spin = rng.uniform(-0.4, 0.4)
        R = exp_twist(np.array([axis[0] * tilt, axis[1] * tilt, spin, 0, 0, 0]))[:3, :3]
        # centre the board at a random field point, up to 0.8 of the half diagonal out
        u = rng.uniform(0.1, 0.9) * camera.width_px
        v = rng.uniform(0.1, 0.9) * camera.height_px
        n, ok = camera.undistort(np.array([[u, v]]))
        if not ok[0]:
            continue
        centre = np.array([n[0, 0], n[0, 1], 1.0]) * z
        t = centre - R @ np.array([w_mm / 2, h_mm / 2, 0.0])
        T = transform(R, t)
        if whole:
            uv, valid = camera.project(outline @ R.T + t)
            if not (np.all(valid) and np.all(camera.in_image(uv, margin_px=4.0))):
                continue
        poses.append(T)
    if len(poses) < count:
        raise ValueError(f"only {len(poses)} of {count} board poses fit the view: use a "
                         "smaller board or longer distances")
    return poses
