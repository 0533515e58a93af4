"""A start from one image, without encoders: which blobs are an instrument's bands, and
roughly where its joints are.

Tracking needs a prediction: the detector searches around it, the fit starts from it. With
the encoders the prediction is theirs. Without them (the estimator on images alone, a start
before the drives report, a loss), `Acquirer` makes one from the frame itself:

1. every blob of each band's colour in the whole frame (`MarkerDetector.candidates`),
   those of a plausible size for a band at the depths the joint limits allow, the largest
   ``max_blobs`` of each colour;
2. every triple of one blob per band (A, B, C: the colours settle which is which, and so the
   order along the instrument);
3. per triple, the poses of a table over the joint limits whose projections lie nearest the
   blobs are the starts of a fit of the three points, without a prior;
4. the best fit, its residual at the blob centroids' loose uncertainty before the
   detector's visible-side correction within the chi-square bound of 3 degrees of freedom
   (six image coordinates, three joints), is refined: each blob corrected by the visible-side
   offset the detector predicts at that pose (`MarkerDetector.expected_bands`), fitted again
   at the detector's own uncertainty, twice. A triple whose bands that pose predicts hidden,
   whose blobs are far from the bands' predicted areas, or whose refined residual fails the
   same test is no hypothesis (two instruments carry the same colours: a triple that mixes
   them fits loosely, never this tightly);
5. the hypotheses, best first.

The caller predicts from the best hypothesis and lets the detector and the tracker judge it
as any frame: the hypothesis is a start, never an estimate. The two branches ``(q2, q3)``
and ``(q2 + pi, -q3)`` bend the instrument into the same shape: ring bands look the same
from either, and the tip is the same point, so the acquisition keeps whichever it found.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass

import numpy as np

from .camera import MIN_DEPTH_MM, CameraModel
from .estimate import PointStatus, TrackerSettings
from .model import InstrumentModel
from .track import Tracker

__all__ = ["AcquireSettings", "Acquirer", "Hypothesis"]

# chi-square at 99.9 %, by the fit's degrees of freedom (two points: 1, three: 3)
_CHI2_999 = {1: 10.83, 3: 16.27}
MISSING = -1  # a band without a blob in a hypothesis


@dataclass(frozen=True)
class AcquireSettings:
    grid: tuple[int, int, int] = (7, 24, 9)  # the table's steps in q1, q2, q3
    starts: int = 3  # table poses refined per triple
    max_blobs: int = 4  # per colour, the largest of a plausible size
    # a blob centroid's 1-sigma error before the visible-side correction: the crescent of
    # a band seen from the side lies off the axis by up to about a third of its size
    centroid_sigma_fraction: float = 0.3
    min_centroid_sigma_px: float = 2.0
    area_margin: float = 3.0  # a band's blob may be this many times its largest expected area
    refinements: int = 2
    # the refined fit's centroid sigma: this much, and this share of the visible-side offset
    # (the detector's coarse model of the view)
    refined_sigma_px: float = 1.0
    refined_sigma_fraction: float = 0.15
    # a blob's area over its band's predicted visible area, at most this far from 1 (factor)
    area_ratio: float = 3.0


@dataclass(frozen=True)
class Hypothesis:
    q: np.ndarray  # (3,)
    residual: float  # the fit's chi-square, in units of the centroids' sigma
    # the blob taken for A, B, C (index in its colour's list; `MISSING` for none)
    blobs: tuple[int, int, int]


class Acquirer:
    """Hypotheses of one instrument's pose from the blobs of one frame."""

    def __init__(self, model: InstrumentModel, camera: CameraModel, band_width_mm: float,
                 bands: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
                 settings: AcquireSettings = AcquireSettings()) -> None:
        """``bands``: at joints q, the bands' axis pixels, visible-side offsets and visible
        areas the detector predicts (`MarkerDetector.expected_bands` of this instrument
        alone)."""
        self.model = model
        self.bands = bands
        self.camera = camera
        self.settings = settings
        lo = np.asarray(model.limits.lower, float)
        hi = np.asarray(model.limits.upper, float)
        n1, n2, n3 = settings.grid
        q2 = np.linspace(lo[1], hi[1], n2, endpoint=hi[1] - lo[1] < 2 * math.pi - 1e-6)
        grid = np.array(list(itertools.product(np.linspace(lo[0], hi[0], n1), q2,
                                               np.linspace(lo[2], hi[2], n3))))
        points = np.array([model.points(q) for q in grid])  # (N, 3, 3)
        in_front = np.all(points[:, :, 2] > MIN_DEPTH_MM, axis=1)
        self._grid = grid[in_front]
        pts = points[in_front]
        self._normalised = pts[:, :, :2] / pts[:, :, 2:3]  # (N, 3, 2)
        f = 0.5 * (camera.intrinsics.fx_px + camera.intrinsics.fy_px)
        self._focal = f
        z_near = max(float(pts[:, :, 2].min()), MIN_DEPTH_MM)
        # the largest a band can look: its width times the diameter, at the nearest depth
        self.max_area_px = settings.area_margin * (
            f * f * band_width_mm * model.geometry.diameter_mm / (z_near * z_near))
        self._scratch = Tracker(model, camera, TrackerSettings(max_iterations=30))

    def hypotheses(self, blobs: list[list[tuple[np.ndarray, float]]],
                   colours: Sequence[int],
                   taken: Collection[tuple[int, int]] = frozenset()) -> list[Hypothesis]:
        """Poses that explain one blob per band, best first. ``blobs``: per colour, (centroid
        px, area px); ``colours``: the colour of A, B, C; ``taken``: (colour, blob) pairs
        another instrument has claimed. Only where no triple fits, pairs (one band hidden,
        or merged with another of its colour) are tried: two bands leave one degree of
        freedom to test them by, so they are the weaker start."""
        s = self.settings
        per_band = []
        for c in colours:
            ok = [(b, a) for b, (_, a) in enumerate(blobs[c])
                  if a <= self.max_area_px and (c, b) not in taken]
            ok.sort(key=lambda x: -x[1])
            per_band.append([b for b, _ in ok[:s.max_blobs]])
        found = self._try(blobs, colours, itertools.product(*per_band))
        if not found:
            pairs = itertools.chain.from_iterable(
                itertools.product(*(per_band[m] if m != skip else [MISSING]
                                    for m in range(3))) for skip in range(3))
            found = self._try(blobs, colours, pairs)
        found.sort(key=lambda h: h.residual)
        return found

    def _try(self, blobs, colours, choices) -> list[Hypothesis]:
        s = self.settings
        found = []
        for choice in choices:
            used = [(c, b) for c, b in zip(colours, choice, strict=True) if b != MISSING]
            if len(set(used)) < len(used):
                continue  # one blob for two bands of the same colour
            uv = np.full((3, 2), np.nan)
            sigma = np.full(3, np.nan)
            area = np.full(3, np.nan)
            for m, (c, b) in enumerate(zip(colours, choice, strict=True)):
                if b != MISSING:
                    uv[m], area[m] = blobs[c][b]
                    sigma[m] = max(s.min_centroid_sigma_px,
                                   s.centroid_sigma_fraction * math.sqrt(area[m]))
            best = self._fit(uv, sigma)
            if best is not None:
                best = self._refine(best[0], uv, area)
            if best is not None:
                blob_a, blob_b, blob_c = choice
                found.append(Hypothesis(best[0], best[1], (blob_a, blob_b, blob_c)))
        return found

    def _starts(self, uv: np.ndarray) -> np.ndarray:
        seen = np.all(np.isfinite(uv), axis=1)
        n = []
        for u, v in uv[seen]:
            p = self.camera.undistort_point(float(u), float(v))
            if p is None:
                return np.empty((0, 3))
            n.append(p[:2])
        d = np.sum((self._normalised[:, seen] - np.array(n)[None]) ** 2, axis=(1, 2))
        k = min(self.settings.starts, len(d))
        return self._grid[np.argpartition(d, k - 1)[:k]] if k else np.empty((0, 3))

    def _fit(self, uv: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The best of the fits from the table's nearest poses: (q, chi-square), or None
        when none passes the test."""
        best = None
        for q0 in self._starts(uv):
            fitted = self._fit_from(q0, uv, sigma)
            if fitted is not None and (best is None or fitted[1] < best[1]):
                best = fitted
        return best

    def _fit_from(self, q0, uv: np.ndarray, sigma: np.ndarray):
        t = self._scratch
        t.reset()
        t.seed(q0)
        e = t.update(uv, sigma, None)
        seen = np.all(np.isfinite(uv), axis=1)
        if any((st is PointStatus.USED) != bool(k) for st, k in zip(
                e.point_status, seen, strict=True)) or not math.isfinite(e.residual_px):
            return None
        chi2 = float(np.sum(t.last_whitened_residuals()))
        return (e.q.copy(), chi2) if chi2 <= _CHI2_999[2 * int(seen.sum()) - 3] else None

    def _refine(self, q: np.ndarray, uv: np.ndarray, area: np.ndarray):
        """The fit of the blobs corrected by the visible-side offsets predicted at ``q``,
        at the detector's uncertainty (module's note, step 4): (q, chi-square) or None."""
        s = self.settings
        fitted = None
        for _ in range(s.refinements):
            axis, bias, expected = self.bands(q)
            seen = np.isfinite(area)
            if not np.all(np.isfinite(axis[seen])) or np.any(expected[seen] <= 0):
                return None  # a band this pose hides was seen
            ratio = area[seen] / expected[seen]
            if np.any(ratio > s.area_ratio) or np.any(ratio < 1.0 / s.area_ratio):
                return None
            sigma = np.maximum(s.refined_sigma_px,
                               s.refined_sigma_fraction * np.hypot(bias[:, 0], bias[:, 1]))
            fitted = self._fit_from(q, uv - bias, sigma)
            if fitted is None:
                return None
            q = fitted[0]
        return fitted
