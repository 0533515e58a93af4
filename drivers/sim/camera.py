"""The simulated endoscope camera: images of the true instrument shapes, with ground truth.

What it draws, per frame:

- tissue: a static pink-red background of smooth noise and vessels, lit by the light at the
  camera (inverse-square fall-off on a lumen-shaped surface, darker in the middle), with wet
  specular glints, vignetting and the lens blur, all baked once per seed;
- each instrument: a tube along its true centreline (`TrueShape`), its surface sampled in
  rings and projected through the configured camera model (the fisheye included), every
  camera-facing facet shaded by Lambert plus Blinn-Phong with the light at the camera and
  inverse-square fall-off: a metallic shaft with specular glare, coloured ring bands at A, B,
  C; facets of both instruments drawn far to near, so a crossing occludes correctly;
- motion blur along the image motion of a fast instrument, lens blur, sensor noise.

Every frame comes with its truth: true q, A, B, C in C0 and in pixels, and each marker's
visibility (at least half of its band's camera-facing surface in the image and hidden
neither by the other instrument nor by its own tube where it bends away).
Deterministic per seed and frame index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from estimator.camera import CameraModel
from estimator.markers import MarkerSet
from estimator.tube import arc_samples, ring_basis, tube_facets

from .shape import TrueShape

__all__ = ["FPS", "EndoscopeRenderer", "InstrumentTruth", "RenderSettings"]

FPS = 30.0  # the simulated endoscope camera's frame rate


@dataclass(frozen=True)
class RenderSettings:
    """Optics and sensor of the simulated endoscope; units in the names."""

    exposure: float = 1.2
    light_reference_mm: float = 20.0  # irradiance 1 at this distance
    tissue_gain: float = 0.45
    tone: float = 1.5  # filmic response 1 - exp(-tone x): bright, never a flat clip
    gamma: float = 2.2  # output encoding, as a video camera's
    metal_albedo: float = 0.42
    metal_specular: float = 1.1
    metal_shininess: float = 24.0
    marker_specular: float = 0.08
    marker_shininess: float = 8.0
    tissue_distance_mm: float = 28.0  # at the image edge; the lumen recedes in the middle
    vignetting: float = 0.45
    blur_sigma_px: float = 0.7
    noise_sigma: float = 2.0  # grey levels
    motion_blur_threshold_px: float = 4.0  # tip motion per frame that starts to smear
    shutter_fraction: float = 0.5  # exposure time over the frame period
    facets: int = 20
    ring_spacing_mm: float = 0.6
    markers: bool = True
    # the tissue: its BGR albedo, the strength of its texture, its vessels and wet glints
    tissue_bgr: tuple[float, float, float] = (0.36, 0.42, 0.86)
    texture: float = 1.0
    vessels: int = 18
    glints: int = 10
    jpeg_quality: int = 0  # each frame JPEG-compressed at this quality (1-100); 0: not


@dataclass(frozen=True, eq=False)
class InstrumentTruth:
    """Ground truth of one instrument in one frame."""

    name: str
    q: np.ndarray  # (3,)
    p_cam_points: np.ndarray  # A, B, C in C0, (3, 3) mm
    pixels: np.ndarray  # (3, 2), NaN where not in front of the camera
    visible: np.ndarray | None  # (3,) bool; None when the render was asked not to test it


class EndoscopeRenderer:
    """Renders frames of a fixed camera and instruments; ``render(qs, index)``."""

    def __init__(self, camera: CameraModel, shapes: list[TrueShape], markers: list[MarkerSet],
                 settings: RenderSettings = RenderSettings(), seed: int = 0) -> None:
        """``markers``: the bands of each instrument, in the order of ``shapes``."""
        self.camera = camera
        self.shapes = shapes
        self.markers = markers
        self.settings = settings
        self.seed = seed
        self.size = (camera.height_px, camera.width_px)
        rng = np.random.default_rng(seed)
        self._rays = self._pixel_rays()
        self.background = self._tissue(rng)
        pad = 64
        noise = rng.normal(0.0, settings.noise_sigma, (self.size[0] + pad, self.size[1] + pad, 3))
        self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
        self._basis = ring_basis(settings.facets)
        self._previous_tips: list[np.ndarray | None] = [None] * len(shapes)
        self._label = np.zeros(self.size, np.uint8)

    # -- the static part: tissue, light fall-off, vignetting -----------------------------------
    def _pixel_rays(self) -> np.ndarray:
        h, w = self.size
        grid = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1)
        n, ok = self.camera.undistort(grid.reshape(-1, 2))
        n = np.where(ok[:, None], n, 0.0).reshape(h, w, 2)
        rays = np.concatenate([n, np.ones((h, w, 1))], axis=-1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def _smooth_noise(self, rng, scale_px: float) -> np.ndarray:
        h, w = self.size
        small = rng.normal(size=(max(2, int(h / scale_px)), max(2, int(w / scale_px))))
        field = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        return field / (field.std() + 1e-9)

    def _tissue(self, rng) -> np.ndarray:
        s = self.settings
        h, w = self.size
        cos_field = self._rays[..., 2]
        # a lumen: the wall is near at the image edge and recedes toward the middle
        r = np.hypot(*(np.mgrid[0:h, 0:w] - np.array([h, w])[:, None, None] / 2)) / (0.5 * w)
        depth = s.tissue_distance_mm * (1.0 + 1.2 * np.exp(-(r / 0.45) ** 2))
        irradiance = s.tissue_gain * s.exposure * (s.light_reference_mm / depth) ** 2 \
            * cos_field
        texture = 0.5 * self._smooth_noise(rng, 40) + 0.25 * self._smooth_noise(rng, 10)
        base = np.array(s.tissue_bgr)  # BGR albedo, by default pink-red mucosa
        albedo = base[None, None, :] * (1.0 + 0.12 * s.texture * texture[..., None])
        albedo[..., 1] *= 1.0 + 0.08 * self._smooth_noise(rng, 25)
        vessels = np.zeros((h, w), np.float32)
        for _ in range(s.vessels):
            point = rng.uniform([0, 0], [w, h])
            heading = rng.uniform(0, 2 * np.pi)
            pts = []
            for _ in range(60):
                heading += rng.normal(0, 0.25)
                point = point + 6.0 * np.array([np.cos(heading), np.sin(heading)])
                pts.append(point.copy())
            cv2.polylines(vessels, [np.array(pts, np.int32)], False, float(rng.uniform(0.3, 0.8)),
                          int(rng.integers(1, 4)), cv2.LINE_AA)
        vessels = cv2.GaussianBlur(vessels, (0, 0), 1.2)
        albedo *= (1.0 - 0.45 * vessels[..., None]) * np.array([0.9, 0.75, 1.0])[None, None] ** \
            vessels[..., None]
        image = albedo * irradiance[..., None]  # linear radiance
        glints = np.zeros((h, w), np.float32)
        for _ in range(s.glints):  # wet mucosa: small specular glints
            c = rng.uniform([0, 0], [w, h]).astype(int)
            cv2.ellipse(glints, tuple(int(v) for v in c), (int(rng.integers(2, 7)),
                        int(rng.integers(1, 4))), float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        glints = cv2.GaussianBlur(glints, (0, 0), 1.5) * irradiance.astype(np.float32)
        image += 2.0 * glints[..., None]
        image *= self._vignette()[..., None]
        image = 255.0 * (1.0 - np.exp(-s.tone * image)) ** (1.0 / s.gamma)
        image = cv2.GaussianBlur(image.astype(np.float32), (0, 0), s.blur_sigma_px)
        return np.clip(image, 0, 255).astype(np.uint8)

    def _vignette(self) -> np.ndarray:
        return 1.0 - self.settings.vignetting * (1.0 - self._rays[..., 2] ** 4)

    # -- per frame ---------------------------------------------------------------------------
    def _arc_samples(self, shape: TrueShape, q: np.ndarray,
                     markers: MarkerSet) -> tuple[np.ndarray, np.ndarray]:
        g = shape.geometry
        centres = shape.marker_arc_lengths(q) if self.settings.markers else []
        return arc_samples(float(q[0]), g.bending_length_mm, g.distal_length_mm, centres,
                           markers.width_mm, self.settings.ring_spacing_mm)

    def _facets(self, shape: TrueShape, q: np.ndarray, inst: int):
        """Camera-facing quads of one instrument: (depth, pixel corners x16, BGR, label code,
        material, facet centre, distal flag) arrays. Label code = 4 x instrument + material
        + 1, so a band hidden by its own tube counts as hidden too."""
        markers = self.markers[inst]
        arc, material = self._arc_samples(shape, q, markers)
        P, R = shape.centreline(q, arc)
        f = tube_facets(self.camera, P, R, 0.5 * shape.geometry.diameter_mm, self._basis)
        mat = material[f.segment]
        colour = self._shade(f.ndv, f.dist, f.centre[:, 2] / f.dist, mat, markers)
        distal = 0.5 * (arc[f.segment + 1] + arc[f.segment]) > float(q[0])
        codes = (4 * inst + mat + 1).astype(np.uint8)
        return (f.dist, np.round(f.corners * 16).astype(np.int32), colour, codes, mat,
                f.centre, distal)

    def _shade(self, ndv, dist, cos_axis, material, markers: MarkerSet) -> np.ndarray:
        s = self.settings
        irradiance = s.exposure * (s.light_reference_mm / dist) ** 2
        irradiance = irradiance * (1.0 - s.vignetting * (1.0 - cos_axis ** 4))
        albedo = np.empty(ndv.shape + (3,))
        albedo[:] = s.metal_albedo
        ks = np.full(ndv.shape, s.metal_specular)
        shininess = np.full(ndv.shape, s.metal_shininess)
        for k, marker in enumerate(markers.markers):
            m = material == k + 1
            albedo[m] = np.asarray(marker.color_bgr) / 255.0
            ks[m] = s.marker_specular
            shininess[m] = s.marker_shininess
        ndv = np.maximum(ndv, 0.0)  # back-facing facets are dropped by the caller
        diffuse = albedo * (irradiance * ndv)[..., None]
        specular = (ks * irradiance * ndv ** shininess)[..., None]
        return 255.0 * (1.0 - np.exp(-s.tone * (diffuse + specular))) ** (1.0 / s.gamma)

    def render(self, qs: list[np.ndarray], index: int, at_rest: bool = False,
               visibility: bool = True) -> tuple[np.ndarray, list[InstrumentTruth]]:
        """The frame (H, W, 3) uint8 BGR and the truth of each instrument at joints ``qs``.
        Motion blur follows each tip's motion since the previous frame, unless the frame is
        a still taken ``at_rest`` (as a calibration's are). ``visibility`` False skips the
        markers' visibility test (a second drawing of every facet, into a label image):
        ``visible`` is None then, the frame itself the same."""
        if at_rest:
            self._previous_tips = [None] * len(self.shapes)
        frame = self.background.copy()
        label = self._label
        if visibility:
            label[:] = 0
        parts = [self._facets(shape, q, k) for k, (shape, q) in enumerate(zip(
            self.shapes, qs, strict=True))]
        depth = np.concatenate([p[0] for p in parts])
        corners = np.concatenate([p[1] for p in parts])
        colours = np.concatenate([p[2] for p in parts]).tolist()
        labels = np.concatenate([p[3] for p in parts]).tolist()
        order = np.argsort(-depth, kind="stable").tolist()  # far to near: painter's algorithm
        for i in order:
            cv2.fillConvexPoly(frame, corners[i], colours[i], cv2.LINE_8, 4)
            if visibility:
                cv2.fillConvexPoly(label, corners[i], labels[i], cv2.LINE_8, 4)
        truths = [self._truth(shape, q, k, part, label if visibility else None)
                  for k, (shape, q, part) in enumerate(zip(self.shapes, qs, parts, strict=True))]
        self._post(frame, parts, truths, index)
        if self.settings.jpeg_quality:  # the stream's compression
            ok, data = cv2.imencode(".jpg", frame,
                                    [cv2.IMWRITE_JPEG_QUALITY, self.settings.jpeg_quality])
            frame = cv2.imdecode(data, cv2.IMREAD_COLOR) if ok else frame
        return frame, truths

    def _truth(self, shape, q, k, part, label) -> InstrumentTruth:
        points = shape.points(q)
        pixels, valid = self.camera.project(points)
        visible = None if label is None else np.zeros(3, bool)
        if self.settings.markers and label is not None:
            _, _, _, _, material, centre, _ = part
            h, w = self.size
            for m in range(3):
                band = centre[material == m + 1]
                if not valid[m] or band.size == 0:
                    continue
                uv, ok = self.camera.project(band)
                uv = np.round(uv[ok]).astype(int)
                inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
                seen = np.zeros(len(uv), bool)
                seen[inside] = label[uv[inside, 1], uv[inside, 0]] == 4 * k + m + 2
                visible[m] = seen.mean() >= 0.5 if len(uv) else False
        return InstrumentTruth(shape.geometry.name, np.asarray(q, float).copy(), points,
                               pixels, visible)

    def _post(self, frame, parts, truths, index) -> None:
        s = self.settings
        h, w = self.size
        for k, (part, truth) in enumerate(zip(parts, truths, strict=True)):
            corners = part[1]
            tip = truth.pixels[2]
            prev = self._previous_tips[k]
            self._previous_tips[k] = tip
            if corners.size == 0:
                continue
            moving = prev is not None and np.all(np.isfinite(tip)) and np.all(np.isfinite(prev))
            motion = s.shutter_fraction * (tip - prev) if moving else np.zeros(2)
            length = float(np.hypot(*motion))
            if length > s.shutter_fraction * s.motion_blur_threshold_px and part[6].any():
                # the bend and the distal part move; the shaft slides along itself
                self._blur_region(frame, corners[part[6]], motion, length)
            xy = corners.reshape(-1, 2) / 16.0
            x0, y0 = np.clip(np.floor(xy.min(0)).astype(int) - 8, 0, [w, h])
            x1, y1 = np.clip(np.ceil(xy.max(0)).astype(int) + 8, 0, [w, h])
            if x1 <= x0 or y1 <= y0:
                continue
            roi = frame[y0:y1, x0:x1]
            cv2.GaussianBlur(roi, (3, 3), s.blur_sigma_px, dst=roi)
        rng = np.random.default_rng((self.seed, index))
        dy, dx = rng.integers(0, 64, 2)
        ey, ex = rng.integers(0, 64, 2)
        cv2.add(frame, self._noise_pos[dy:dy + h, dx:dx + w], dst=frame)
        cv2.subtract(frame, self._noise_neg[ey:ey + h, ex:ex + w], dst=frame)


    def _blur_region(self, frame, corners, motion, length) -> None:
        h, w = self.size
        pad = int(math.ceil(length)) + 4
        xy = corners.reshape(-1, 2) / 16.0
        x0, y0 = np.clip(np.floor(xy.min(0)).astype(int) - pad, 0, [w, h])
        x1, y1 = np.clip(np.ceil(xy.max(0)).astype(int) + pad, 0, [w, h])
        if x1 > x0 and y1 > y0:
            roi = frame[y0:y1, x0:x1]
            roi[:] = _motion_blur(roi, motion, length)


def _motion_blur(roi: np.ndarray, motion: np.ndarray, length: float) -> np.ndarray:
    n = int(min(25, math.ceil(length)))
    kernel = np.zeros((2 * n + 1, 2 * n + 1), np.float32)
    d = motion / length
    for t in np.linspace(-0.5, 0.5, 2 * n + 1):
        x, y = n + t * d[0] * n, n + t * d[1] * n
        kernel[int(round(y)), int(round(x))] += 1.0
    kernel /= kernel.sum()
    return cv2.filter2D(roi, -1, kernel, borderType=cv2.BORDER_REPLICATE)
