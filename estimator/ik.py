"""Inverse kinematics of the tip: joint values that put point C at a target in C0.

Damped Newton (Levenberg-Marquardt) on the 3x3 tip Jacobian, projected on the joint limits,
started from the caller's seed so the answer is the branch nearest to it. When that start
fails (a limit in the way, a far target), the closed-form start in the exit frame and its
mirror branch are tried. A target no start reaches is reported as an `IKResult` with
``converged=False``, the closest point reached and how far it is, never as a silent clamp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .model import InstrumentModel

__all__ = ["IKResult", "solve_tip", "track_tip"]


@dataclass(frozen=True, eq=False)
class IKResult:
    """``q`` (3,) within the joint limits; ``residual_mm`` the distance from the tip at q to
    the target; ``converged`` when that is below the tolerance."""

    q: np.ndarray
    converged: bool
    residual_mm: float
    iterations: int
    message: str


def _newton(model: InstrumentModel, target: np.ndarray | Sequence[float],
            q0: np.ndarray | Sequence[float], tol_mm: float, max_iterations: int,
            cache: dict | None = None) -> tuple[tuple[float, float, float], float, int]:
    """Damped Newton (Levenberg-Marquardt) on the tip, projected on the joint limits, in
    plain floats on the model's scalar kinematics: the servo calls this every cycle.
    ``cache``: the tip and its Jacobian at the q this returned last time, kept in the dict
    between calls; a start at that q skips computing them again."""
    (lo0, lo1, lo2), (hi0, hi1, hi2) = model.limits.lower, model.limits.upper
    tx, ty, tz = target.tolist() if isinstance(target, np.ndarray) else target

    def clip(a, b, c):
        return (min(max(a, lo0), hi0), min(max(b, lo1), hi1), min(max(c, lo2), hi2))

    def tip_and_columns(q):
        points, columns = model.kinematics(q[0], q[1], q[2], (2,))
        return points[0], columns[0]

    q = clip(*(q0.tolist() if isinstance(q0, np.ndarray) else q0))
    if cache is not None and cache.get("q") == q:
        p, cols = cache["p"], cache["cols"]
    else:
        p, cols = tip_and_columns(q)
    e = (tx - p[0], ty - p[1], tz - p[2])
    err = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    lam = 1e-3
    iterations = 0
    while err >= tol_mm and iterations < max_iterations:
        iterations += 1
        # normal equations J^T J x = J^T e, J's columns the tip's dq derivatives (unrolled)
        (c0x, c0y, c0z), (c1x, c1y, c1z), (c2x, c2y, c2z) = cols
        a01 = c0x * c1x + c0y * c1y + c0z * c1z
        a02 = c0x * c2x + c0y * c2y + c0z * c2z
        a12 = c1x * c2x + c1y * c2y + c1z * c2z
        d = 1.0 + lam
        a = [[(c0x * c0x + c0y * c0y + c0z * c0z) * d + 1e-9, a01, a02],
             [a01, (c1x * c1x + c1y * c1y + c1z * c1z) * d + 1e-9, a12],
             [a02, a12, (c2x * c2x + c2y * c2y + c2z * c2z) * d + 1e-9]]
        g = [c0x * e[0] + c0y * e[1] + c0z * e[2], c1x * e[0] + c1y * e[1] + c1z * e[2],
             c2x * e[0] + c2y * e[1] + c2z * e[2]]
        step = _solve3(a, g)
        q_new = clip(q[0] + step[0], q[1] + step[1], q[2] + step[2])
        p_new, cols_new = tip_and_columns(q_new)
        e_new = (tx - p_new[0], ty - p_new[1], tz - p_new[2])
        err_new = math.sqrt(e_new[0] ** 2 + e_new[1] ** 2 + e_new[2] ** 2)
        if err_new < err:
            q, p, e, err, cols = q_new, p_new, e_new, err_new, cols_new
            lam = max(lam * 0.3, 1e-12)
        else:
            lam *= 10.0
            if lam > 1e10:
                break
    if cache is not None:
        cache.update(q=q, p=p, cols=cols)
    return q, err, iterations


def _solve3(a, g):
    """Solve the symmetric 3x3 system a x = g by cofactors."""
    c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1]
    c01 = a[0][2] * a[2][1] - a[0][1] * a[2][2]
    c02 = a[0][1] * a[1][2] - a[0][2] * a[1][1]
    det = a[0][0] * c00 + a[1][0] * c01 + a[2][0] * c02
    c11 = a[0][0] * a[2][2] - a[0][2] * a[2][0]
    c12 = a[0][2] * a[1][0] - a[0][0] * a[1][2]
    c22 = a[0][0] * a[1][1] - a[0][1] * a[1][0]
    c10 = a[1][2] * a[2][0] - a[1][0] * a[2][2]
    c20 = a[1][0] * a[2][1] - a[1][1] * a[2][0]
    c21 = a[0][1] * a[2][0] - a[0][0] * a[2][1]
    g0, g1, g2 = g
    return ((c00 * g0 + c01 * g1 + c02 * g2) / det, (c10 * g0 + c11 * g1 + c12 * g2) / det,
            (c20 * g0 + c21 * g1 + c22 * g2) / det)


def _closed_form_start(model: InstrumentModel, target: np.ndarray) -> np.ndarray:
    """Roll toward the target, bend until the radial offset matches, insert the rest.

    In the exit frame the tip lies at radius ``x(w) = L (1 - cos w)/w + c sin w`` from the
    exit axis in the plane of roll q2, and at ``z = q1 + L sin w / w + c cos w`` along it.
    """
    g = model.geometry
    T = g.T_cam_exit
    t = T[:3, :3].T @ (target - T[:3, 3])
    q2 = math.atan2(t[1], t[0])
    r = math.hypot(t[0], t[1])
    L, c = g.bending_length_mm, g.tip_offset_mm

    def radius(w: float) -> float:
        if abs(w) < 1e-9:
            return 0.0
        return L * (1 - math.cos(w)) / w + c * math.sin(w)

    lo, hi = 0.0, float(model.limits.upper[2])
    for _ in range(60):  # bisection: radius() increases with w over the bending range
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if radius(mid) < r else (lo, mid)
    w = 0.5 * (lo + hi)
    sinc = math.sin(w) / w if abs(w) > 1e-9 else 1.0
    q1 = t[2] - L * sinc - c * math.cos(w)
    return model.limits.clip(np.array([q1, q2, w]))


def _joint_distance(model: InstrumentModel, a: np.ndarray, b: np.ndarray) -> float:
    span = np.asarray(model.limits.upper) - np.asarray(model.limits.lower)
    return float(np.sum(((a - b) / span) ** 2))


def track_tip(model: InstrumentModel, target: tuple[float, float, float],
              seed: tuple[float, float, float], tol_mm: float = 1e-4,
              max_iterations: int = 20, cache: dict | None = None
              ) -> tuple[tuple[float, float, float], float]:
    """`solve_tip` with ``same_branch`` for a caller that tracks a moving target every cycle
    (the servo): plain floats in and out, no result object. Returns ``(q, residual_mm)``:
    converged when the residual is below ``tol_mm``, else the closest reachable pose on
    the seed's branch. A target that is not finite leaves ``seed`` (clipped) with an
    infinite residual."""
    if not all(math.isfinite(x) for x in target):
        lo, hi = model.limits.lower, model.limits.upper
        q0, q1, q2 = (min(max(float(v) if math.isfinite(v) else 0.0, lo[j]), hi[j])
                      for j, v in enumerate(seed))
        return (q0, q1, q2), math.inf
    q, err, _ = _newton(model, target, seed, tol_mm, max_iterations, cache)
    return q, err


def solve_tip(model: InstrumentModel, p_cam_target: np.ndarray, q_seed: np.ndarray,
              tol_mm: float = 1e-4, max_iterations: int = 60,
              same_branch: bool = False) -> IKResult:
    """q with the tip at ``p_cam_target`` (3,) mm in C0, on the branch nearest ``q_seed``.

    Of the solution found and its mirror ``(q1, q2 +/- pi, -q3)`` (same shape), the one
    nearer the seed in range-normalised joint distance is returned. ``same_branch``: only the
    Newton iteration from the seed, never the other starts: a servo calling this every cycle
    gets the closest reachable pose on its own branch, never a jump to the other one.
    A caller tracking a moving target every cycle wants `track_tip`.
    """
    target = np.asarray(p_cam_target, dtype=float)
    seed = np.asarray(q_seed, dtype=float)
    if not (target.shape == (3,) and all(math.isfinite(x) for x in target.tolist())):
        return IKResult(model.limits.clip(np.nan_to_num(seed)), False, math.inf, 0,
                        f"target {target.tolist()} is not a finite 3-vector")
    total = 0
    q_first, err, it = _newton(model, target, seed, tol_mm, max_iterations)
    q = np.array(q_first)
    total += it
    if err >= tol_mm and not same_branch:
        start = _closed_form_start(model, target)
        for q0 in (start, model.mirror(start)):
            if q0 is None:
                continue
            q_try, err_try, it = _newton(model, target, q0, tol_mm, max_iterations)
            total += it
            if err_try < err:
                q, err = np.array(q_try), err_try
    if err >= tol_mm:
        closest = model.tip(q)
        return IKResult(q, False, err, total,
                        f"target {np.round(target, 3).tolist()} mm is out of reach: closest "
                        f"tip {np.round(closest, 3).tolist()} mm, {err:.3f} mm away")
    mirror = None if same_branch else model.mirror(q)
    if mirror is not None and model.limits.contains(mirror) and \
            _joint_distance(model, mirror, seed) < _joint_distance(model, q, seed):
        q = mirror
    return IKResult(q, True, err, total, "ok")
