"""A marker-less start from one image, without encoders: the pose whose whole silhouette
the frame shows.

The marker-less detector measures three feature points around a prediction (`markerless`).
From a prediction that is nowhere near, its profiles find *some* part of the instrument:
the near shaft as well as the tip, and a fit that agrees with them may lie 10-17 mm off.
Where it starts from has to come from the frame itself, and a feature point says nothing
of which part of a grey tube it lies on. The whole silhouette does: the shaft runs straight
from the channel exit for the insertion, then bends, then ends. So a pose is scored by
samples of the model's silhouette on the frame's sharp segmentation (`segment`), blurred
so that the score falls off smoothly with the distance:

- **inside**: points on the predicted centre line, from the channel exit to the distal end,
  and points half a radius in from the predicted edges of the bend and the distal part,
  should lie on the mask;
- **outside**: points just beside those edges (a fraction of the radius further out) and
  points past the distal end, along the distal part's direction in the image, should not;
- **the end seen**: every point past the end lies within the image, off the mask and off
  the other instruments (`Silhouette.end_seen`; a start needs it).

The score is the share inside less the share outside, over the samples within the image;
a pose needs most of its centre line within the image to be scored at all. The search:

1. every pose of a table over the joint limits is scored at once (a batch of samples,
   one `cv2.remap`);
2. the best poses, a few millimetres of tip apart, are each refined by a local search of
   the same score from there (a batch of poses about the best so far, closer each round);
3. the refined poses that *agree* with the frame (inside at least ``min_inside``, outside
   at most ``max_outside``) are the hypotheses, best first.

Other instruments' footprints (``claimed``) are taken out: samples on them count neither
way (this one may lie beside them, or behind), and a pose whose bend and tip lie mostly on
them is not scored at all (it would lie on the frame's silhouette whatever it is). Starts
from these poses, and several instruments searched together, are `markerless_start`'s.
The two branches ``(q2, q3)`` and ``(q2 + pi, -q3)`` have the same silhouette, and the same
tip: the search keeps whichever it finds.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraModel
from .model import InstrumentModel
from .segment import Look, segment

__all__ = ["Silhouette", "SilhouetteSearch", "SilhouetteSettings"]


@dataclass(frozen=True)
class SilhouetteSettings:
    grid: tuple[int, int, int] = (11, 36, 21)  # the table's steps in q1, q2, q3
    centre_samples: int = 32  # along the centre line, exit to distal end
    # beside the bend and the distal part: this many points a side, this share of the
    # radius beyond the predicted edge (at least ``min_gap_px``)
    side_samples: int = 12
    gap_fraction: float = 0.6
    min_gap_px: float = 3.0
    # and this share of the radius within it (the silhouette's width: its depth)
    edge_fraction: float = 0.5
    # past the end in the image, along the distal part's image direction: this many radii
    # beyond the gap past the end's centre (a radius and the gap: where a rounded or an
    # obliquely seen end stops)
    beyond_radii: tuple[float, ...] = (0.0, 0.5, 1.0)
    blur_sigma_px: float = 2.0
    min_seen: float = 0.5  # share of the centre line within the image, to be scored
    starts: int = 4  # table poses refined
    distinct_mm: float = 3.0  # their tips at least this far apart
    refine_steps: int = 2  # the local search's poses per joint a side
    refine_rounds: int = 4
    min_inside: float = 0.85
    max_outside: float = 0.15
    # a start's fit: the detector's points measured about the pose, fitted from it, this
    # many times (each fit's pose the next prediction)
    fits: int = 4
    # several instruments searched together (`start_together`): the best this many
    # combinations of their candidates refined, each instrument in turn this many rounds
    together_candidates: int = 10  # per instrument, as the table has them
    combinations: int = 3  # refined, each beside the others, this many rounds:
    rounds_together: int = 2
    # a combination's score: its silhouettes' agreement, less this times the share of the
    # frame's segmentation none of them covers
    unexplained_weight: float = 2.0


@dataclass(frozen=True)
class Silhouette:
    """How a pose's silhouette lies on a frame: ``inside`` the share of its centre line and
    its edges' inner points on the mask, ``outside`` the share of the points beside and past
    it on the mask (each in [0, 1]; ``inside`` NaN when too little of it is within the
    image or off the other instruments)."""

    q: np.ndarray  # (3,)
    inside: float
    outside: float
    # every sample past the distal end within the image, off the other instruments and off
    # the mask: the end is seen against tissue
    end_seen: bool = False

    @property
    def score(self) -> float:
        return self.inside - self.outside if math.isfinite(self.inside) else -math.inf

    def agrees(self, settings: SilhouetteSettings) -> bool:
        return self.inside >= settings.min_inside and self.outside <= settings.max_outside


class SilhouetteSearch:
    """Poses of one instrument whose silhouette a frame shows (module's note)."""

    def __init__(self, model: InstrumentModel, camera: CameraModel,
                 settings: SilhouetteSettings = SilhouetteSettings()) -> None:
        self.model = model
        self.camera = camera
        self.settings = settings
        self._table: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- the frame ----------------------------------------------------------------------
    def mask(self, image: np.ndarray, look: Look, value_min: float) -> np.ndarray:
        """The frame's sharp segmentation (H, W) float32, blurred by ``blur_sigma_px``."""
        m = segment(image, look, False, value_min)
        return cv2.GaussianBlur(m, (0, 0), self.settings.blur_sigma_px)

    def footprint(self, q: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Where the silhouette at ``q`` lies, widened by the gap (H, W) uint8 (1 on it)."""
        out = np.zeros(shape, np.uint8)
        s = np.linspace(0.0, self.model.total_length_mm(q), 4 * self.settings.centre_samples)
        P = self.model.centreline(q, s)[0]
        uv, ok = self.camera.project(P)
        half = self._half_px(P)
        for a, b, r, good in zip(uv[:-1], uv[1:], half[:-1], ok[:-1] & ok[1:], strict=True):
            if good and np.isfinite(r):
                width = int(math.ceil(2 * r + 2 * self._gap(r)))
                cv2.line(out, tuple(int(round(x)) for x in a), tuple(int(round(x)) for x in b),
                         1, max(width, 1))
        return out

    # -- scoring --------------------------------------------------------------------------
    def agreement(self, mask: np.ndarray, q: np.ndarray,
                  claimed: np.ndarray | None = None) -> Silhouette:
        """How the silhouette at ``q`` lies on ``mask`` (`mask`); samples on ``claimed``
        (another instrument's `footprint`) count neither way."""
        inside, outside, end = self._score(mask, *self._samples(np.asarray(q, float)[None]),
                                           claimed)
        return Silhouette(np.asarray(q, float).copy(), float(inside[0]), float(outside[0]),
                          bool(end[0]))

    def search(self, mask: np.ndarray, claimed: np.ndarray | None = None) -> list[Silhouette]:
        """The table's best poses (`table_best`), each refined (`refine`), those that agree
        with ``mask``, best first (module's note)."""
        found = [self.refine(mask, q, claimed) for q in self.table_best(mask, claimed)]
        return sorted((f for f in found if f.agrees(self.settings)), key=lambda f: -f.score)

    def table_best(self, mask: np.ndarray, claimed: np.ndarray | None = None,
                   count: int | None = None) -> list[np.ndarray]:
        """The table's best ``count`` poses (``starts`` by default), their tips
        ``distinct_mm`` apart, best first, as the table has them."""
        s = self.settings
        count = s.starts if count is None else count
        grid, centre, centre_ok, out = self._grid_samples()
        inside, outside, _ = self._score(mask, centre, centre_ok, out[0], out[1], claimed)
        score = np.where(np.isfinite(inside), inside - outside, -np.inf)
        found: list[np.ndarray] = []
        tips: list[np.ndarray] = []
        for k in np.argsort(-score):
            if len(found) >= count or not np.isfinite(score[k]):
                break
            tip = self.model.tip(grid[k])
            if any(np.linalg.norm(tip - t) < s.distinct_mm for t in tips):
                continue
            tips.append(tip)
            found.append(grid[k])
        return found

    def refine(self, mask: np.ndarray, q0: np.ndarray,
               claimed: np.ndarray | None = None) -> Silhouette:
        """A local search of the score from ``q0`` within the joint limits: a batch of
        poses about the best so far, ``refine_steps`` per joint a side, its spacing halved
        ``refine_rounds`` times from half the table's."""
        s = self.settings
        lo, hi = (np.asarray(x, float) for x in (self.model.limits.lower,
                                                 self.model.limits.upper))
        step = 0.5 * (hi - lo) / np.maximum(np.array(s.grid) - 1, 1)
        offsets = np.array(list(itertools.product(range(-s.refine_steps, s.refine_steps + 1),
                                                  repeat=3)), float) / s.refine_steps
        best = np.asarray(q0, float)
        for _ in range(s.refine_rounds):
            qs = np.clip(best + offsets * step, lo, hi)
            inside, outside, _ = self._score(mask, *self._samples(qs), claimed)
            score = np.where(np.isfinite(inside), inside - outside, -np.inf)
            best = qs[int(np.argmax(score))]
            step = 0.5 * step
        return self.agreement(mask, best, claimed)

    def _score(self, mask, centre, centre_ok, out, out_ok, claimed):
        """Inside and outside shares (N,) and whether the end is seen (N,), of the poses
        whose samples are given: centre (N, K, 2) px, out (N, M, 2) px, each with its
        within-the-image flags (`_samples`); ``claimed``: the other instruments'
        footprints (`footprint`), or None."""
        s = self.settings
        h, w = mask.shape
        v_c = _sample(mask, centre)
        v_o = _sample(mask, out)
        w_c = centre_ok.astype(np.float32)
        w_o = out_ok.astype(np.float32)
        seen = centre_ok.mean(axis=1)
        if claimed is not None:
            # what lies beside another instrument tells nothing; nor what lies on it: a
            # pose along another instrument lies on the frame's silhouette as well as its
            # own. The bend and the distal part must be seen mostly off the others
            free = claimed.astype(np.float32)
            w_o *= 1.0 - _sample(free, out, nearest=True)
            w_c *= 1.0 - _sample(free, centre, nearest=True)
            distal = 2 * s.side_samples  # the last of ``centre``: the edges of bend and tip
            seen = np.where(w_c[:, -distal:].mean(axis=1) >= s.min_seen, seen, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            inside = (w_c * v_c).sum(axis=1) / w_c.sum(axis=1)
            outside = np.where(w_o.sum(axis=1) > 0,
                               (w_o * v_o).sum(axis=1) / np.maximum(w_o.sum(axis=1), 1e-9), 0.0)
        inside = np.where((seen >= s.min_seen) & (w_c.sum(axis=1) > 0), inside, np.nan)
        # the end against tissue: the samples past it (the last of ``out``) within the image,
        # off every claimed footprint, all off the mask
        n = len(s.beyond_radii)
        end = np.all((w_o[:, -n:] >= 0.5) & (v_o[:, -n:] < 0.5), axis=1)
        return inside, outside, end

    # -- the samples of poses -------------------------------------------------------------
    def _grid_samples(self):
        if self._table is None:
            lo = np.asarray(self.model.limits.lower, float)
            hi = np.asarray(self.model.limits.upper, float)
            n1, n2, n3 = self.settings.grid
            full_turn = hi[1] - lo[1] >= 2 * math.pi - 1e-6
            grid = np.array(list(itertools.product(
                np.linspace(lo[0], hi[0], n1),
                np.linspace(lo[1], hi[1], n2, endpoint=not full_turn),
                np.linspace(lo[2], hi[2], n3))))
            centre, centre_ok, out, out_ok = self._samples(grid)
            self._table = (grid, centre, centre_ok, (out, out_ok))
        return self._table

    def _samples(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per pose of ``qs`` (N, 3): the centre line's samples (N, K, 2) px and flags, and
        the outside samples (N, M, 2) px and flags (module's note)."""
        s = self.settings
        g = self.model.geometry
        K = s.centre_samples
        length = qs[:, 0] + g.bending_length_mm + g.distal_length_mm  # `total_length_mm`
        P, R = self.model.centrelines(qs, length[:, None] * np.linspace(0.0, 1.0, K))
        T = R[..., 2]
        uv, ok = self.camera.project(P)
        ahead, ok_ahead = self.camera.project(P + 0.5 * T)
        half = self._half_px(P)
        t = ahead - uv
        t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
        normal = np.stack([-t[..., 1], t[..., 0]], axis=-1)
        reach = (half + self._gap(half))[..., None]
        # beside the bend and the distal part: the last ``side_samples`` of the centre line
        # that lie past the insertion (the straight shaft is shared by many poses)
        side = np.linspace(0.0, 1.0, s.side_samples)
        bend_start = qs[:, 0] / length
        idx = np.clip(np.round((bend_start[:, None] + (1 - bend_start[:, None]) * side)
                               * (K - 1)).astype(int), 0, K - 1)
        rows = np.arange(len(qs))[:, None]
        c, nrm, rch = uv[rows, idx], normal[rows, idx], reach[rows, idx]
        edge = s.edge_fraction * half[rows, idx][..., None]
        sides = np.concatenate([c + rch * nrm, c - rch * nrm], axis=1)
        sides_ok = np.tile((ok & ok_ahead & np.isfinite(half))[rows, idx], (1, 2))
        inner = np.concatenate([uv, c + edge * nrm, c - edge * nrm], axis=1)
        inner_ok = np.concatenate([ok, sides_ok], axis=1)
        # past the end: from the end's centre along the distal part's image direction (a
        # distal part seen end-on has none: no end to see)
        steps = reach[:, -1] + half[:, -1:] * np.asarray(s.beyond_radii)  # (N, n)
        past = uv[:, -1][:, None, :] + steps[..., None] * t[:, -1][:, None, :]
        foreshortened = np.linalg.norm(ahead[:, -1] - uv[:, -1], axis=-1) < _END_ON_PX
        past_ok = np.repeat((ok[:, -1] & ok_ahead[:, -1] & ~foreshortened)[:, None],
                            len(s.beyond_radii), axis=1)
        out = np.concatenate([sides, past], axis=1)
        out_ok = np.concatenate([sides_ok, past_ok], axis=1)
        return inner, inner_ok & self._within(inner), out, out_ok & self._within(out)

    def _within(self, uv: np.ndarray) -> np.ndarray:
        w, h = self.camera.intrinsics.width_px, self.camera.intrinsics.height_px
        with np.errstate(invalid="ignore"):
            return (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & \
                (uv[..., 1] <= h - 1)

    def _half_px(self, P: np.ndarray) -> np.ndarray:
        """The tube's half-width in pixels at points ``P`` (..., 3) mm."""
        _, J, ok = self.camera.project_jacobian(P)
        with np.errstate(invalid="ignore"):  # NaN where a point does not project
            scale = np.sqrt(np.abs(np.linalg.det(J[..., :2])))
        return np.where(ok, scale * 0.5 * self.model.geometry.diameter_mm, np.nan)

    def _gap(self, half_px):
        return np.maximum(self.settings.gap_fraction * half_px, self.settings.min_gap_px)


def _sample(image: np.ndarray, uv: np.ndarray, nearest: bool = False) -> np.ndarray:
    """``image`` (H, W) at the pixels ``uv`` (N, K, 2), bilinear (or nearest); 0 outside
    the image or at NaN."""
    n = int(np.prod(uv.shape[:-1]))
    width = min(n, _MAP_WIDTH)  # remap's maps must be narrower than 32767
    rows = -(-n // width) if n else 0
    maps = np.full((2, rows * width), -10.0, np.float32)
    maps[:, :n] = np.nan_to_num(uv.reshape(-1, 2).T, nan=-10.0)
    if not n:
        return np.zeros(uv.shape[:-1], np.float32)
    src = image if image.dtype == np.float32 else image.astype(np.float32)
    v = cv2.remap(src, maps[0].reshape(rows, width), maps[1].reshape(rows, width),
                  cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return v.reshape(-1)[:n].reshape(uv.shape[:-1])


_MAP_WIDTH = 4096
# the distal part's last half millimetre shorter than this in the image: seen end-on
_END_ON_PX = 0.5
