"""Rigid-body transforms and twists: the one convention of the package.

Conventions (used everywhere in endoservo):

- ``T_a_b`` : array, shape (4, 4) -- the pose of frame b in frame a, so that a point's
  homogeneous coordinates transform as ``p_a = T_a_b @ p_b``. Chains read right to left:
  ``T_cam_tip = T_cam_exit @ T_exit_tip``. ``R_a_b`` is its (3, 3) rotation, ``p_a_b`` the
  origin of b in a.
- ``p_a_x`` : array, shape (3,) -- point x in frame a, in millimetres.
- A twist is a 6-vector ``(omega, v)``, angular part first, as in Stramigioli & Bruyninckx,
  *Geometry and screw theory for robotics* (2001), which the reference paper's appendix uses.
  The velocity of a point p (coordinates in the twist's frame) moving with the twist is
  ``omega x p + v``.
- ``adjoint(T_a_b)`` maps a twist expressed in b to the same twist expressed in a.

All functions are arrays in, arrays out; nothing here allocates more than its result.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "adjoint",
    "exp_twist",
    "hat",
    "invert",
    "is_rotation",
    "rot_x",
    "rot_y",
    "rot_y_batch",
    "rot_z",
    "rotation_from_euler_xyz",
    "transform",
    "transform_points",
]


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector: ``hat(w) @ x == cross(w, x)``; shape (3, 3)."""
    return np.array(
        [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=float
    )


def rot_x(angle_rad: float) -> np.ndarray:
    """Rotation about x by ``angle_rad``; shape (3, 3)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about y by ``angle_rad`` (turns +z toward +x for a positive angle); (3, 3)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation about z by ``angle_rad``; shape (3, 3)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y_batch(angles_rad: np.ndarray) -> np.ndarray:
    """Rotations about y by each angle (N,); shape (N, 3, 3)."""
    c, s = np.cos(angles_rad), np.sin(angles_rad)
    R = np.zeros((np.size(angles_rad), 3, 3))
    R[:, 0, 0], R[:, 0, 2] = c, s
    R[:, 1, 1] = 1.0
    R[:, 2, 0], R[:, 2, 2] = -s, c
    return R


def rotation_from_euler_xyz(angles_rad) -> np.ndarray:
    """Intrinsic x-y'-z'' rotation ``Rx(a) @ Ry(b) @ Rz(c)``; shape (3, 3)."""
    a, b, c = angles_rad
    return rot_x(a) @ rot_y(b) @ rot_z(c)


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """True when R is orthonormal with determinant +1 to within ``tol``."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(
        np.max(np.abs(R.T @ R - np.eye(3))) < tol and abs(np.linalg.det(R) - 1.0) < tol
    )


def transform(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Homogeneous transform from rotation R (3, 3) and translation p (3,); shape (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def invert(T_a_b: np.ndarray) -> np.ndarray:
    """``T_b_a`` from ``T_a_b`` without a general matrix inverse; shape (4, 4)."""
    R = T_a_b[:3, :3]
    return transform(R.T, -R.T @ T_a_b[:3, 3])


def transform_points(T_a_b: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Points (..., 3) in frame b to frame a."""
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """Adjoint of ``T_a_b``: twist (omega, v) in b -> the same twist in a; shape (6, 6).

    ``Ad = [[R, 0], [hat(p) R, R]]`` for the (omega, v) ordering (Stramigioli & Bruyninckx
    2001, sec. 2.6).
    """
    R = T_a_b[:3, :3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = hat(T_a_b[:3, 3]) @ R
    return Ad


def _sinc_terms(theta: float) -> tuple[float, float, float]:
    """``sin(t)/t, (1-cos t)/t^2, (t-sin t)/t^3``, exact at t -> 0 by their Taylor series."""
    if abs(theta) < 1e-4:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    s, c = math.sin(theta), math.cos(theta)
    return s / theta, (1.0 - c) / (theta * theta), (theta - s) / (theta**3)


def exp_twist(xi: np.ndarray) -> np.ndarray:
    """Matrix exponential of the twist ``xi = (omega, v)`` (unit time); shape (4, 4).

    Closed form (Rodrigues, and the left Jacobian of SO(3) for the translation), exact in the
    pure-translation limit ``|omega| -> 0``.
    """
    w = np.asarray(xi[:3], dtype=float)
    v = np.asarray(xi[3:], dtype=float)
    theta = math.sqrt(float(w @ w))
    a, b, c = _sinc_terms(theta)
    W = hat(w)
    W2 = W @ W
    R = np.eye(3) + a * W + b * W2
    V = np.eye(3) + b * W + c * W2
    return transform(R, V @ v)
