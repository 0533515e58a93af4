"""Calibration boards and their detection.

A board is ``rows`` x ``cols`` squares of ``square_mm``; its frame has the origin at the
outer corner of the first square, x along the columns, y along the rows, z into the board
(OpenCV's convention), so a board facing the camera has z pointing away from it. The corners
used are the inner ones, ``(rows - 1) x (cols - 1)``:

- ``chessboard``: all inner corners or none (OpenCV needs the whole board in view), found by
  ``cv2.findChessboardCorners`` (``findChessboardCornersSB`` was tried: on steep fisheye
  views it finds fewer boards and its corners are 3-5 times further from the truth);
- ``charuco``: a chessboard with ArUco markers in its white squares; any subset of corners
  identified by the markers, so a board partly out of the wide-angle view still counts.

Chessboard corners are refined by ``cv2.cornerSubPix`` with a window sized to the squares
in view; the ChArUco detector refines its own.

A chessboard's corner grid is symmetric under a half turn and OpenCV may number it from
either end; each view gets its own pose in the calibration, so either numbering fits the same
intrinsics.

``sharpness`` measures how crisp the board's edges are: the mean squared Laplacian over the
board's image hull divided by the squared contrast of its squares, so it depends neither on
exposure nor on how much of the image the board fills. A blurred view biases the corners of
a distorted lens toward its centre and is rejected rather than averaged in.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import CalibrationError

__all__ = ["Board", "BoardDetection", "detect_board", "sharpness"]

KINDS = ("chessboard", "charuco")
_DICTIONARIES = {"4x4_50": cv2.aruco.DICT_4X4_50, "4x4_100": cv2.aruco.DICT_4X4_100,
                 "5x5_100": cv2.aruco.DICT_5X5_100, "6x6_250": cv2.aruco.DICT_6X6_250}
MIN_CHARUCO_CORNERS = 8


@dataclass(frozen=True)
class Board:
    """A calibration board: ``rows`` x ``cols`` squares of ``square_mm``; for ChArUco the
    markers' side ``marker_mm`` (default 0.7 of the square) and their dictionary."""

    kind: str
    rows: int
    cols: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str = "4x4_50"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise CalibrationError(f"board kind {self.kind!r}: expected one of {list(KINDS)}")
        if self.rows < 3 or self.cols < 3:
            raise CalibrationError(f"board {self.rows}x{self.cols} squares: expected at least "
                                   "3x3")
        if not self.square_mm > 0:
            raise CalibrationError(f"square {self.square_mm} mm: expected > 0")
        if self.kind == "charuco":
            if self.dictionary not in _DICTIONARIES:
                raise CalibrationError(f"dictionary {self.dictionary!r}: expected one of "
                                       f"{list(_DICTIONARIES)}")
            marker = self.marker_mm if self.marker_mm is not None else 0.7 * self.square_mm
            if not 0 < marker < self.square_mm:
                raise CalibrationError(f"marker {marker} mm: expected inside the square "
                                       f"(0, {self.square_mm}) mm")
            object.__setattr__(self, "marker_mm", marker)
            if self.rows * self.cols // 2 > self._aruco_dictionary().bytesList.shape[0]:
                raise CalibrationError(f"board {self.rows}x{self.cols}: more markers than "
                                       f"dictionary {self.dictionary} holds")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners (per row, per column), as OpenCV's chessboard functions take them."""
        return self.cols - 1, self.rows - 1

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, shape ((rows-1)(cols-1), 3), mm, row-major from
        the first square (the order of both detectors' ids)."""
        j, i = np.meshgrid(np.arange(1, self.cols), np.arange(1, self.rows))
        return np.stack([j.ravel() * self.square_mm, i.ravel() * self.square_mm,
                         np.zeros(j.size)], axis=1)

    def size_mm(self) -> tuple[float, float]:
        return self.cols * self.square_mm, self.rows * self.square_mm

    def _aruco_dictionary(self):
        return cv2.aruco.getPredefinedDictionary(_DICTIONARIES[self.dictionary])

    def charuco(self):
        """The OpenCV ``CharucoBoard`` of this board (``charuco`` only)."""
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm,
                                       self._aruco_dictionary())
        return board


@dataclass(frozen=True, eq=False)
class BoardDetection:
    """Corners found in one image: ``image_points`` (N, 2) px, ``object_points`` (N, 3) mm
    in the board frame, ``ids`` (N,) into `Board.object_points`, and the view's sharpness."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray
    sharpness: float


def detect_board(gray: np.ndarray, board: Board) -> BoardDetection | None:
    """The board's corners in a grey image (H, W) uint8, or None when the board is not found
    (a chessboard not entirely in view; a ChArUco board with fewer than 8 corners)."""
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise CalibrationError(f"expected a grey uint8 image, got {gray.dtype} {gray.shape}")
    if board.kind == "chessboard":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)
        if not found:
            return None
        ids = np.arange(len(corners))
        uv = _refine(gray, corners.reshape(-1, 2).astype(np.float32), board, ids)
    else:
        detector = cv2.aruco.CharucoDetector(board.charuco())
        corners, found_ids, _, _ = detector.detectBoard(gray)
        if corners is None or found_ids is None or len(found_ids) < MIN_CHARUCO_CORNERS:
            return None
        ids = found_ids.ravel().astype(int)
        # the detector's own sub-pixel step: a second cornerSubPix with a window wide enough
        # to be precise reaches the markers' edges and doubles the error (measured)
        uv = corners.reshape(-1, 2).astype(float)
    return BoardDetection(uv, board.object_points()[ids], ids, sharpness(gray, uv))


def _refine(gray: np.ndarray, uv: np.ndarray, board: Board, ids: np.ndarray) -> np.ndarray:
    """Sub-pixel corners by ``cv2.cornerSubPix``; its window stays inside the squares around
    each corner (under 0.4 of the smallest corner spacing seen), or a neighbouring corner's
    edges would pull it."""
    per_row = board.cols - 1
    row, col = np.divmod(ids, per_row)
    index = {(int(r), int(c)): k for k, (r, c) in enumerate(zip(row, col, strict=True))}
    spacing = [float(np.linalg.norm(uv[k] - uv[index[(r, c + 1)]]))
               for (r, c), k in index.items() if (r, c + 1) in index]
    spacing += [float(np.linalg.norm(uv[k] - uv[index[(r + 1, c)]]))
                for (r, c), k in index.items() if (r + 1, c) in index]
    half = int(np.clip(0.4 * min(spacing), 2, 7)) if spacing else 3
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    refined = cv2.cornerSubPix(gray, uv.reshape(-1, 1, 2).copy(), (half, half), (-1, -1),
                               criteria)
    return refined.reshape(-1, 2).astype(float)


def sharpness(gray: np.ndarray, corners_uv: np.ndarray) -> float:
    """Mean squared Laplacian over the corners' convex hull over the squared contrast
    (95th minus 5th percentile of the grey levels there): 0.12-0.9 for crisp rendered views,
    below 0.045 at a lens blur of 2 px sigma, falling as the square of the blur."""
    hull = cv2.convexHull(corners_uv.astype(np.float32)).astype(np.int32)
    mask = np.zeros(gray.shape, np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    inside = mask.astype(bool)
    if inside.sum() < 16:
        return 0.0
    values = gray[inside].astype(float)
    contrast = float(np.percentile(values, 95) - np.percentile(values, 5))
    if contrast <= 0:
        return 0.0
    lap = cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3)
    return float(np.mean(lap[inside] ** 2)) / contrast ** 2
