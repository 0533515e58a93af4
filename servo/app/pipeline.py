"""The estimator on images: detection and tracking of every instrument in a frame, and a
start from the frame alone where an instrument has neither encoders nor a track
(`estimator.acquire` with bands, `estimator.silhouette` without)."""

from __future__ import annotations

import collections.abc
import dataclasses
from typing import Any

import numpy as np

from estimator import InstrumentModel, Tracker, make_camera
from estimator.acquire import MISSING, Acquirer
from estimator.camera import CameraIntrinsics
from estimator.detect import MarkerDetector
from estimator.estimate import EstimateReason
from estimator.markerless import MarkerlessDetector
from estimator.markerless_start import MarkerlessStart, footprints, start_together
from servo.config import Config
from servo.errors import InputError

__all__ = ["METHODS", "REACQUIRE_AFTER_FRAMES", "ImagePipeline"]

METHODS = ("marker", "markerless")
# frames in a row without a valid estimate, without encoders, after which an instrument is
# looked for in the whole frame again
REACQUIRE_AFTER_FRAMES = 3


class ImagePipeline:
    """Detection and tracking of every instrument in a frame."""

    def __init__(self, config: Config, method: str = "marker",
                 camera: CameraIntrinsics | None = None, acquire: bool = True) -> None:
        """``acquire``: an instrument without encoders and without a track is looked for
        in the frame alone (`Acquirer`: tens of milliseconds a frame while it is lost). The
        servo's camera workers do without: they have the controller's prior, and a frame
        must not cost more than its period."""
        if method not in METHODS:
            raise InputError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
        self.method = method
        self.camera = make_camera(camera or config.camera)
        self.models = [InstrumentModel(g) for g in config.instruments]
        self.trackers = [Tracker(m, self.camera, config.tracker) for m in self.models]
        self.detector: MarkerDetector | MarkerlessDetector
        self.acquirers: list[Acquirer] = []
        if method == "marker":
            self.detector = MarkerDetector(self.camera, self.models, list(config.markers))
        else:
            self.detector = MarkerlessDetector(self.camera, self.models)
        if method == "marker" and acquire:
            self.acquirers = [Acquirer(m, self.camera, ms.width_mm, _bands_of(
                MarkerDetector(self.camera, [m], [ms])))
                for m, ms in zip(self.models, config.markers, strict=True)]
        self.starts: list[MarkerlessStart] = []
        if isinstance(self.detector, MarkerlessDetector) and acquire:
            self.starts = [MarkerlessStart(self.detector, i, config.tracker)
                           for i in range(len(self.models))]
        # frames in a row without a valid estimate, per instrument without encoders
        self._lost = [0] * len(self.models)
        # the last frame's detections, per instrument (`MarkerDetection` or, marker-less,
        # `MarkerlessDetection`)
        self.last_detections: list[Any] = []

    def step(self, image: np.ndarray, q_encoder: collections.abc.Sequence[np.ndarray | None],
             time_s: float):
        alone = [q is None or not np.all(np.isfinite(q)) for q in q_encoder]
        lost = [i for i, (a, t) in enumerate(zip(alone, self.trackers, strict=True))
                if a and not t.tracking]
        if self.acquirers and lost:
            self._acquire(image, lost)
        # marker-less without encoders: the frame's segmentation for the search and the
        # check, made once
        mask = self._mask(image) if self.starts and any(alone) else None
        if mask is not None and lost:
            self._start_markerless(image, mask, lost, q_encoder)
        estimates = self._track(image, q_encoder, time_s)
        if mask is not None:
            estimates = self._check_silhouettes(mask, estimates, alone)
        for i, (a, e) in enumerate(zip(alone, estimates, strict=True)):
            self._lost[i] = 0 if not a or e.valid else self._lost[i] + 1
            if self._lost[i] >= REACQUIRE_AFTER_FRAMES:
                self.trackers[i].reset()  # look for it again in the next frame
                self._lost[i] = 0
        return estimates

    def _acquire(self, image: np.ndarray, which: list[int]) -> None:
        """Seed the trackers of ``which`` (no encoders, no track) from the frame alone
        (`Acquirer`): the instrument whose bands fit best first, its blobs then taken."""
        assert isinstance(self.detector, MarkerDetector)
        blobs = self.detector.candidates(image)
        colours = self.detector.colour_of
        taken: set[tuple[int, int]] = set()
        pending = list(which)
        while pending:
            best = None
            for i in pending:
                hyps = self.acquirers[i].hypotheses(blobs, tuple(colours[i]), taken)
                if hyps and (best is None or hyps[0].residual < best[1].residual):
                    best = (i, hyps[0])
            if best is None:
                return
            i, h = best
            self.trackers[i].seed(h.q)
            taken |= {(c, b) for c, b in zip(colours[i], h.blobs, strict=True)
                      if b != MISSING}
            pending.remove(i)

    def _mask(self, image: np.ndarray) -> np.ndarray:
        """The frame's segmentation for the silhouette search (`SilhouetteSearch.mask`)."""
        assert isinstance(self.detector, MarkerlessDetector)
        return self.starts[0].search.mask(image, self.detector.look(image),
                                          self.detector.settings.value_min)

    def _start_markerless(self, image: np.ndarray, mask: np.ndarray, which: list[int],
                          q_encoder: collections.abc.Sequence[np.ndarray | None]) -> None:
        """Seed the marker-less trackers of ``which`` (no encoders, no track) from the frame
        alone, searched together (`start_together`), the instruments already tracked taken
        out of the search."""
        assert isinstance(self.detector, MarkerlessDetector)
        masks = self.detector.masks(image)
        predicted = [t.predict(q) for t, q in zip(self.trackers, q_encoder, strict=True)]
        claimed = footprints(self.starts, {i: predicted[i] for i in range(len(self.models))
                                           if i not in which}, mask.shape)
        for i, start in start_together(self.starts, which, masks, mask, predicted,
                                       claimed).items():
            self.trackers[i].seed(start.q)

    def _check_silhouettes(self, mask: np.ndarray, estimates, alone: list[bool]):
        """Without encoders nothing else holds a marker-less track to the instrument: an
        estimate is valid only where its centre line lies on the frame's segmentation
        (``mask``: `_mask`; `Silhouette.inside`). Only that: beside it may lie another
        instrument this frame has no estimate of, and its end may be behind one."""
        out = list(estimates)
        for i, e in enumerate(estimates):
            search = self.starts[i].search
            if alone[i] and e.valid and not search.agreement(
                    mask, e.q).inside >= search.settings.min_inside:
                out[i] = dataclasses.replace(e, valid=False, reason=EstimateReason.SILHOUETTE)
        return out

    def _track(self, image: np.ndarray, q_encoder: collections.abc.Sequence[np.ndarray | None],
               time_s: float):
        predicted = []
        for tracker, model, q in zip(self.trackers, self.models, q_encoder, strict=True):
            p = tracker.predict(q)
            mid = 0.5 * (np.asarray(model.limits.lower) + np.asarray(model.limits.upper))
            if self.method == "markerless" and not tracker.tracking and \
                    (q is None or not np.all(np.isfinite(q))):
                # not started, no encoders: nowhere. A made-up prediction would be taken for
                # where it may hide or meet the others' points
                p = np.full(3, np.nan)
            elif not np.all(np.isfinite(p)):
                p = mid
            predicted.append(p)
        detections: list[Any] = self.detector.detect(image, predicted)
        self.last_detections = detections
        estimates = []
        for i, (tracker, det, q) in enumerate(zip(self.trackers, detections, q_encoder,
                                                  strict=True)):
            if self.method == "marker":
                sigma = np.where(np.isfinite(det.sigma_px), det.sigma_px, 1.0)
                estimates.append(tracker.update(det.pixels, sigma, q, time_s))
            else:
                # with C predicted behind the other instrument, what was measured there may
                # be that one's silhouette: a carried offset would make such a fit look
                # certain (over seeds 0-5, tip errors up to 3 mm at a spread below 1 mm)
                cold = not tracker.tracking and (q is None or not np.all(np.isfinite(q)))
                e = tracker.update(det.pixels, 1.0, q, time_s, pixel_cov=det.pixel_cov,
                                   carry=not det.behind[2])
                estimates.append(self._no_start(i, e) if cold else e)
        return estimates

    def _no_start(self, i: int, e):
        """Instrument ``i``'s marker-less estimate of a frame without encoders, without a
        track and without a start from the frame (`MarkerlessStart`): never valid. Without
        a prediction the silhouette's profiles find some part of it, the near shaft as well
        as the tip, and a fit that agrees with them may lie 10-17 mm off (on another
        renderer's images, 16 of 45 frames so)."""
        self.trackers[i].reset()
        return dataclasses.replace(e, valid=False, reason=EstimateReason.NO_START)


def _bands_of(detector: MarkerDetector):
    """An instrument's expected bands at q, from a detector of it alone (`Acquirer`)."""
    return lambda q: detector.expected_bands([q])[0]
