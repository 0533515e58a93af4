"""Symmetric 3x3 matrices as their 6 upper entries ``(a00, a01, a02, a11, a12, a22)``, in
plain floats: for the per-frame paths, where numpy's per-call overhead on 3x3 arrays costs
more than the arithmetic."""

from __future__ import annotations

__all__ = ["adjugate", "inverse", "matvec"]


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
