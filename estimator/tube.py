"""The instrument's surface as camera-facing facets: what the renderer draws and what the
detector predicts the camera sees of each marker band.

The tube of radius r around a centreline (positions and frames at arc samples) is cut into
rings of ``facets`` quads; each quad is projected through the camera model. Only quads that
face the camera (normal against the view ray) and project validly are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import CameraModel

__all__ = ["TubeFacets", "arc_samples", "quad_areas", "ring_basis", "tube_facets",
           "visible_labels"]


@dataclass(frozen=True, eq=False)
class TubeFacets:
    """K camera-facing quads: ``corners`` (K, 4, 2) px, ``centre`` (K, 3) and ``normal``
    (K, 3) in C0, ``dist`` (K,) mm from the camera, ``ndv`` (K,) cosine to the view ray,
    ``segment`` (K,) index of the ring segment (arc interval) each belongs to."""

    corners: np.ndarray
    centre: np.ndarray
    normal: np.ndarray
    dist: np.ndarray
    ndv: np.ndarray
    segment: np.ndarray


def ring_basis(facets: int) -> tuple[np.ndarray, np.ndarray]:
    phi = np.linspace(0.0, 2 * np.pi, facets, endpoint=False)
    return np.cos(phi), np.sin(phi)


def tube_facets(camera: CameraModel, positions: np.ndarray, frames: np.ndarray, radius: float,
                basis: tuple[np.ndarray, np.ndarray]) -> TubeFacets:
    """Facets of the tube around ``positions`` (N, 3) with ``frames`` (N, 3, 3) (column 2
    the tangent), ``basis`` from `ring_basis`."""
    cos, sin = basis
    m = cos.size
    normals = (cos[None, :, None] * frames[:, None, :, 0]
               + sin[None, :, None] * frames[:, None, :, 1])
    ring = positions[:, None, :] + radius * normals
    uv, valid = camera.project(ring.reshape(-1, 3))
    uv = uv.reshape(ring.shape[:2] + (2,))
    valid = valid.reshape(ring.shape[:2])
    nxt = np.roll(np.arange(m), -1)
    corners = np.stack([uv[:-1], uv[:-1, nxt], uv[1:, nxt], uv[1:]], axis=2)
    ok = valid[:-1] & valid[:-1][:, nxt] & valid[1:] & valid[1:][:, nxt]
    centre = 0.25 * (ring[:-1] + ring[:-1, nxt] + ring[1:, nxt] + ring[1:])
    normal = normals[:-1] + normals[:-1, nxt] + normals[1:, nxt] + normals[1:]
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    dist = np.linalg.norm(centre, axis=-1)
    ndv = -np.einsum("nmk,nmk->nm", normal, centre) / dist
    sel = np.nonzero(ok & (ndv > 0.0))
    return TubeFacets(corners[sel], centre[sel], normal[sel], dist[sel], ndv[sel], sel[0])


def visible_labels(facets: TubeFacets, codes: np.ndarray, shape: tuple[int, int],
                   scale: float = 1.0, out: np.ndarray | None = None) -> np.ndarray:
    """Painter's-order label image (uint8) of the facets: each pixel holds the code of the
    nearest facet covering it (0 none). ``scale`` < 1 draws at a coarser resolution."""
    h, w = int(np.ceil(shape[0] * scale)), int(np.ceil(shape[1] * scale))
    label = np.zeros((h, w), np.uint8) if out is None else out
    label[:] = 0
    pts = np.round(facets.corners * (16.0 * scale)).astype(np.int32)
    order = np.argsort(-facets.dist, kind="stable")
    fill = cv2.fillConvexPoly
    for quad, code in zip(list(pts[order]), np.asarray(codes)[order].tolist(), strict=True):
        fill(label, quad, code, cv2.LINE_8, 4)  # no numpy indexing per facet
    return label


def arc_samples(q1: float, bending_length: float, distal_length: float, band_centres,
                band_width: float, spacing: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """Arc lengths of the rings (coarse on the straight shaft, ``spacing`` beyond, with every
    band edge among them) and each segment's material: 0 bare tube, k for the band around
    ``band_centres[k - 1]``."""
    end = q1 + bending_length + distal_length
    shaft = np.linspace(0.0, q1, max(2, int(q1 / 2.0) + 1))
    rest = np.arange(q1, end, spacing)
    centres = np.asarray(band_centres, dtype=float)
    half = 0.5 * band_width
    edges = np.concatenate([centres - half, centres + half]) if centres.size else \
        np.empty(0)
    arc = np.unique(np.clip(np.concatenate([shaft, rest, [end], edges]), 0.0, end))
    mid = 0.5 * (arc[1:] + arc[:-1])
    material = np.zeros(mid.size, np.int32)
    for k, c in enumerate(centres):
        material[np.abs(mid - c) < half] = k + 1
    return arc, material


def quad_areas(corners: np.ndarray) -> np.ndarray:
    """Image areas (K,) of quads (K, 4, 2), shoelace formula."""
    x, y = corners[..., 0], corners[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=1) - np.roll(x, -1, axis=1) * y, axis=1))
