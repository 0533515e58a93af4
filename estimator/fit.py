"""The tracker's least-squares terms at one joint vector, in plain floats: whitened
residuals of the seen points, their rows of the Jacobian, the normal equations (with the
encoders' prior). The per-frame arithmetic of `track.Tracker`'s fit."""

from __future__ import annotations

from typing import NamedTuple

from . import sym3
from .camera import MIN_DEPTH_MM
from .model import InstrumentModel

__all__ = ["Evaluation", "Prior", "Vec3", "evaluate", "free_joints"]

Vec3 = tuple[float, float, float]


class Evaluation(NamedTuple):
    """The fit's terms at ``q``, in plain floats: the cost, the normal equations (``A``: the
    6 upper entries of the information ``H^T H`` (+ the prior's), ``g = H^T r`` (+ the
    prior's)), per used point its squared whitened residual ``e2``, its two rows of
    ``H = W d(pi)/dp J`` and its residual ``r = W (n - pi)``, and the model's kinematics at
    ``q`` (``points``, ``columns``)."""

    cost: float
    A: tuple[float, float, float, float, float, float]
    g: Vec3
    e2: list[float]
    H: list[tuple[Vec3, Vec3]]
    r: list[tuple[float, float]]
    columns: list
    points: list
    q: Vec3


class Prior(NamedTuple):
    """A fit's prior: its mean (3,) and its information, the 6 upper entries (00, 01, 02,
    11, 12, 22) of the inverse covariance."""

    mean: tuple[float, float, float]
    info: tuple[float, float, float, float, float, float]


def evaluate(model: InstrumentModel, q, prior: Prior | None, obs,
             kinematics=None) -> Evaluation | None:
    """Cost, normal equations and per-point terms at q, in plain floats (see `Evaluation`).
    ``obs``: each used point as ``(index, normalised x, y, W)`` with ``W`` (row-major 2x2)
    its whitening; ``kinematics``, when given, the model's at q already computed. None when
    a used point is predicted behind the camera."""
    points, columns = kinematics or model.kinematics(q[0], q[1], q[2])
    a00 = a01 = a02 = a11 = a12 = a22 = g0 = g1 = g2 = cost = 0.0
    e2, Hs, rs = [], [], []
    for i, nx, ny, w00, w01, w10, w11 in obs:
        X, Y, Z = points[i]
        if Z <= MIN_DEPTH_MM:
            return None
        iz = 1.0 / Z
        ux, uy = X * iz, Y * iz
        ex, ey = nx - ux, ny - uy
        r0, r1 = w00 * ex + w01 * ey, w10 * ex + w11 * ey
        c1, c2, c3 = columns[i]
        # d(pi)/dq column j: ((cx - ux cz) / Z, (cy - uy cz) / Z), then whitened by W
        dx1, dy1 = (c1[0] - ux * c1[2]) * iz, (c1[1] - uy * c1[2]) * iz
        dx2, dy2 = (c2[0] - ux * c2[2]) * iz, (c2[1] - uy * c2[2]) * iz
        dx3, dy3 = (c3[0] - ux * c3[2]) * iz, (c3[1] - uy * c3[2]) * iz
        h01, h02, h03 = w00 * dx1 + w01 * dy1, w00 * dx2 + w01 * dy2, w00 * dx3 + w01 * dy3
        h11, h12, h13 = w10 * dx1 + w11 * dy1, w10 * dx2 + w11 * dy2, w10 * dx3 + w11 * dy3
        a00 += h01 * h01 + h11 * h11
        a01 += h01 * h02 + h11 * h12
        a02 += h01 * h03 + h11 * h13
        a11 += h02 * h02 + h12 * h12
        a12 += h02 * h03 + h12 * h13
        a22 += h03 * h03 + h13 * h13
        g0 += h01 * r0 + h11 * r1
        g1 += h02 * r0 + h12 * r1
        g2 += h03 * r0 + h13 * r1
        e = r0 * r0 + r1 * r1
        cost += e
        e2.append(e)
        Hs.append(((h01, h02, h03), (h11, h12, h13)))
        rs.append((r0, r1))
    if prior is not None:
        (m0, m1, m2), (p00, p01, p02, p11, p12, p22) = prior
        d0, d1, d2 = q[0] - m0, q[1] - m1, q[2] - m2
        f0 = p00 * d0 + p01 * d1 + p02 * d2
        f1 = p01 * d0 + p11 * d1 + p12 * d2
        f2 = p02 * d0 + p12 * d1 + p22 * d2
        cost += d0 * f0 + d1 * f1 + d2 * f2
        a00, a01, a02 = a00 + p00, a01 + p01, a02 + p02
        a11, a12, a22 = a11 + p11, a12 + p12, a22 + p22
        g0, g1, g2 = g0 - f0, g1 - f1, g2 - f2
    return Evaluation(cost, (a00, a01, a02, a11, a12, a22), (g0, g1, g2), e2, Hs, rs,
                       columns, points, q)


def free_joints(q, A, g, lo, hi):
    """The normal equations with every joint that sits on a limit and is pushed beyond
    it held fixed (active set): at such a joint the optimum is the limit itself, and a
    projected step there only stalls."""
    step = sym3.solve_damped(A, g, 0.0)
    active = [j for j in range(3)
              if (q[j] <= lo[j] and step[j] < 0.0)
              or (q[j] >= hi[j] and step[j] > 0.0)]
    if not active:
        return A, g
    a = [[A[0], A[1], A[2]], [A[1], A[3], A[4]], [A[2], A[4], A[5]]]
    g = list(g)
    for j in active:
        scale = a[j][j] if a[j][j] > 0 else 1.0
        for k in range(3):
            a[j][k] = a[k][j] = 0.0
        a[j][j] = scale
        g[j] = 0.0
    return (a[0][0], a[0][1], a[0][2], a[1][1], a[1][2], a[2][2]), tuple(g)
