"""Marker-less detection: three feature points per instrument from its silhouette alone.

The instrument is told from tissue by its saturation, which shading and light fall-off
leave nearly unchanged: metal is grey, mucosa is red. No fixed threshold holds across
looks (one renderer's tissue has a saturation of 80, another's 133 of 255): the tissue's is
measured in every frame over the whole image, robustly (median and MAD of a subsample: the
view is mostly tissue, whatever its palette; `Look`). Two segmentations are measured on:

- **sharp**: 1 where a pixel is less saturated than the tissue by three of its spreads, the
  edge at 0.5 of that (blurred) mask;
- **graded**: 1 - saturation over the tissue's. Metal in the shade reflects the tissue's
  light and lies in between (on another renderer's images the bend's shaded side is a
  third as saturated as the tissue, half of it near the edges), where the sharp mask cuts
  it unevenly. Every profile takes its own level there: that of a pixel half its
  instrument (its top tenth) and half its tissue (its bottom tenth), mixed in the image's
  colours as a blurred edge mixes them; nothing is found where the two differ by too
  little.

Each profile across the instrument is taken on the sharp mask, and on the graded one where
the sharp one finds nothing; the tip's end the other way round (it is the darkest, most
tinted part, where the sharp mask's cut lies furthest from the edge: on another renderer's
images, within 2 sigma in y 70 % of the time taken on the sharp mask, 98 % on the
graded). A pixel too dark for its saturation to mean anything counts as tissue; a frame
whose tissue is hardly saturated (grey, black, white) finds nothing. Each profile is
the mean of three parallel lines, 2 px apart. Around the projections predicted from the
tracker, three feature points are then measured on the silhouette, each with the pixel
covariance of what it really pins down:

- at A and at B (middle and end of the bend): the silhouette's two edges along the image
  normal of the predicted centre line; their midpoint locates the centre line *across* the
  instrument only, so the covariance is tight across and loose along it. Where one edge
  merges into the other instrument, the other edge and the predicted radius still give the
  centre line, with a wider sigma;
- at C: the same across the instrument (its search starting where B's centre line was
  found: the distal part runs on from B in the same image direction, and a prediction off
  across at B is further off at C), and *along* it the distal end of the silhouette,
  found by walking the predicted centre line past the tip; its shift from the end the model
  predicts (the end ring's projected extreme, so the cap's perspective cancels) moves C.
  Where C is not found where predicted at all (the prediction off along the instrument by
  more than the tube is long past C) but B was, the distal part is followed from B's
  centre line to the silhouette's end, and C taken on the predicted distal part slid along
  its own axis to that end; not when that walk crosses another instrument's predicted
  silhouette (the end may be where that one hides it).

A profile whose width disagrees with the predicted diameter (the other instrument crossing,
a glint, the image edge) is dropped, and so is a tip end that touches the other
instrument's predicted silhouette. The points feed the same tracker through its
``pixel_cov`` input. This follows the reference's marker-less idea (three feature points,
the same model-based update) with points defined by the model itself; the reference does
not spell out its extraction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from .camera import CameraModel
from .model import InstrumentModel
from .segment import Look, Segmented, measure_look, nearest_crossing, segment

__all__ = ["MarkerlessDetection", "MarkerlessDetector", "MarkerlessSettings"]


@dataclass(frozen=True)
class MarkerlessSettings:
    # darker than this (the brightest channel, 0-255), a pixel's saturation is noise:
    # tissue
    value_min: int = 20
    look_stride_px: int = 12  # the tissue is measured on every this-many-th pixel
    # a tissue less saturated than this (a grey, black or white frame) tells nothing
    # apart: nothing is found
    min_saturation: float = 40.0
    # the sharp segmentation: less saturated than the tissue's median by this many of its
    # spreads (the MAD's sigma)
    tissue_sigmas: float = 3.0
    # a graded profile's instrument must lie this far above its tissue (of the tissue-to-grey
    # distance) for its edges to be sought
    min_contrast: float = 0.25
    strip_px: float = 2.0  # the profile's parallel lines, this far apart
    search_px: float = 12.0  # beyond the predicted edges, each way
    # where that finds no edge, a second look this far: kept only with both edges at the
    # predicted width (a lone edge so far off may be the other instrument's). Over `bench
    # images` seeds 0-5 this took seed 0's ideal scene from 97.7 to 99.4 % valid, and every
    # sequence but seed 4's realistic one to 98.3-100 %, with the same errors and
    # covariances; taking a lone edge there too gave seed 3's ideal scene a NEES of 31.
    wide_search_px: float = 24.0
    width_tolerance: float = 0.35  # relative to the predicted diameter in pixels
    sigma_across_px: float = 0.7
    sigma_along_px: float = 80.0  # "not measured" along the instrument at A and B
    sigma_tip_px: float = 1.5
    step_px: float = 0.5
    # a tip end this close to another instrument's predicted silhouette is not taken as the
    # tip's end (that instrument may hide it, or the silhouettes run on into each other)
    end_margin_px: float = 2.0
    # C not found where predicted, B found: the walk from B looks for the silhouette's end
    # up to this far past the predicted end. Over `bench images` seeds 0-5 it changes only
    # seed 4's realistic scene, where the right instrument's fit ran 2-5 mm off along the
    # tube after its tip had been behind the other instrument: 87.9 -> 100 % valid, worst
    # axis 0.337 -> 0.422 mm (the frames it recovers are the hard ones), NEES 8.1 -> 12.4
    tip_walk_px: float = 48.0


@dataclass(frozen=True, eq=False)
class MarkerlessDetection:
    """``pixels`` (3, 2) NaN where not measured; ``pixel_cov`` (3, 2, 2) px^2;
    ``tip_end``: whether C was measured along the instrument too (by the tip's end);
    ``behind``: per point, whether it is predicted behind another instrument (measured all
    the same: the prediction may be off, and the point in view)."""

    pixels: np.ndarray
    pixel_cov: np.ndarray
    tip_end: bool = False
    behind: tuple[bool, bool, bool] = (False, False, False)


class MarkerlessDetector:
    """Silhouette feature points of several instruments in one image."""

    def __init__(self, camera: CameraModel, models: list[InstrumentModel],
                 settings: MarkerlessSettings = MarkerlessSettings()) -> None:
        self.camera = camera
        self.models = models
        self.settings = settings

    def look(self, image: np.ndarray) -> Look:
        """The frame's tissue saturation (`segment.measure_look`)."""
        return measure_look(image, self.settings)

    def segment(self, image: np.ndarray, look: Look | None = None,
                graded: bool = False) -> np.ndarray:
        """How instrument-like each pixel is (`segment.segment`); ``look``: the whole
        frame's, by default this image's own."""
        return segment(image, look or self.look(image), graded, self.settings.value_min)

    def detect(self, image: np.ndarray, q_predicted: list[np.ndarray]) -> list[MarkerlessDetection]:
        masks = self.masks(image)
        return [self.detect_one(masks, i, q_predicted) for i in range(len(self.models))]

    def masks(self, image: np.ndarray, look: Look | None = None) -> tuple[Segmented, Segmented]:
        """The sharp and the graded segmentations, where profiles look (module's note)."""
        sharp = Segmented(image, self.settings, graded=False, look=look)
        return sharp, Segmented(image, self.settings, graded=True, look=sharp.look)

    def detect_one(self, masks: tuple[Segmented, Segmented], i: int,
                   q_predicted: list[np.ndarray]) -> MarkerlessDetection:
        """Instrument ``i``'s points about ``q_predicted[i]``, the others at theirs."""
        blocked = [self._footprint(m, q) for j, (m, q) in enumerate(zip(
            self.models, q_predicted, strict=True)) if j != i]
        return self._instrument(masks, self.models[i], q_predicted[i], blocked)

    # -- geometry of the prediction -------------------------------------------------------
    def _footprint(self, model: InstrumentModel, q: np.ndarray):
        """The predicted centre line in pixels, its half-width and its distance from the
        camera (mm): where this instrument may hide or meet another's points."""
        s = np.linspace(0.0, model.total_length_mm(q), 40)
        P = model.centreline(q, s)[0]
        uv, ok = self.camera.project(P)
        half = self._radius_px(P, 0.5 * model.geometry.diameter_mm)
        return uv[ok], half[ok], np.linalg.norm(P[ok], axis=1)

    def _radius_px(self, P: np.ndarray, radius_mm: float) -> np.ndarray:
        _, J, ok = self.camera.project_jacobian(P)
        with np.errstate(invalid="ignore"):  # NaN where a point does not project
            scale = np.sqrt(np.abs(np.linalg.det(J[:, :, :2])))
        return np.where(ok, scale * radius_mm, np.nan)

    def _directions(self, model: InstrumentModel, q: np.ndarray, P: np.ndarray,
                    tangents: np.ndarray):
        uv, ok = self.camera.project(P)
        ahead, ok2 = self.camera.project(P + 0.5 * tangents)
        t = ahead - uv
        norm = np.linalg.norm(t, axis=1, keepdims=True)
        t = np.where(norm > 1e-6, t / np.maximum(norm, 1e-9), np.nan)
        n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        return uv, t, n, ok & ok2

    # -- measurements ---------------------------------------------------------------------
    def _instrument(self, masks, model: InstrumentModel, q, blocked) -> MarkerlessDetection:
        """``masks``: the segmentations to measure on, each point on the first that finds
        it (one mask, or a tuple of them)."""
        st = self.settings
        masks = masks if isinstance(masks, tuple) else (masks,)
        g = model.geometry
        P = model.points(q)
        frames = model.frames(q)
        tangents = np.stack([frames["T_cam_c3"][:3, 2], frames["T_cam_c4"][:3, 2],
                             frames["T_cam_c4"][:3, 2]])
        uv, t, n, ok = self._directions(model, q, P, tangents)
        half = self._radius_px(P, 0.5 * g.diameter_mm)
        pixels = np.full((3, 2), np.nan)
        cov = np.full((3, 2, 2), np.nan)
        lead = 0.0  # how far across B's centre line lay from its prediction
        level = None  # B's profile level: the tip's walks along the instrument use it
        tip_end = False
        behind = [False, False, False]
        for m in range(3):
            if not ok[m] or not np.isfinite(half[m]):
                continue
            behind[m] = _over(uv[m], blocked, 0.0, float(np.linalg.norm(P[m])))
            # C lies on the distal part beside B, with the same direction in the image: its
            # search starts where B's centre line was found
            origin = uv[m] + lead * n[m] if m == 2 else uv[m]
            found, mask = None, masks[0]
            for mask in masks:
                found = self._centre_offset(mask, origin, n[m], half[m], st.search_px)
                if found is None:  # a second, wider look: both edges, or nothing
                    found = self._centre_offset(mask, origin, n[m], half[m],
                                                st.wide_search_px, lone_edge=False)
                if found is not None:
                    break
            if found is None:
                if m == 2 and np.isfinite(pixels[1, 0]) and not behind[2]:
                    # C is not where it was predicted, but B was found: its distal part
                    # runs on from B, so walk from B to the silhouette's end
                    for mask in masks:
                        walked = self._tip_from_b(mask, model, q, P[2], tangents[2],
                                                  pixels[1], t[1], n[1], half[2], blocked,
                                                  level)
                        if walked is not None:
                            pixels[2], cov[2] = walked
                            tip_end = True
                            break
                continue
            across, across_sigma = found.offset, found.sigma
            if m == 1:
                lead, level = across, found.level
            point = origin + across * n[m]
            along_sigma = st.sigma_along_px
            if m == 2:
                for end_mask in masks[::-1]:  # the end where the graded mask sees it
                    shift = self._tip_shift(end_mask, model, q, t[m], half[m], found.level,
                                            blocked)
                    if shift is not None:
                        break
                if shift is not None:
                    point = point + shift * t[m]
                    along_sigma = st.sigma_tip_px
                    tip_end = True
            pixels[m] = point
            cov[m] = across_sigma ** 2 * np.outer(n[m], n[m]) + along_sigma ** 2 * \
                np.outer(t[m], t[m])
        return MarkerlessDetection(pixels, cov, tip_end, (behind[0], behind[1], behind[2]))

    def _profile(self, mask, origin, direction, t_values) -> np.ndarray:
        """The segmentation along ``origin + t * direction``, the mean of three parallel
        lines ``strip_px`` apart; NaN where a sample is not within the image (no crossing
        is found there: the image's border is never taken for the silhouette's)."""
        side = np.array([-direction[1], direction[0]]) * self.settings.strip_px
        line = origin[None, :] + t_values[:, None] * direction[None, :]
        pts = np.concatenate([line - side, line, line + side])
        map_x = pts[:, 0].astype(np.float32).reshape(1, -1)
        map_y = pts[:, 1].astype(np.float32).reshape(1, -1)
        if isinstance(mask, Segmented):
            v = mask.sample(map_x, map_y)
        else:
            v = cv2.remap(mask, map_x, map_y, cv2.INTER_LINEAR, borderValue=0.0)[0]
        h, w = mask.shape
        within = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & \
            (pts[:, 1] <= h - 1)
        n = len(t_values)
        within = within[:n] & within[n:2 * n] & within[2 * n:]
        v = (v[:n] + v[n:2 * n] + v[2 * n:]) / 3.0
        return np.where(within, v, np.nan)

    def _level(self, mask, v: np.ndarray, pts: np.ndarray, ts: np.ndarray,
               half_px: float) -> float | None:
        """The profile's own level at the points ``pts`` (N, 2) it sampled: the value of a
        pixel half its instrument (its samples of the top tenth) and half its tissue (the
        bottom tenth; the frame's tissue where none of it lies beyond the predicted
        silhouette within the image), mixed in the image's colours as a blurred edge mixes
        them, so that the crossing lies where the edge does however the two differ in
        brightness; None when they differ by less than ``min_contrast``. A binary mask's
        level is 0.5, wherever its edge."""
        if not isinstance(mask, Segmented) or not mask.graded:
            return 0.5
        finite = np.isfinite(v)
        if not finite.any():
            return None
        high = float(np.percentile(v[finite], 90))
        beyond = finite & (np.abs(ts) >= 1.3 * half_px)
        if beyond.any():
            low = float(np.percentile(v[finite], 10))
            low_at = finite & (v <= low)
        else:
            low_at, low = None, 0.0
        if not high - low >= self.settings.min_contrast:
            return None
        inside = mask.colour(pts[finite & (v >= high)])
        outside = mask.colour(pts[low_at]) if low_at is not None else mask.tissue_colour()
        mixed = np.round(0.5 * (inside + outside)).astype(np.uint8).reshape(1, 1, 3)
        return float(segment(mixed, mask.look, True, self.settings.value_min)[0, 0])

    def _centre_offset(self, mask, origin, normal, half_px, search_px: float,
                       lone_edge: bool = True) -> _Centre | None:
        """The offset of the centre line along the normal from ``origin``, its sigma in px,
        and the profile's level (`_level`); None where nothing is found.

        Each silhouette edge is sought near where the prediction puts it (+/- ``search_px``);
        with both, the centre is their midpoint, if the width fits the predicted diameter;
        with one (the other merged into the other instrument or a glint, or outside the
        image), and ``lone_edge``, the centre is that edge moved inward by the predicted
        radius, with a wider sigma.
        """
        st = self.settings
        reach = half_px + search_px
        ts = np.arange(-reach, reach + st.step_px, st.step_px)
        v = self._profile(mask, origin, normal, ts)  # an edge outside the image is not found
        level = self._level(mask, v, origin + ts[:, None] * normal, ts, half_px)
        if level is None:
            return None
        a, b = v[:-1], v[1:]
        edges = []
        for side in (-1.0, 1.0):
            # inside to outside, walking outward: toward -t on the low side, +t on the high
            inward = (b > level) & (a <= level) if side < 0 else (a > level) & (b <= level)
            edges.append(nearest_crossing(ts, v, np.flatnonzero(inward), side * half_px,
                                           search_px, level))
        lo, hi = edges
        if lo is not None and hi is not None:
            width = hi - lo
            if abs(width - 2 * half_px) <= st.width_tolerance * 2 * half_px:
                return _Centre(0.5 * (lo + hi), st.sigma_across_px, level)
            return None
        if not lone_edge:
            return None
        one_sided = 2.5 * st.sigma_across_px + 0.1 * half_px  # the radius is a prediction
        if lo is not None:
            return _Centre(lo + half_px, one_sided, level)
        if hi is not None:
            return _Centre(hi - half_px, one_sided, level)
        return None

    def _tip_from_b(self, mask, model: InstrumentModel, q, P_c, axis, b_px, t_img, n_img,
                    half_px, blocked, level: float | None):
        """C from B's measured centre: walk ``t_img`` (B's image direction, the distal
        part's) from B to where the silhouette ends, slide the predicted distal part along
        its own axis until its end ring's extreme lies there, take C on it, and find the
        centre line across at C. (pixel, covariance), or None when the walk finds no end,
        passes over another instrument's predicted silhouette, the end would put C behind
        B, or no centre line is found at C. ``P_c``: C predicted (camera frame, mm);
        ``axis``: the distal part's direction there (a straight part); ``level``: B's
        profile's (`_level`), the silhouette's edge along the walk."""
        st = self.settings
        g = model.geometry
        P_end, R_end = model.centreline(q, np.array([model.total_length_mm(q)]))
        # the slides: from C back on B, to as far past the end as the walk looks (mm)
        mm_per_px = g.diameter_mm / max(2.0 * half_px, 1e-6)
        slides = np.linspace(-(g.tip_offset_mm - g.b_offset_mm), st.tip_walk_px * mm_per_px,
                             49)
        ring = _end_ring(model, R_end[0])
        pts = P_end[0] + slides[:, None, None] * axis + ring[None, :, :]  # (slides, 24, 3)
        ring_uv, ok = self.camera.project(pts.reshape(-1, 3))
        if not ok.all():
            return None
        extreme = np.max((ring_uv.reshape(len(slides), -1, 2) - b_px) @ t_img, axis=1)
        if not np.all(np.diff(extreme) > 0):  # the end must move along the walk
            return None
        if level is None:
            return None
        ts = np.arange(0.0, extreme[-1] + st.step_px, st.step_px)
        v = self._profile(mask, b_px, t_img, ts)
        off = np.flatnonzero(~(v > level))  # NaN (outside the image) is not inside either
        if not off.size or off[0] == 0 or not np.isfinite(v[off[0]]):
            return None
        k = int(off[0])  # the first sample off the silhouette: its end, seen from B
        t_end = ts[k - 1] + (level - v[k - 1]) * (ts[k] - ts[k - 1]) / (v[k] - v[k - 1])
        if not extreme[0] < t_end < extreme[-1]:  # C behind B, or past the walk
            return None
        path = b_px[None, :] + ts[:k + 1, None] * t_img[None, :]
        if _over(path[::4], blocked, st.end_margin_px):
            return None
        slide = float(np.interp(t_end, extreme, slides))
        origin, ok = self.camera.project((P_c + slide * axis)[None, :])
        if not ok[0]:
            return None
        found = self._centre_offset(mask, origin[0], n_img, half_px, st.search_px)
        if found is None:
            return None
        point = origin[0] + found.offset * n_img
        cov = found.sigma ** 2 * np.outer(n_img, n_img) + st.sigma_tip_px ** 2 * \
            np.outer(t_img, t_img)
        return point, cov

    def _tip_shift(self, mask, model: InstrumentModel, q, t_img, half_px, level: float,
                   blocked=()) -> float | None:
        """How far along ``t_img`` the silhouette's distal end lies from the predicted one;
        None when it is not seen, or when it or the tube's last diameter before it touches
        another instrument's predicted silhouette (that one may hide it, or run on from it:
        a coverer's real edge lies a few pixels off its prediction)."""
        st = self.settings
        end = model.total_length_mm(q)
        P_end, R_end = model.centreline(q, np.array([end]))
        uv_end, ok = self.camera.project(P_end)
        if not ok[0]:
            return None
        ring_uv, rok = self.camera.project(P_end[0] + _end_ring(model, R_end[0]))
        if not rok.all():
            return None
        predicted = float(np.max((ring_uv - uv_end[0]) @ t_img))  # the end ring's extreme
        reach = st.search_px + half_px
        ts = np.arange(predicted - reach, predicted + reach + st.step_px, st.step_px)
        v = self._profile(mask, uv_end[0], t_img, ts)
        # the end's own level: the tissue past the tip is not the tissue beside it (C's)
        level = self._level(mask, v, uv_end[0] + ts[:, None] * t_img, ts - predicted,
                            half_px) or level
        inside, outside = v > level, v <= level  # both False outside the image
        # the inside-to-outside transition nearest the predicted end, with tube behind it
        # (a silhouette that runs out of the image has no end in it)
        run = int(math.ceil(3.0 / st.step_px))
        behind = np.concatenate([[0], np.cumsum(inside)])  # inside samples before each
        k = np.arange(run, len(ts))
        ends = k[outside[run:] & (behind[k] - behind[k - run] == run)]
        best = nearest_crossing(ts, v, ends - 1, predicted, math.inf, level)
        if best is None:
            return None
        end = uv_end[0] + best * t_img  # the diameter's samples only where one may be near
        if _over(end, blocked, st.end_margin_px + 2.0 * half_px) and _over(end - np.outer(
                np.arange(0.0, 2.0 * half_px + st.step_px, 2.0), t_img), blocked, st.end_margin_px):
            return None
        return best - predicted


class _Centre(NamedTuple):
    offset: float  # px along the normal
    sigma: float  # px
    level: float  # the profile's (`MarkerlessDetector._level`)


def _end_ring(model: InstrumentModel, R_end: np.ndarray) -> np.ndarray:
    """Points (24, 3) of the tube's end ring about its centre, in the frame ``R_end``
    (columns 0 and 1 across the tube)."""
    phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    return 0.5 * model.geometry.diameter_mm * (np.cos(phi)[:, None] * R_end[:, 0]
                                               + np.sin(phi)[:, None] * R_end[:, 1])


def _over(point: np.ndarray, blocked, margin_px: float, beyond_mm: float = math.inf) -> bool:
    """Whether ``point`` (2,), or one of several (n, 2), lies within ``margin_px`` of a
    ``blocked`` silhouette (centre line px, half-widths, mm off) nearer than ``beyond_mm``."""
    pts = np.reshape(point, (-1, 1, 2))
    for line, half, distance in blocked:
        if len(line) and np.any((np.hypot(*(line[None] - pts).transpose(2, 0, 1)) - half
                                 < margin_px) & (distance < beyond_mm)):
            return True
    return False
