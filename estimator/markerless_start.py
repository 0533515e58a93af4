"""Marker-less starts from one frame, without encoders: the silhouette search's poses
(`silhouette`) refined by the detector's feature points and the tracker's fit, and several
instruments searched together (`start_together`)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .estimate import PoseEstimate, TrackerSettings
from .markerless import MarkerlessDetector
from .segment import Segmented
from .silhouette import Silhouette, SilhouetteSearch, SilhouetteSettings
from .track import Tracker

__all__ = ["MAX_TOGETHER", "MarkerlessStart", "Start", "footprints", "start_together"]


@dataclass(frozen=True)
class Start:
    """A marker-less start: the joints ``q`` (3,) that the frame's feature points fit
    (``estimate``, valid, the tip's end measured) and the silhouette agrees with."""

    q: np.ndarray
    estimate: PoseEstimate
    chi2: float  # the fit's, in the points' own sigmas
    silhouette: Silhouette


class MarkerlessStart:
    """Starts of instrument ``index``'s marker-less track from one frame, without encoders:
    the poses the silhouette search finds, each refined by the detector's points and the
    tracker's fit from it (`SilhouetteSettings.fits` rounds), kept when the fit is valid,
    has the tip's end and still agrees with the silhouette."""

    def __init__(self, detector: MarkerlessDetector, index: int,
                 tracker_settings: TrackerSettings,
                 settings: SilhouetteSettings = SilhouetteSettings()) -> None:
        self.detector = detector
        self.index = index
        model = detector.models[index]
        self.search = SilhouetteSearch(model, detector.camera, settings)
        self._scratch = Tracker(model, detector.camera, tracker_settings)

    def fit(self, masks: tuple[Segmented, Segmented], mask: np.ndarray, q: np.ndarray,
            predicted: list[np.ndarray], claimed: np.ndarray | None = None) -> Start | None:
        """The start from the silhouette's pose ``q``, or None (the class's note).
        ``masks``: the detector's (`MarkerlessDetector.masks`); ``mask``: the search's
        (`SilhouetteSearch.mask`); ``predicted``: every instrument's prediction (this one's
        entry is replaced); ``claimed``: the other instruments' footprints."""
        predicted = list(predicted)
        t = self._scratch
        e = None
        for _ in range(self.search.settings.fits):
            predicted[self.index] = q
            det = self.detector.detect_one(masks, self.index, predicted)
            t.reset()
            t.seed(q)
            e = t.update(det.pixels, 1.0, None, pixel_cov=det.pixel_cov)
            if not np.all(np.isfinite(e.q)):
                return None
            q = e.q
        # an uncertain fit is no start: a straight tube seen along the view's axis ends at
        # the same pixel near as far, and the frames after it would carry on from wherever
        # it put the depth (on synthetic silhouettes, starts 12-28 mm off, uncertain)
        if e is None or not e.valid or not det.tip_end:
            return None
        agreement = self.search.agreement(mask, q, claimed)
        # where the end is not seen against tissue (on another instrument, outside the
        # image), a pose inside the instruments' joint silhouette agrees as well as the
        # true one: a start needs the end
        if not (agreement.agrees(self.search.settings) and agreement.end_seen):
            return None
        return Start(q.copy(), e, float(sum(t.last_whitened_residuals())), agreement)


# instruments searched together at most (every combination of their candidates is scored)
MAX_TOGETHER = 3


def start_together(starts: Sequence[MarkerlessStart], which: list[int],
                   masks: tuple[Segmented, Segmented], mask: np.ndarray,
                   predicted: list[np.ndarray], claimed: np.ndarray) -> dict[int, Start]:
    """Starts of the instruments ``which`` from one frame, searched together: two
    instruments that cross lie beside each other's edges, so neither agrees with the frame
    alone. Each one's best table poses (`SilhouetteSearch.table_best`; ``claimed``: the
    footprints of instruments already tracked); every combination of one pose per
    instrument scored with the others' footprints taken out, less the share of the
    segmentation none of them explains; the best ``combinations`` each refined, every
    instrument in turn beside the others' footprints, and each instrument fitted
    (`MarkerlessStart.fit`). The combination with the most starts wins, then the least
    chi-square. ``predicted``: every instrument's
    prediction (`MarkerlessStart.fit`). Beyond `MAX_TOGETHER`, one instrument at a time."""
    if len(which) > MAX_TOGETHER:
        out: dict[int, Start] = {}
        for i in which:
            out |= start_together(starts, [i], masks, mask, predicted, np.maximum(
                claimed, footprints(starts, {j: f.q for j, f in out.items()}, mask.shape)))
        return out
    settings = starts[which[0]].search.settings
    shape = mask.shape
    cands = [starts[i].search.table_best(mask, claimed, settings.together_candidates)
             for i in which]
    feet = [[starts[i].search.footprint(q, shape) for q in qs]
            for i, qs in zip(which, cands, strict=True)]
    seen = mask[::_COVERAGE_STEP, ::_COVERAGE_STEP] >= 0.5
    ranked = []
    for combo in itertools.product(*(range(len(c)) for c in cands)):
        chosen = [feet[m][k] for m, k in enumerate(combo)]
        total = 0.0
        for m, (i, k) in enumerate(zip(which, combo, strict=True)):
            others = _union(claimed, [f for n, f in enumerate(chosen) if n != m])
            total += max(starts[i].search.agreement(mask, cands[m][k], others).score, 0.0)
        # what none of them explains: a pose along another instrument's silhouette agrees
        # with the frame as well as its own, but leaves its own silhouette unexplained
        union = _union(claimed, chosen)[::_COVERAGE_STEP, ::_COVERAGE_STEP]
        unexplained = float(np.count_nonzero(seen & (union == 0))) / max(
            int(np.count_nonzero(seen)), 1)
        ranked.append((total - settings.unexplained_weight * unexplained, combo))
    ranked.sort(key=lambda r: -r[0])
    best: dict[int, Start] = {}
    for _, combo in ranked[:settings.combinations]:
        qs = {i: cands[m][k] for m, (i, k) in enumerate(zip(which, combo, strict=True))}
        foot = {i: feet[m][k] for m, (i, k) in enumerate(zip(which, combo, strict=True))}
        for _ in range(settings.rounds_together):  # each refined beside the others
            for i in which:
                others = _union(claimed, [foot[j] for j in which if j != i])
                qs[i] = starts[i].search.refine(mask, qs[i], others).q
                foot[i] = starts[i].search.footprint(qs[i], shape)
        pred = list(predicted)
        for i in which:
            pred[i] = qs[i]
        found = {}
        for i in which:
            others = _union(claimed, [foot[j] for j in which if j != i])
            start = starts[i].fit(masks, mask, qs[i], pred, others)
            if start is not None:
                found[i] = start
        if (len(found), -sum(f.chi2 for f in found.values())) > \
                (len(best), -sum(f.chi2 for f in best.values())):
            best = found
            if len(best) == len(which):
                break
    return best


_COVERAGE_STEP = 4  # the unexplained share is counted on every this-many-th pixel


def _union(base: np.ndarray, feet: list[np.ndarray]) -> np.ndarray:
    out = base
    for f in feet:
        out = np.maximum(out, f)
    return out


def footprints(starts: Sequence[MarkerlessStart], poses: dict[int, np.ndarray],
               shape: tuple[int, int]) -> np.ndarray:
    """The union (H, W) uint8 of instrument ``i``'s `SilhouetteSearch.footprint` at each
    pose of ``poses`` (index -> q); a pose not finite has none."""
    return _union(np.zeros(shape, np.uint8),
                  [starts[i].search.footprint(q, shape) for i, q in poses.items()
                   if np.all(np.isfinite(q))])
