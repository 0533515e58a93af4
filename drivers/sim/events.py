"""The hard events of an endoscope sequence, one of each every 8 s (`SCHEDULE`), drawn over
the rendered frames (`HardEvents.apply`) or steering the motion (`HardEvents.steer`):

- ``crossing``: an instrument that is not in the config (grey, with bands of the same
  colours) pushed across the view in front of the others;
- ``flap``: a tissue flap sliding over instrument 0's band B;
- ``out_of_view``: one instrument (the first, then the next, period by period) pulled back
  and bent fully until its tip leaves the view, held there, and brought back. The
  project's fisheye sees nearly the whole workspace the joint limits allow: only poses
  near the least insertion with the bend at its limit take the tip out of the image (14 of
  19,008 poses over the limits), and this is where the event takes it. With a camera that
  sees the whole workspace the event moves nothing (it finds no pose);
- ``glare``: specular spots with the bands' hues beside the instruments;
- ``shake``: strong motion blur of the whole frame, on a stretch and on 3 % of the other
  frames.

A band covered by the crossing instrument or the flap, or out of the image, is no longer
visible in the truth; the estimator is never told of any event.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

__all__ = ["PERIOD_FRAMES", "SCHEDULE", "HardEvents"]

PERIOD_FRAMES = 240  # one of each every 8 s at 30 fps
# (event, first frame, frames) within each period
SCHEDULE = (("crossing", 10, 40), ("flap", 60, 40), ("out_of_view", 104, 54), ("glare", 160, 40),
            ("shake", 210, 8))
SHAKE_SHARE = 0.03  # of the other frames, shaken too
# out of view: taken there over the first third of the event, held, brought back over the
# last third; the pose the least insertion plus this, the bend this short of its limit
OUT_INSERTION_MM, OUT_BEND_MARGIN_RAD = 1.0, 0.05
OUT_MIN_PX = 10.0  # the tip this far beyond the image's edge, or no pose is out of view


class HardEvents:
    """The events of a sequence of ``frames`` frames, seeded."""

    def __init__(self, frames: int, seed: int, band_colours: list[tuple[int, int, int]],
                 size: tuple[int, int]) -> None:
        """``band_colours``: BGR of the bands A, B, C; ``size``: (height, width)."""
        self.frames = frames
        self.rng = np.random.default_rng((seed, 0xE7E7))
        self.colours = band_colours
        self.size = size
        self.shaken = self.rng.uniform(size=frames) < SHAKE_SHARE
        # the crossing instrument's tip: from beyond one side to three quarters across
        h, w = size
        side = self.rng.uniform(0.3, 0.7)
        self._crossing = (np.array([-0.1 * w, side * h]), np.array([0.75 * w, (1 - side) * h]))

    def active(self, k: int) -> list[str]:
        """The events under way in frame ``k``."""
        t = k % PERIOD_FRAMES
        out = [name for name, start, n in SCHEDULE if start <= t < start + n]
        if self.shaken[k % self.frames] and "shake" not in out:
            out.append("shake")
        return out

    def _phase(self, k: int, name: str) -> float:
        """How far event ``name`` has run in frame ``k``, in [0, 1)."""
        start, n = next((s, n) for e, s, n in SCHEDULE if e == name)
        return ((k % PERIOD_FRAMES) - start) / n

    # -- the motion ------------------------------------------------------------------------
    def steer(self, q_true: list[np.ndarray], q_encoder: list[np.ndarray], models: list,
              camera) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The joints (per instrument, (frames, 3)) and the encoders' readings with each
        ``out_of_view`` window's instrument taken to `out_of_view_pose` and back (the
        encoders keep their error from the truth). ``models``: `estimator.InstrumentModel`
        per instrument; ``camera``: the world's (`estimator.camera.CameraModel`)."""
        q_true = [np.array(q, float) for q in q_true]
        q_encoder = [np.array(q, float) for q in q_encoder]
        start, n = next((s, n) for e, s, n in SCHEDULE if e == "out_of_view")
        poses = [out_of_view_pose(m, camera) for m in models]
        for period, first in enumerate(range(start, self.frames, PERIOD_FRAMES)):
            i = period % len(models)
            if poses[i] is None:
                continue
            q, qe = q_true[i], q_encoder[i]
            here = q[first]
            # of the two branches that bend the same way, the nearer; the roll turns within
            # its limits, never across them (the shorter way round could leave them)
            target = min(poses[i], key=lambda p: abs(p[1] - here[1]) + abs(p[2] - here[2]))
            for k in range(first, min(first + n, self.frames)):
                s = _ramp((k - first) / n)
                step = s * (target - q[k])
                qe[k] += step
                q[k] += step
        return q_true, q_encoder

    # -- the image -------------------------------------------------------------------------
    def apply(self, image: np.ndarray, truths: list, k: int) -> tuple[np.ndarray, list]:
        """Frame ``k`` with its events drawn, and the truths with the bands they cover no
        longer visible (``truths``: `drivers.sim.camera.InstrumentTruth`)."""
        events = self.active(k)
        if not events:
            return image, truths
        image = image.copy()
        cover = np.zeros(self.size, np.uint8)
        if "crossing" in events:
            self._draw_crossing(image, cover, self._phase(k, "crossing"))
        if "flap" in events and truths and truths[0].visible is not None:
            self._draw_flap(image, cover, truths[0].pixels[1], self._phase(k, "flap"))
        if "glare" in events:
            self._draw_glare(image, truths, k)
        if "shake" in events:
            image = self._shake(image, k)
        if cover.any():
            truths = [self._uncover(tr, cover) for tr in truths]
        return image, truths

    def _draw_crossing(self, image, cover, phase: float) -> None:
        h, w = self.size
        start, end = self._crossing
        tip = start + (end - start) * min(1.0, 1.5 * phase)  # pushed in, then held
        back = tip + (start - end) / np.linalg.norm(start - end) * 2.0 * w
        half = 0.035 * w
        d = (tip - back) / np.linalg.norm(tip - back)
        n = np.array([-d[1], d[0]])
        # a shaded tube: bright along its middle, darker to its edges
        for i, f in enumerate(np.linspace(1.0, 0.15, 8)):
            shade = int(200 - 110 * (1 - f))
            pts = np.round(np.array([back, tip]) * 16).astype(np.int32)
            cv2.line(image, tuple(pts[0]), tuple(pts[1]), (shade, shade, shade),
                     max(1, int(2 * half * f)), cv2.LINE_AA, 4)
            if i == 0:
                cv2.line(cover, tuple(pts[0]), tuple(pts[1]), 1, int(2 * half), cv2.LINE_8, 4)
        for j, colour in enumerate(self.colours):  # its bands, the same colours as ours
            c = tip - d * (0.06 * w * (j + 1))
            quad = np.array([c - 0.012 * w * d + half * n, c + 0.012 * w * d + half * n,
                             c + 0.012 * w * d - half * n, c - 0.012 * w * d - half * n])
            cv2.fillConvexPoly(image, np.round(quad).astype(np.int32),
                               tuple(int(x) for x in colour), cv2.LINE_AA)

    def _draw_flap(self, image, cover, band_px, phase: float) -> None:
        if not np.all(np.isfinite(band_px)):
            return
        h, w = self.size
        # a fold of tissue sliding in from above the band, then back
        a = math.sin(math.pi * phase)
        centre = band_px + np.array([0.0, -60.0 * (1 - a)])
        axes = (int(0.06 * w), int(0.045 * w))
        mask = np.zeros(self.size, np.uint8)
        cv2.ellipse(mask, tuple(int(v) for v in centre), axes, 20.0, 0, 360, 1, -1)
        tissue = cv2.GaussianBlur(image, (0, 0), 6.0)  # the surrounding mucosa, smoothed
        tissue = (0.8 * tissue.astype(np.float32)
                  + 0.2 * np.array([60, 70, 170], np.float32)).astype(np.uint8)
        image[mask > 0] = tissue[mask > 0]
        cover |= mask

    def _draw_glare(self, image, truths, k: int) -> None:
        rng = np.random.default_rng((k, 0x61A2))
        for tr in truths:
            for m in range(3):
                p = tr.pixels[m]
                if not np.all(np.isfinite(p)):
                    continue
                spot = p + rng.uniform(25.0, 60.0) * np.array(
                    [math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
                colour = tuple(int(x) for x in self.colours[int(rng.integers(3))])
                r = int(rng.integers(4, 9))
                cv2.ellipse(image, tuple(int(v) for v in spot), (r, max(2, r // 2)),
                            float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
                cv2.circle(image, tuple(int(v) for v in spot), max(1, r // 3),
                           (255, 255, 255), -1, cv2.LINE_AA)

    def _shake(self, image, k: int) -> np.ndarray:
        rng = np.random.default_rng((k, 0x5A4E))
        length = int(rng.integers(12, 25))
        angle = rng.uniform(0, math.pi)
        kernel = np.zeros((2 * length + 1, 2 * length + 1), np.float32)
        for t in np.linspace(-1, 1, 4 * length + 1):
            kernel[int(round(length + t * length * math.sin(angle))),
                   int(round(length + t * length * math.cos(angle)))] = 1.0
        return cv2.filter2D(image, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REPLICATE)

    def _uncover(self, truth, cover):
        if truth.visible is None:
            return truth
        h, w = self.size
        visible = truth.visible.copy()
        for m in range(3):
            u, v = truth.pixels[m]
            if np.isfinite(u) and 0 <= u < w and 0 <= v < h and cover[int(v), int(u)]:
                visible[m] = False
        return replace(truth, visible=visible)


def out_of_view_pose(model, camera) -> tuple[np.ndarray, np.ndarray] | None:
    """The pose within ``model``'s limits whose tip (C) lies farthest beyond the edge of
    ``camera``'s image, at `OUT_INSERTION_MM` past the least insertion and the bend
    `OUT_BEND_MARGIN_RAD` short of its limit, on both branches ((q2, q3) and
    (q2 + pi, -q3)); None when no such pose takes it `OUT_MIN_PX` beyond the edge."""
    lo, hi = model.limits.lower, model.limits.upper
    w, h = camera.width_px, camera.height_px
    best, pose = OUT_MIN_PX, None
    for roll in np.linspace(-math.pi, math.pi, 360, endpoint=False):
        for bend in (hi[2] - OUT_BEND_MARGIN_RAD, lo[2] + OUT_BEND_MARGIN_RAD):
            q = np.array([lo[0] + OUT_INSERTION_MM, roll, bend])
            uv, ok = camera.project(model.points(q))
            u, v = uv[2]
            beyond = max(-u, u - (w - 1), -v, v - (h - 1)) if ok[2] else -math.inf
            if beyond > best:
                best, pose = beyond, q
    if pose is None:
        return None
    return pose, np.array([pose[0], _wrap(pose[1] + math.pi), -pose[2]])


def _ramp(x: float) -> float:
    """0 to 1 over the first third of [0, 1) (smoothly), 1, back to 0 over the last."""
    a = min(1.0, max(0.0, min(x, 1.0 - x) * 3.0))
    return a * a * (3.0 - 2.0 * a)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
