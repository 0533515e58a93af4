"""Symmetric 3x3 matrices as their 6 upper entries ``(a00, a01, a02, a11, a12, a22)``, in
plain floats: for the per-frame paths, where numpy's per-call overhead on 3x3 arrays costs
more than the arithmetic."""

from __future__ import annotations

import numpy as np

__all__ = ["adjugate", "inverse", "inverse_psd", "matvec", "newton_decrement", "solve_damped"]


def adjugate(a) -> tuple[tuple[float, float, float, float, float, float], float]:
    """The adjugate (the cofactors, symmetric too) and the determinant of ``a``."""
    a00, a01, a02, a11, a12, a22 = a
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    return (c00, c01, c02, c11, c12, c22), a00 * c00 + a01 * c01 + a02 * c02


def inverse(a):
    """The inverse of a positive definite ``a``, or None when its determinant is not
    positive."""
    c, det = adjugate(a)
    if not det > 0.0:
        return None
    f = 1.0 / det
    return (c[0] * f, c[1] * f, c[2] * f, c[3] * f, c[4] * f, c[5] * f)


def matvec(a, x) -> tuple[float, float, float]:
    """``a @ x`` for a vector ``x`` of 3."""
    a00, a01, a02, a11, a12, a22 = a
    x0, x1, x2 = x
    return (a00 * x0 + a01 * x1 + a02 * x2, a01 * x0 + a11 * x1 + a12 * x2,
            a02 * x0 + a12 * x1 + a22 * x2)


def solve_damped(A, g, mu):
    """Solve ``(A + mu diag(A)) x = g`` for the symmetric 3x3 A given by its upper entries."""
    a00, a01, a02, a11, a12, a22 = A
    f = 1.0 + mu
    adj, det = adjugate((a00 * f + 1e-12, a01, a02, a11 * f + 1e-12, a12, a22 * f + 1e-12))
    x0, x1, x2 = matvec(adj, g)
    return x0 / det, x1 / det, x2 / det


def newton_decrement(A, g) -> float:
    x = solve_damped(A, g, 0.0)
    return x[0] * g[0] + x[1] * g[1] + x[2] * g[2]


def inverse_psd(A, null_variance: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive semi-definite 3x3 information matrix, given by its
    6 upper entries (00, 01, 02, 11, 12, 22).

    A singular information is expected: roll is unobservable when the instrument is straight
    and no prior is given. A direction without information gets the variance of the joint
    range (``null_variance``, per joint) instead of a spurious zero or infinity, so the
    covariance stays honest and finite; the tip covariance hardly sees it, since the tip does
    not move with roll there.
    """
    a00, a01, a02, a11, a12, a22 = A
    (c00, c01, c02, c11, c12, c22), det = adjugate(A)
    # regular when the determinant of the correlation matrix (det over the diagonal's
    # product: free of the joints' units) is clear of rounding; an information of rank 2
    # leaves some 1e-16 there
    if a00 > 0 and a11 > 0 and a22 > 0 and det > 1e-12 * a00 * a11 * a22:
        # by cofactors: what np.linalg.inv gives, without its overhead
        return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det
    A = np.array([[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]])
    w, V = np.linalg.eigh(A)
    null = w <= 1e-10 * max(float(w[-1]), 1e-300)
    inv_w = np.where(null, 0.0, 1.0 / np.where(null, 1.0, w))
    Vn = V[:, null]
    var = float(np.max(Vn.T**2 @ null_variance)) if Vn.size else 0.0
    return (V * inv_w) @ V.T + var * (Vn @ Vn.T)
