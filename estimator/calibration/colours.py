"""Marker colours learnt from sample images: an HSV range per colour, with its rates.

The bands are found by geometry, not by colour: the caller gives each image's joints as the
marker-less tracker estimated them (it needs no colours), and the model's tube is drawn at
those joints through the camera (both instruments, nearest facet wins, as the detector
synthesises its own view). The marker-less estimate pins the instrument across its axis
better than along it, so each band's window is the tube around it widened by ``slack_mm``
along the axis each way, eroded by ``erode_px`` across; inside the tube, what is not metal is
the band. Metal is told by saturation: the bare tube outside all windows gives the metal's
saturation (its ``coverage`` quantile plus ``sv_margin``), and the window's pixels above it
are the band's samples. Tissue is everything beyond every silhouette dilated by
``tissue_margin_px``.

Per colour (a palette entry; both instruments may carry it):

- hue is circular (OpenCV's 0-179): its range is the ``coverage`` central interval of the
  samples' hue around their circular mean, widened by ``hue_margin``, and may wrap through
  red (low > high), as `MarkerSpec` allows;
- saturation: from just above the bare metal's to 255. The detector predicts each band's
  whole visible part, so the range must take the band's dim and pale pixels too (where the
  band turns away from the light, or mixes with the metal at its edges): a range that
  starts where the band's own saturation peaks leaves 16-26 % of the band out, and the
  missing pixels lie to one side of it;
- hue and value from the samples at or above that saturation; value from the
  ``1 - coverage`` quantile less a margin, to 255 (a band is never "too colourful");
- its rates: the fraction of its band samples selected (true positives), of tissue and of
  bare metal selected (false positives), and of other colours' bands selected.

`MarkerSpec.color_bgr` (what a renderer would paint) becomes the samples' median colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import CameraModel
from ..markers import MarkerSet, MarkerSpec
from ..model import InstrumentModel
from ..tube import arc_samples, ring_basis, tube_facets
from .errors import CalibrationError

__all__ = ["ColourOptions", "ColourResult", "hsv_mask", "learn_colours", "sample_masks"]


@dataclass(frozen=True)
class ColourOptions:
    erode_px: int = 2
    slack_mm: float = 1.5
    tissue_margin_px: int = 10
    # The ranges are judged by what the tracker does with them: `bench calibration`'s end
    # to end, where the true shape is the model's and every error shows. At coverage 0.99
    # and margin 15 (saturation from 24, value from 55-66) the calibrated configs' worst
    # axis over the true configs' was 1.112 and 1.123 on seeds 0 and 2 (target 1.10), and
    # the colours alone cost up to 9 %: the dim side of each band fell below the value
    # floor, so its blob lay off the visible part the detector predicts. At 0.999 and 30
    # (saturation from 46, value from 28-35, near the configured ranges) the worst over
    # seeds 0-5 was 1.077 (the benchmark's 24 cases all within 10 %), and tissue and metal
    # were still selected at most 0.015 % and 0.016 % of their pixels. On seeds 6-9, not
    # used in choosing, the marker-based worst axis there was 1.120, 1.089, 1.033 and 1.059
    # (before: 1.126, 1.128, 1.052, 1.090). A margin of 45 did as well (one of ten seeds
    # over 1.10, seed 7 at 1.131); the ratio moves by several percent from seed to seed.
    coverage: float = 0.999
    hue_margin: int = 4
    sv_margin: int = 30
    min_samples: int = 200


@dataclass(frozen=True, eq=False)
class ColourResult:
    """One colour: the learnt ``spec``, its samples, and its rates (fractions)."""

    spec: MarkerSpec
    samples: int
    true_positive: float
    tissue_false_positive: float
    metal_false_positive: float
    other_bands_false_positive: float
    best_image: int  # the image with most samples, for a preview


def sample_masks(camera: CameraModel, models: list[InstrumentModel], markers: list[MarkerSet],
                 q: list[np.ndarray | None], options: ColourOptions = ColourOptions()):
    """Masks (H, W) bool for one image: each colour name's band windows, bare metal, tissue.
    ``q[i]`` None: instrument i not located; its silhouette is unknown, so nothing near the
    others counts as tissue either (the whole image's tissue mask is then empty)."""
    h, w = camera.height_px, camera.width_px
    corners, dist, codes = [], [], []
    basis = ring_basis(16)
    for i, (model, ms, qi) in enumerate(zip(models, markers, q, strict=True)):
        if qi is None:
            continue
        g = model.geometry
        q1, L = float(qi[0]), g.bending_length_mm
        centres = q1 + np.array([0.5 * L, L + g.b_offset_mm, L + g.tip_offset_mm])
        arc, material = arc_samples(q1, L, g.distal_length_mm, centres,
                                    ms.width_mm + 2 * options.slack_mm, 0.4)
        P, R = model.centreline(qi, arc)
        f = tube_facets(camera, P, R, 0.5 * g.diameter_mm, basis)
        corners.append(f.corners)
        dist.append(f.dist)
        codes.append(1 + 4 * i + material[f.segment])
    label = np.zeros((h, w), np.uint8)
    if corners:
        all_corners = np.concatenate(corners)
        all_codes = np.concatenate(codes)
        pts = np.round(all_corners * 16.0).astype(np.int32)
        for k in np.argsort(-np.concatenate(dist), kind="stable").tolist():
            cv2.fillConvexPoly(label, pts[k], int(all_codes[k]), cv2.LINE_8, 4)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * options.erode_px + 1,) * 2)

    def core(mask: np.ndarray) -> np.ndarray:
        return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)

    bands: dict[str, np.ndarray] = {}
    metal = np.zeros((h, w), bool)
    for i, ms in enumerate(markers):
        if q[i] is None:
            continue
        metal |= core(label == 1 + 4 * i)
        for m, spec in enumerate(ms.markers):
            mask = core(label == 2 + 4 * i + m)
            bands[spec.name] = bands.get(spec.name, np.zeros((h, w), bool)) | mask
    if any(qi is None for qi in q):
        tissue = np.zeros((h, w), bool)
    else:
        grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * options.tissue_margin_px + 1,) * 2)
        tissue = ~cv2.dilate((label > 0).astype(np.uint8), grow).astype(bool)
    return bands, metal, tissue


def hsv_mask(hsv: np.ndarray, spec: MarkerSpec) -> np.ndarray:
    """Pixels (H, W) of an HSV image inside ``spec``'s range, wrapping hue through red."""
    lo, hi = np.array(spec.hsv_low, np.uint8), np.array(spec.hsv_high, np.uint8)
    if spec.hsv_low[0] <= spec.hsv_high[0]:
        return cv2.inRange(hsv, lo, hi) > 0
    first = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], np.uint8)) > 0
    return first | (cv2.inRange(hsv, np.array([0, lo[1], lo[2]], np.uint8), hi) > 0)


def learn_colours(images: list[np.ndarray], masks: list[tuple], names: list[str],
                  options: ColourOptions = ColourOptions()) -> list[ColourResult]:
    """Learn each colour in ``names`` from BGR ``images`` and their `sample_masks`."""
    if len(images) != len(masks):
        raise CalibrationError(f"{len(images)} images but sample masks for {len(masks)}")
    hsvs = [cv2.cvtColor(im, cv2.COLOR_BGR2HSV) for im in images]
    metal_s = np.concatenate([hsv[metal, 1] for hsv, (_, metal, _) in zip(hsvs, masks,
                                                                        strict=True)])
    if len(metal_s) < options.min_samples:
        raise CalibrationError(f"{len(metal_s)} pixels of bare instrument found, need "
                               f"{options.min_samples}: are the instruments in view?")
    floor = float(np.percentile(metal_s, 100.0 * options.coverage)) + options.sv_margin
    samples: dict[str, list] = {n: [] for n in names}
    bgr_samples: dict[str, list] = {n: [] for n in names}
    counts = {n: np.zeros(len(images), int) for n in names}
    for k, (hsv, image, (bands, _, _)) in enumerate(zip(hsvs, images, masks, strict=True)):
        for n in names:
            if n in bands and bands[n].any():
                band = bands[n] & (hsv[..., 1] > floor)
                bands[n] = band  # from here on, the band is what the window holds of colour
                samples[n].append(hsv[band])
                bgr_samples[n].append(image[band])
                counts[n][k] = int(band.sum())
    results = []
    for n in names:
        data = np.concatenate(samples[n]) if samples[n] else np.zeros((0, 3), np.uint8)
        if len(data) < options.min_samples:
            raise CalibrationError(f"marker {n!r}: {len(data)} band pixels found in the "
                                   f"images, need {options.min_samples}; are the instruments "
                                   "in view and the joints those of the images?")
        spec = _fit_range(n, data, np.concatenate(bgr_samples[n]), options, floor)
        results.append(_rates(spec, n, hsvs, masks, counts[n]))
    return results


def _fit_range(name: str, hsv: np.ndarray, bgr: np.ndarray, o: ColourOptions,
               metal_saturation: float) -> MarkerSpec:
    keep = _main_hue_mode(hsv[:, 0])
    hsv, bgr = hsv[keep], bgr[keep]
    s_lo = min(255, int(np.ceil(metal_saturation)))
    core = hsv[:, 1] >= s_lo
    hsv, bgr = hsv[core], bgr[core]
    hue = hsv[:, 0].astype(float) * (2 * np.pi / 180.0)
    mean = np.arctan2(np.sin(hue).mean(), np.cos(hue).mean())
    dev = np.angle(np.exp(1j * (hue - mean))) * (180.0 / (2 * np.pi))  # OpenCV hue units
    tail = 0.5 * (1.0 - o.coverage) * 100.0
    lo_dev, hi_dev = np.percentile(dev, [tail, 100.0 - tail])
    centre = mean * 180.0 / (2 * np.pi)
    h_lo = int(np.floor(centre + lo_dev - o.hue_margin)) % 180
    h_hi = int(np.ceil(centre + hi_dev + o.hue_margin)) % 180
    if hi_dev - lo_dev + 2 * o.hue_margin >= 179:
        h_lo, h_hi = 0, 179
    v_lo = int(max(0, np.percentile(hsv[:, 2], 100.0 * (1 - o.coverage)) - o.sv_margin))
    b, g, r = (int(v) for v in np.median(bgr, axis=0))
    colour = (b, g, r)
    return MarkerSpec(name, colour, (h_lo, s_lo, v_lo), (h_hi, 255, 255))


def _main_hue_mode(hue: np.ndarray, floor: float = 0.01) -> np.ndarray:
    """Samples (bool mask) in the hue histogram's main peak: from the peak of the circular
    histogram (smoothed over +/-2 bins) out to where it falls below ``floor`` of the peak or
    turns up again in a valley. What the window holds besides the band (tissue at the
    silhouette's edge, the other instrument) lies in other peaks."""
    counts = np.bincount(hue.astype(int) % 180, minlength=180).astype(float)
    kernel = np.exp(-0.5 * (np.arange(-4, 5) / 2.0) ** 2)
    smooth = np.convolve(np.concatenate([counts[-4:], counts, counts[:4]]), kernel, "valid")
    peak = int(np.argmax(smooth))
    top = smooth[peak]
    inside = np.zeros(180, bool)
    inside[peak] = True
    for step in (1, -1):
        low, i = top, peak
        for _ in range(89):
            j = (i + step) % 180
            if smooth[j] < floor * top or smooth[j] > 1.5 * low and low < 0.5 * top:
                break
            inside[j] = True
            low = min(low, smooth[j])
            i = j
    return inside[hue.astype(int) % 180]


def _rates(spec: MarkerSpec, name: str, hsvs, masks, counts) -> ColourResult:
    tp = [0, 0]
    fp = {"tissue": [0, 0], "metal": [0, 0], "other": [0, 0]}
    for hsv, (bands, metal, tissue) in zip(hsvs, masks, strict=True):
        sel = hsv_mask(hsv, spec)
        if name in bands:
            tp[0] += int(np.sum(sel & bands[name]))
            tp[1] += int(bands[name].sum())
        other = np.zeros_like(sel)
        for n, b in bands.items():
            if n != name:
                other |= b
        for key, mask in (("tissue", tissue), ("metal", metal), ("other", other)):
            fp[key][0] += int(np.sum(sel & mask))
            fp[key][1] += int(mask.sum())

    def frac(pair) -> float:
        return pair[0] / pair[1] if pair[1] else float("nan")

    return ColourResult(spec, tp[1], frac(tp), frac(fp["tissue"]), frac(fp["metal"]),
                        frac(fp["other"]), int(np.argmax(counts)))
