"""The marker-less detector's segmentations of a frame (`markerless`'s note): the tissue's
saturation measured over the whole frame (`Look`), the sharp and the graded masks, and a
frame's segmentation computed only where a profile samples it (`Segmented`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Look", "Segmented", "measure_look", "nearest_crossing", "segment"]


@dataclass(frozen=True)
class Look:
    """A frame's tissue saturation (HSV, 0-255), and whether it is saturated enough to tell
    an instrument from it."""

    tissue: float
    usable: bool
    below: float  # less saturated than this is not tissue (the settings' tissue_sigmas)


def measure_look(image: np.ndarray, settings) -> Look:
    """The tissue's saturation: median and spread (the MAD's sigma) of the pixels brighter
    than ``settings.value_min`` on every ``look_stride_px``-th pixel; usable at
    ``min_saturation`` and above; ``below`` ``tissue_sigmas`` spreads under the median."""
    k = max(int(settings.look_stride_px), 1)
    sample = image[k // 2::k, k // 2::k]
    hsv = cv2.cvtColor(np.ascontiguousarray(sample), cv2.COLOR_BGR2HSV).reshape(-1, 3)
    bright = hsv[:, 2] >= settings.value_min
    if not bright.any():
        return Look(0.0, False, 0.0)
    sat = hsv[bright, 1].astype(np.float32)
    tissue = float(np.median(sat))
    # (a tissue of one colour has no spread to measure: 5 % of its saturation, at least)
    spread = max(1.4826 * float(np.median(np.abs(sat - tissue))), 0.05 * tissue)
    return Look(tissue, tissue >= settings.min_saturation,
                max(tissue - settings.tissue_sigmas * spread, 0.0))


def segment(image: np.ndarray, look: Look, graded: bool, value_min: float) -> np.ndarray:
    """How instrument-like each pixel is, in [0, 1] (H, W) float32: sharp (1 where less
    saturated than ``look.below``), or ``graded`` (1 - saturation over the tissue's);
    pixels darker than ``value_min`` are tissue, and an unusable look finds nothing."""
    if not look.usable:
        return np.zeros(image.shape[:2], np.float32)
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    if graded:
        v = 1.0 - hsv[..., 1].astype(np.float32) * np.float32(1.0 / look.tissue)
        np.clip(v, 0.0, 1.0, out=v)
    else:
        v = (hsv[..., 1] < look.below).astype(np.float32)
    v[hsv[..., 2] < value_min] = 0.0
    return cv2.GaussianBlur(v, (3, 3), 0.8)


class Segmented:
    """`segment` of an image, computed only around the samples a
    profile asks for: the few profiles of a frame look at a small part of it. Each patch
    reaches 2 px beyond its samples (the bilinear step needs 1, the 3x3 blur 1 more), so
    what is sampled is what the whole image's segmentation gives, bit for bit."""

    MARGIN_PX = 2

    def __init__(self, image: np.ndarray, settings, graded: bool = False,
                 look: Look | None = None) -> None:
        """``settings``: the detector's (`markerless.MarkerlessSettings`)."""
        self.settings = settings
        self.image = image
        self.shape = image.shape[:2]
        self.graded = graded
        self.look = look or measure_look(image, settings)  # the whole frame's

    def colour(self, pts: np.ndarray) -> np.ndarray:
        """The mean BGR (3,) float of the image at the pixels nearest ``pts`` (N, 2)."""
        h, w = self.shape
        ij = np.clip(np.round(pts).astype(int), 0, [w - 1, h - 1])
        return self.image[ij[:, 1], ij[:, 0]].astype(float).mean(axis=0)

    def tissue_colour(self) -> np.ndarray:
        """A BGR (3,) float of the frame's tissue saturation."""
        s = self.look.tissue / 255.0  # a red of the tissue's saturation
        return 160.0 * np.array([1.0 - s, 1.0 - s, 1.0])

    def sample(self, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
        """Bilinear samples at (map_x, map_y) (1, N) float32; 0 outside the image."""
        h, w = self.shape
        m = self.MARGIN_PX
        finite = np.isfinite(map_x) & np.isfinite(map_y)  # a NaN sample gives 0, as remap's
        if not finite.any():
            return np.zeros(map_x.shape[1], np.float32)
        xs, ys = map_x[finite], map_y[finite]
        x0 = max(int(math.floor(float(xs.min()))) - m, 0)
        y0 = max(int(math.floor(float(ys.min()))) - m, 0)
        x1 = min(int(math.ceil(float(xs.max()))) + m, w - 1)
        y1 = min(int(math.ceil(float(ys.max()))) + m, h - 1)
        if x1 < x0 or y1 < y0:  # every sample outside the image
            return np.zeros(map_x.shape[1], np.float32)
        patch = segment(self.image[y0:y1 + 1, x0:x1 + 1], self.look, self.graded,
                        self.settings.value_min)
        # whole pixels off float32 coordinates: exact, so the interpolation is the same
        return cv2.remap(patch, map_x - np.float32(x0), map_y - np.float32(y0),
                         cv2.INTER_LINEAR, borderValue=0.0)[0]


def nearest_crossing(ts: np.ndarray, v: np.ndarray, k: np.ndarray, target: float,
                      within: float, level: float = 0.5) -> float | None:
    """Of the crossings of ``level`` between samples ``k`` and ``k + 1`` (each a change of
    side, so the values differ), the one nearest ``target`` and no further than ``within``;
    the first of equals. None without one."""
    if not k.size:
        return None
    t0, v0, v1 = ts[k], v[k], v[k + 1]
    t = t0 + (level - v0) * (ts[k + 1] - t0) / (v1 - v0)
    d = np.abs(t - target)
    best = int(np.argmin(d))
    return float(t[best]) if d[best] <= within else None
