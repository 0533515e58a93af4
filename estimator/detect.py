"""Marker-based detection: A, B, C of every instrument in an endoscope image, in pixels.

Per instrument, around the projections predicted from the tracker (or, after a loss, over
the whole frame):

1. colour segmentation in HSV with each marker's range (`MarkerSet`), once per window;
2. connected components, kept when their area and fill ratio fit a band of the instrument's
   diameter and the marker's width at the predicted depth;
3. association: the blob of the marker's colour nearest the predicted projection within the
   gate. Both instruments carry the same colours, so where they cross two bands can touch and
   form one blob, or one band hides part of the other: a blob claimed by two instruments is
   ambiguous and goes to neither (splitting it was tried: the hidden half biases both), and
   the tracker goes on with the other points and the encoder prior. A band of the other
   instrument that is predicted mostly hidden is not searched for, so it contests nothing:
   the pixels the predicted view gives to it are taken out of the blob instead;
4. sub-pixel centroid, then the visible-side bias removed. The camera sees only the part of a
   band that faces it, and where the tube bends away from the camera its nearer part hides
   the near side of the band behind it: the blob is a crescent whose centroid lies well off
   the axis point. So the detector synthesises the view of its own model at the predicted
   pose (the tube's camera-facing facets of every instrument, drawn far to near into one
   coarse label image, so the other instrument's tube covers a band as it does), takes
   the expected centroid of each band's visible facets, and subtracts its offset from the
   axis projection; a band predicted hidden is not searched for. A band largely under
   another instrument is cut by that instrument's predicted edge: it is dropped when that
   instrument's own bands lie off their predictions, since its edge is then off too. The
   result estimates the projection of the axis point the model uses.

The pixel noise reported with each point grows when the blob is smaller than the band would
be (partly occluded, at the image edge), when it is larger than the band's predicted visible
part (something else of its colour joined it) and with the size of the visible-side
correction.
Nothing is an exception: a marker not found is NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraModel
from .markers import MarkerSet
from .model import InstrumentModel
from .tube import (
    TubeFacets,
    arc_samples,
    quad_areas,
    ring_basis,
    tube_facets,
    visible_labels,
)

__all__ = ["DetectorSettings", "MarkerDetection", "MarkerDetector"]


@dataclass(frozen=True)
class DetectorSettings:
    window_px: int = 48  # half-size of the search window around a prediction
    gate_px: float = 30.0  # largest distance of a blob from its prediction
    reacquire_gate_px: float = 120.0  # after a loss, over the whole frame
    lost_after_frames: int = 3  # frames without any marker before the full-frame search
    min_fill: float = 0.12  # blob area over its bounding box (a diagonal band fills ~0.2)
    synthesis_scale: float = 0.5  # resolution of the predicted view, relative to the image
    # the predicted view's tube: facets around each ring, and rings this far apart along
    # the bending section and beyond (the straight shaft is drawn coarser)
    ring_facets: int = 12
    ring_spacing_mm: float = 0.8
    sigma_px: float = 0.5
    # a band predicted more than ``max_covered_by_other`` under another instrument is cut
    # by that instrument's edge as predicted from its pose; it is dropped when that
    # instrument's own bands miss their predictions by more than ``cut_band_miss_px`` in
    # the frame (its edge is then off too, and so the band's centroid and its correction).
    # Over `bench images` seeds 0-3 this took the realistic scene's worst axis from 0.57 mm
    # (seed 1 depth) to 0.50 mm. Always dropping such bands did as well there but hurt the
    # closed loop, where predictions are close (right instrument's estimation 0.15 -> 0.21
    # mm); weighting them down hurt everywhere. At 2 px the rule also dropped bands beside
    # a coverer that missed by 3-5 px, leaving the tip to one band: seed 2's ideal scene
    # fell to 97.0 % valid. At 5 px, seeds 0-5 keep >= 98.0 % valid in both scenes, and the
    # realistic scene's worst axis stays within 0.50 mm (0.402, 0.443, 0.390, 0.495, 0.419,
    # 0.322 mm).
    max_covered_by_other: float = 0.4
    cut_band_miss_px: float = 5.0
    # the visible-side correction comes from a coarse model of the view: this fraction of
    # its size is taken as its 1-sigma error (measured on rendered views: 0.9 px RMS for
    # 10-15 px corrections, 2.2 px beyond 25 px)
    bias_uncertainty: float = 0.06
    # a blob up to this much larger than the band's predicted visible area is the band
    # (the prediction is coarse); beyond, the excess is taken as not the band (`_excess`).
    # Predicted at the true joints (`bench images` ideal scenes, seeds 1 and 3), bands found
    # within 2 px of the expected centroid are 1.19-1.27 times the predicted area at the
    # 95th percentile, 1.28-1.38 at the 99th; three in four of those more than 4 px off are
    # above 1.42. Over seeds 0-5 this took the worst axis of the ideal scene from 0.437 to
    # 0.260 mm and of the realistic one from 0.495 to 0.463 mm; at 1.15 the ideal one fell
    # further (0.238) but the realistic seed 1 rose to 0.593 mm (its blur grows the blobs).
    area_tolerance: float = 1.3


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """One instrument: ``pixels`` (3, 2) NaN where not found, ``sigma_px`` (3,), blob
    ``area_px`` (3,), and whether the whole frame was searched."""

    pixels: np.ndarray
    sigma_px: np.ndarray
    area_px: np.ndarray
    full_frame: bool


class MarkerDetector:
    """Detects the ring markers of several instruments in one image."""

    def __init__(self, camera: CameraModel, models: list[InstrumentModel],
                 markers: list[MarkerSet], settings: DetectorSettings = DetectorSettings()) -> None:
        """``markers``: each instrument's bands, in the order of ``models``."""
        self.camera = camera
        self.models = models
        self.markers = markers
        self.settings = settings
        self._missing = [settings.lost_after_frames] * len(models)  # start by searching all
        # each colour is segmented once per frame, whichever instruments carry it
        colours: list = []
        for ms in markers:
            for spec in ms.markers:
                if spec not in colours:
                    colours.append(spec)
        self._colour_of = [[colours.index(spec) for spec in ms.markers] for ms in markers]
        # per instrument and colour, the predicted view's codes of the other instruments'
        # bands of that colour (`_without_others`)
        self._foreign = [[[4 * j + n + 2 for j, cs in enumerate(self._colour_of) if j != i
                           for n, cj in enumerate(cs) if cj == c]
                          for c in range(len(colours))] for i in range(len(markers))]
        self._min_area = min(ms.min_area_px for ms in markers)
        self._basis = ring_basis(settings.ring_facets)
        self._label = np.zeros((int(np.ceil(camera.height_px * settings.synthesis_scale)),
                                int(np.ceil(camera.width_px * settings.synthesis_scale))),
                               np.uint8)
        self._ranges = []
        for m in colours:
            lo, hi = np.array(m.hsv_low, np.uint8), np.array(m.hsv_high, np.uint8)
            if m.hsv_low[0] <= m.hsv_high[0]:
                self._ranges.append([(lo, hi)])
            else:  # hue wraps through red
                self._ranges.append([(lo, np.array([179, hi[1], hi[2]], np.uint8)),
                                     (np.array([0, lo[1], lo[2]], np.uint8), hi)])

    def detect(self, image: np.ndarray, q_predicted: list[np.ndarray]) -> list[MarkerDetection]:
        """Markers of each instrument, given each one's predicted joints (3,)."""
        h, w = image.shape[:2]
        predictions, partial, covering, sizes = [], [], [], []
        for pred in self._predict(q_predicted):
            predictions.append(pred[:3])
            # the less of a band is in view, the less its centroid can be trusted: the
            # occlusion is predicted from a coarse model, never exactly
            visible_fraction, band_size = pred[3:5]
            sizes.append(band_size)
            partial.append(0.5 * (1.0 - visible_fraction) * band_size)
            covering.append(pred[5])
        full = [self._missing[i] >= self.settings.lost_after_frames
                for i in range(len(self.models))]
        windows = [self._window(p[0], w, h, f) for p, f in zip(predictions, full, strict=True)]
        blobs = self._blobs(image, windows)
        claims = self._associate(predictions, blobs, full)
        self._without_others(claims)
        self._drop_cut_bands(predictions, claims, covering)
        out = []
        for i, (_, bias, expected) in enumerate(predictions):
            pixels = np.full((3, 2), np.nan)
            sigma = np.full(3, np.nan)
            area = np.zeros(3)
            for m in range(3):
                hit = claims.get((i, m))
                if hit is None:
                    continue
                centroid, a = hit
                pixels[m] = centroid - bias[m]
                area[m] = a
                ratio = expected[m] / a if a > 0 else np.inf
                base = self.settings.sigma_px * float(np.clip(math.sqrt(max(ratio, 1.0)),
                                                              1.0, 5.0))
                size = float(sizes[i][m])
                sigma[m] = math.hypot(base, float(partial[i][m]),
                                      self.settings.bias_uncertainty * math.hypot(*bias[m]),
                                      self._excess(a, expected[m], size),
                                      self._deficit(a, expected[m], size))
            found = np.isfinite(pixels[:, 0]).any()
            self._missing[i] = 0 if found else self._missing[i] + 1
            out.append(MarkerDetection(pixels, sigma, area, full[i]))
        return out

    def candidates(self, image: np.ndarray) -> list[list[tuple[np.ndarray, float]]]:
        """Every blob of each marker colour in the whole frame, as (centroid px, area px),
        per colour in the order of `colour_of`'s indices: what a start without a prediction
        chooses from (`acquire.Acquirer`)."""
        h, w = image.shape[:2]
        return self._blobs(image, [(0, 0, w, h)])

    def expected_bands(self, q: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]]:
        """Per instrument at joints ``q``: its bands' axis pixels (3, 2) (NaN where predicted
        hidden), the offset of each band's visible centroid from them (3, 2) and each band's
        visible area (3,) px, as `detect` predicts them."""
        return [p[:3] for p in self._predict(q)]

    @property
    def colour_of(self) -> list[list[int]]:
        """Per instrument, the colour index of its bands A, B, C."""
        return self._colour_of

    def _excess(self, area: float, expected: float, band_size: float) -> float:
        """The centroid's error when the blob is larger than the band's predicted visible
        part: something else of its colour joined it (another instrument's band of the same
        colour where they cross, a part of it the prediction hid). A share ``f`` of the blob
        that is not the band moves the centroid by up to ``f`` times the band's size."""
        limit = self.settings.area_tolerance * expected
        if area <= limit or area <= 0:
            return 0.0
        return (area - limit) / area * band_size

    def _deficit(self, area: float, expected: float, band_size: float) -> float:
        """The centroid's error when the blob is smaller than the band's predicted visible
        part: something the prediction does not know of covers the rest (an instrument not
        in the config, tissue, the image's edge where the pose is off). As for a band the
        prediction itself sees partly hidden, a share ``f`` of it missing moves the
        centroid by up to half ``f`` times the band's size."""
        limit = expected / self.settings.area_tolerance
        if area >= limit or limit <= 0:
            return 0.0
        return 0.5 * (limit - area) / limit * band_size

    def _drop_cut_bands(self, predictions, claims: dict, covering) -> None:
        """Drop the bands largely under another instrument whose own bands lie off their
        predictions in this frame (their largest miss above ``cut_band_miss_px``, or none
        of them found): the edge that cuts such a band is where that instrument was
        predicted, not where it is, and so would be the band's centroid and its correction.
        Where the instrument covering it is where it was predicted, the cut band is kept."""
        miss = []
        for j, (uv_axis, bias, _) in enumerate(predictions):
            worst = math.nan
            for m in range(3):
                hit = claims.get((j, m))
                if hit is not None and not covering[j][m]:
                    d = float(np.hypot(*(hit[0] - uv_axis[m] - bias[m])))
                    worst = d if math.isnan(worst) else max(worst, d)
            miss.append(worst)
        limit = self.settings.cut_band_miss_px
        for i in range(len(predictions)):
            for m in range(3):
                if covering[i][m] and (i, m) in claims and not all(
                        miss[j] <= limit for j in covering[i][m]):
                    del claims[(i, m)]

    # -- steps ---------------------------------------------------------------------------
    def _predict(self, q_predicted: list[np.ndarray]) -> list[tuple]:
        """Per instrument: predicted axis pixels (3, 2) (NaN for a band predicted hidden),
        the offset of each band's expected visible centroid from them (3, 2) px, the
        expected visible area of each band in pixels (3,), its visible fraction (3,), its
        size (square root of its whole area, px) (3,), and the instruments that cover more
        than ``max_covered_by_other`` of it (3 lists). All instruments are drawn into one
        view, so a band that the other instrument's tube covers is seen as covered."""
        parts = []
        for i, (model, q, markers) in enumerate(zip(self.models, q_predicted, self.markers,
                                                    strict=True)):
            g = model.geometry
            L = g.bending_length_mm
            q1 = float(q[0])
            centres = q1 + np.array([0.5 * L, L + g.b_offset_mm, L + g.tip_offset_mm])
            arc, material = arc_samples(q1, L, g.distal_length_mm, centres, markers.width_mm,
                                        self.settings.ring_spacing_mm)
            Pc, Rc = model.centreline(q, arc)
            f = tube_facets(self.camera, Pc, Rc, 0.5 * g.diameter_mm, self._basis)
            parts.append((f, material[f.segment] + 1 + 4 * i))
        facets = TubeFacets(*(np.concatenate([getattr(f, k) for f, _ in parts])
                              for k in ("corners", "centre", "normal", "dist", "ndv",
                                        "segment")))
        codes = np.concatenate([c for _, c in parts])
        scale = self.settings.synthesis_scale
        label = visible_labels(facets, codes, (self.camera.height_px, self.camera.width_px),
                               scale, self._label)
        h, w = label.shape
        out = []
        for i, (model, q) in enumerate(zip(self.models, q_predicted, strict=True)):
            f, code = parts[i]
            uv, ok = self.camera.project(model.points(q))
            on_band = code != 4 * i + 1  # only the bands' facets are looked at from here
            code = code[on_band]
            centre_uv, cok = self.camera.project(f.centre[on_band])
            areas = quad_areas(f.corners[on_band])
            px = np.clip(np.round(np.nan_to_num(centre_uv) * scale).astype(int), 0,
                         [w - 1, h - 1])
            at = label[px[:, 1], px[:, 0]].astype(np.int32)
            seen = cok & (at == code)
            # covered by another instrument's tube (codes 1 + 4 j ... 4 + 4 j)
            by_other = cok & (at > 0) & ((at - 1) // 4 != i)
            bias = np.zeros((3, 2))
            expected = np.zeros(3)
            visible_fraction = np.zeros(3)
            band_size = np.zeros(3)
            covering: list[list[int]] = [[], [], []]
            uv = uv.copy()
            for m in range(3):
                band = code == 4 * i + m + 2
                visible = band & seen
                total = areas[band].sum()
                a = areas[visible].sum()
                if not ok[m] or total <= 0 or a < 0.25 * total:
                    uv[m] = np.nan  # predicted hidden: not searched for
                    continue
                under = band & by_other
                if areas[under].sum() > self.settings.max_covered_by_other * total:
                    covering[m] = sorted({int(c - 1) // 4 for c in np.unique(at[under])})
                centroid = (centre_uv[visible] * areas[visible, None]).sum(axis=0) / a
                bias[m] = centroid - uv[m]
                expected[m] = a
                visible_fraction[m] = a / total
                band_size[m] = float(np.sqrt(total))
            out.append((uv, bias, expected, visible_fraction, band_size, covering))
        return out

    def _window(self, uv: np.ndarray, w: int, h: int, full: bool):
        """Around the bands predicted in view (a band predicted hidden is not searched
        for); the whole frame after a loss, or when none is predicted in view."""
        seen = np.all(np.isfinite(uv), axis=1)
        if full or not seen.any():
            return 0, 0, w, h
        k = self.settings.window_px
        x0, y0 = np.floor(uv[seen].min(axis=0)).astype(int) - k
        x1, y1 = np.ceil(uv[seen].max(axis=0)).astype(int) + k
        return max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)

    def _blobs(self, image: np.ndarray, windows) -> list[list[tuple[np.ndarray, float]]]:
        """Blobs of each marker colour (centroid in frame pixels, area), over the union of
        the windows (each pixel segmented once)."""
        x0 = min(wi[0] for wi in windows)
        y0 = min(wi[1] for wi in windows)
        x1 = max(wi[2] for wi in windows)
        y1 = max(wi[3] for wi in windows)
        found: list[list[tuple[np.ndarray, float]]] = [[] for _ in self._ranges]
        # per colour: its components' label image and origin, and each kept blob's
        # component and bounding box (`_without_others` reads them)
        self._components: list = [None] * len(self._ranges)
        if x1 <= x0 or y1 <= y0:
            return found
        hsv = cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV)
        # 16-bit labels halve the labelling's time; 8-connected components of an h x w image
        # are at most ceil(h / 2) ceil(w / 2) (one pixel in every 2 x 2 block), so the
        # labels (and the background's) fit in 16 bits below that
        h_win, w_win = hsv.shape[:2]
        labels = cv2.CV_16U if ((h_win + 1) // 2) * ((w_win + 1) // 2) < 65535 else cv2.CV_32S
        for m, ranges in enumerate(self._ranges):
            mask: np.ndarray = cv2.inRange(hsv, *ranges[0])
            for lo, hi in ranges[1:]:
                mask |= cv2.inRange(hsv, lo, hi)
            n, comp, stats, centroids = cv2.connectedComponentsWithStats(
                mask, connectivity=8, ltype=labels)
            kept = []
            for k in range(1, n):
                area = float(stats[k, cv2.CC_STAT_AREA])
                box = stats[k, cv2.CC_STAT_WIDTH] * stats[k, cv2.CC_STAT_HEIGHT]
                if area < self._min_area or area < self.settings.min_fill * box:
                    continue
                found[m].append((centroids[k] + (x0, y0), area))
                kept.append((k, stats[k, :4].tolist()))
            self._components[m] = (comp, x0, y0, kept)
        return found

    def _associate(self, predictions, blobs, full) -> dict:
        """(instrument, marker) -> (centroid, area): nearest blob within the gate, each blob
        to one instrument at most."""
        best: dict[tuple[int, int], tuple[float, int]] = {}
        for i, (uv_axis, bias, expected) in enumerate(predictions):
            uv_pred = uv_axis + bias  # where the band's visible half should appear
            gate = self.settings.reacquire_gate_px if full[i] else self.settings.gate_px
            for m in range(3):
                if not np.all(np.isfinite(uv_pred[m])):
                    continue
                c = self._colour_of[i][m]
                for b, (centroid, area) in enumerate(blobs[c]):
                    if area > 6.0 * max(expected[m], self._min_area):
                        continue  # far too big for this band: tissue, or another band
                    d = float(np.hypot(*(centroid - uv_pred[m])))
                    if d <= gate and d < best.get((i, m), (np.inf, -1))[0]:
                        best[(i, m)] = (d, b)
        claimants: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for (i, m), (_, b) in best.items():
            claimants.setdefault((self._colour_of[i][m], b), []).append((i, m))
        self._sources = {owners[0]: (c, b) for (c, b), owners in claimants.items()
                         if len(owners) == 1}
        return {owner: blobs[c][b] for owner, (c, b) in self._sources.items()}

    def _without_others(self, claims: dict) -> None:
        """Take out of each claimed blob the pixels that the predicted view gives to another
        instrument's band of the same colour (grown by a pixel of the coarse view). Where
        the instruments cross, two bands of one colour touch and form one blob; when the
        other band is predicted mostly hidden it is not searched for, so nothing contests
        the blob, and its centroid lies between the two (over 150 frames of a crossing, 13
        px from the band's own at a reported 1.8 px). The centroid and the area are then
        those of the rest; a blob left smaller than a band's least area is dropped."""
        scale = self.settings.synthesis_scale
        label = self._label
        lh, lw = label.shape
        for (i, m), (c, b) in list(self._sources.items()):
            foreign = self._foreign[i][c]
            comp, x0, y0, kept = self._components[c]
            k, (bx, by, bw, bh) = kept[b]
            # the blob's box in the coarse view, a pixel wider on each side
            u0, v0 = max(int((x0 + bx) * scale) - 1, 0), max(int((y0 + by) * scale) - 1, 0)
            u1 = min(int(np.ceil((x0 + bx + bw) * scale)) + 1, lw)
            v1 = min(int(np.ceil((y0 + by + bh) * scale)) + 1, lh)
            if not foreign:
                continue
            other = np.isin(label[v0:v1, u0:u1], foreign)
            if not other.any():
                continue
            theirs = cv2.dilate(other.astype(np.uint8), np.ones((3, 3), np.uint8))
            ys, xs = np.nonzero(comp[by:by + bh, bx:bx + bw] == k)
            fx = ((xs + bx + x0) * scale).astype(int) - u0
            fy = ((ys + by + y0) * scale).astype(int) - v0
            mine = theirs[np.clip(fy, 0, v1 - v0 - 1), np.clip(fx, 0, u1 - u0 - 1)] == 0
            if mine.all():
                continue
            if mine.sum() < self._min_area:
                del claims[(i, m)]
                continue
            claims[(i, m)] = (np.array([xs[mine].mean() + bx + x0, ys[mine].mean() + by + y0]),
                              float(mine.sum()))
