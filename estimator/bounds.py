"""Cramer-Rao bounds of the tip estimate from pixel measurements of A, B, C.

For independent isotropic pixel noise sigma_i on point i, the Fisher information of q is
``F = sum_i G_i^T G_i / sigma_i^2`` with ``G_i = d uv_i / dq`` (2, 3), the camera's pixel
Jacobian times the model's point Jacobian. With a Gaussian prior of information P on q (the
encoder prediction), the Bayesian (van Trees) bound on the error covariance is
``(F + P)^-1``; the tip's is ``J_tip (F + P)^-1 J_tip^T``. Computed here in pixel space,
independently of the tracker's normalised-coordinate formulation.
"""

from __future__ import annotations

import numpy as np

from .camera import CameraModel
from .model import InstrumentModel

__all__ = ["fisher_information", "tip_covariance_bound"]


def fisher_information(model: InstrumentModel, camera: CameraModel, q: np.ndarray,
                       sigma_px: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Fisher information (3, 3) of q from the visible points (mask (3,)), sigma (3,) px."""
    P, J = model.points_and_jacobian(q)
    _, J_px, valid = camera.project_jacobian(P)
    F = np.zeros((3, 3))
    for i in np.nonzero(np.asarray(visible) & valid)[0]:
        G = J_px[i] @ J[3 * i:3 * i + 3]
        F += G.T @ G / float(sigma_px[i]) ** 2
    return F


def tip_covariance_bound(model: InstrumentModel, camera: CameraModel, q: np.ndarray,
                         sigma_px: np.ndarray, visible: np.ndarray,
                         prior_information: np.ndarray | None = None) -> np.ndarray:
    """Lower bound (3, 3) mm^2 on the covariance of any unbiased tip estimate at q
    (Bayesian bound when ``prior_information`` (3, 3) is given). Uses a pseudo-inverse where
    the information is singular, which is exact for the tip: it does not move along the
    unobservable roll of a straight instrument."""
    F = fisher_information(model, camera, q, sigma_px, visible)
    if prior_information is not None:
        F = F + prior_information
    J_tip = model.tip_jacobian(q)
    return J_tip @ np.linalg.pinv(F, rcond=1e-12, hermitian=True) @ J_tip.T
