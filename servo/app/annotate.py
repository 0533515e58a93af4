"""The annotated view of a frame: what the estimator found, drawn over it."""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = ["annotate"]


def annotate(image: np.ndarray, pipeline, estimates,
             targets: list | None = None) -> np.ndarray:
    """Detections (circles), the fitted model (its projected centreline, green when valid,
    red when not), the tip's 2-sigma uncertainty ellipse, and each teleop target in C0
    (magenta cross) when given."""
    out = image.copy()
    cam = pipeline.camera
    for target in targets or []:
        if target is None or not np.all(np.isfinite(target)):
            continue
        uv, ok = cam.project(np.asarray(target, float)[None])
        if ok[0] and cam.in_image(uv)[0]:
            cv2.drawMarker(out, tuple(int(v) for v in np.round(uv[0])), (255, 0, 255),
                           cv2.MARKER_CROSS, 14, 2, cv2.LINE_AA)
    for model, det, e in zip(pipeline.models, pipeline.last_detections, estimates, strict=True):
        colour = (80, 255, 80) if e.valid else (60, 60, 255)
        s = np.linspace(0, model.total_length_mm(e.q), 60)
        uv, ok = cam.project(model.centreline(e.q, s)[0])
        pts = np.round(uv[ok]).astype(np.int32)
        if len(pts) > 1:
            cv2.polylines(out, [pts], False, colour, 1, cv2.LINE_AA)
        for p in det.pixels:
            if np.all(np.isfinite(p)):
                cv2.circle(out, tuple(int(v) for v in np.round(p)), 4, (255, 255, 255), 1,
                           cv2.LINE_AA)
        uv, J, ok = cam.project_jacobian(e.p_cam_tip[None])
        if ok[0]:
            cov = J[0] @ e.cov_tip @ J[0].T
            w, V = np.linalg.eigh(cov)
            axes = tuple(int(max(1, round(2 * math.sqrt(max(x, 0))))) for x in w[::-1])
            angle = math.degrees(math.atan2(V[1, 1], V[0, 1]))
            cv2.ellipse(out, tuple(int(v) for v in np.round(uv[0])), axes, angle, 0, 360,
                        colour, 1, cv2.LINE_AA)
    return out
