"""The instrument's true shape, which deliberately differs from the estimator's model.

The estimator assumes a constant-curvature bend on a rigid exit. The real section bends
more at one end than at the other, and the instrument has play in its channel. Here:

- curvature ``kappa(u) = (q3 / L) (1 + e (2 u / L - 1))`` along the bend, ``e`` the
  fractional variation (0.15 = +/-15 %); the total bending angle stays q3, so the encoders'
  notion of q3 keeps its meaning while the shape does not;
- the exit pose offset by a fixed small rotation and translation (play), drawn per seed up
  to the configured bounds.

The bend stays planar (about y of c2), so the angle along the arc has a closed form and the
position is its integral (trapezoid rule on a fine grid, exact for e = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from estimator.model import InstrumentGeometry
from estimator.se3 import exp_twist, rot_y_batch, transform

__all__ = ["ShapeMismatch", "TrueShape"]


@dataclass(frozen=True)
class ShapeMismatch:
    """How the true instrument differs from the model: curvature variation (fraction),
    exit play bounds (deg, mm)."""

    curvature_variation: float = 0.0
    exit_play_deg: float = 0.0
    exit_play_mm: float = 0.0


class TrueShape:
    """Centreline, frames and points A, B, C of the real instrument."""

    def __init__(self, geometry: InstrumentGeometry, mismatch: ShapeMismatch,
                 rng: np.random.Generator, samples: int = 65) -> None:
        self.geometry = geometry
        self.mismatch = mismatch
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(mismatch.exit_play_deg) * rng.uniform(0.5, 1.0)
        shift = rng.normal(size=3)
        shift *= mismatch.exit_play_mm * rng.uniform(0.5, 1.0) / np.linalg.norm(shift)
        play = exp_twist(np.concatenate([axis * angle, np.zeros(3)]))
        self.T_cam_exit = geometry.T_cam_exit @ transform(play[:3, :3], shift)
        self._R_t = tuple(tuple(row) for row in self.T_cam_exit[:3, :3].tolist())
        self._p_t = tuple(self.T_cam_exit[:3, 3].tolist())
        self._u = np.linspace(0.0, geometry.bending_length_mm, samples)

    def _bend(self, q3: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Angle, x and z in c2 along the bend at ``self._u``."""
        L, e = self.geometry.bending_length_mm, self.mismatch.curvature_variation
        u = self._u
        # integral of kappa: (q3 / L) (u + e (u^2 / L - u))
        theta = q3 / L * (u + e * (u * u / L - u))
        du = np.diff(u)
        s, c = np.sin(theta), np.cos(theta)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * du)])
        z = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * du)])
        return theta, x, z

    def centreline(self, q: np.ndarray, s_mm: np.ndarray,
                   frames: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Positions (N, 3) and frames (N, 3, 3) in C0 at arc lengths from the exit (frames
        None when not asked for)."""
        g = self.geometry
        q1, q2, q3 = (float(v) for v in q)
        L = g.bending_length_mm
        total = q1 + L + g.distal_length_mm
        s = np.clip(np.asarray(s_mm, dtype=float), 0.0, total)
        u = np.clip(s - q1, 0.0, L)
        e = self.mismatch.curvature_variation
        theta = q3 / L * (u + e * (u * u / L - u))
        if e == 0.0:  # the model's arc, exactly
            small = np.abs(theta) < 1e-9
            a = np.where(small, 1.0, theta)
            x = np.where(small, 0.5 * theta * u, u * (1 - np.cos(theta)) / a)
            z = np.where(small, u, u * np.sin(theta) / a)
        else:
            _, x_u, z_u = self._bend(q3)
            x, z = np.interp(u, self._u, x_u), np.interp(u, self._u, z_u)
        beyond = np.maximum(s - q1 - L, 0.0)
        before = np.minimum(s - q1, 0.0)
        st, ct = np.sin(theta), np.cos(theta)
        local = np.stack([x + beyond * st, np.zeros_like(s), before + z + beyond * ct], axis=-1)
        R = self.T_cam_exit[:3, :3]
        c2, s2 = math.cos(q2), math.sin(q2)
        R02 = R @ np.array([[c2, -s2, 0.0], [s2, c2, 0.0], [0.0, 0.0, 1.0]])
        p02 = self.T_cam_exit[:3, 3] + q1 * R[:, 2]
        positions = p02 + local @ R02.T
        return positions, (R02 @ rot_y_batch(theta) if frames else None)

    def marker_arc_lengths(self, q: np.ndarray) -> np.ndarray:
        """Arc lengths of A, B, C from the exit, (3,)."""
        g = self.geometry
        L = g.bending_length_mm
        return float(q[0]) + np.array([0.5 * L, L + g.b_offset_mm, L + g.tip_offset_mm])

    def points(self, q: np.ndarray) -> np.ndarray:
        """A, B, C in C0, (3, 3): `centreline` at their arc lengths, in scalars when the
        bend is the model's arc (the simulated camera takes them every frame)."""
        if self.mismatch.curvature_variation != 0.0:
            return self.centreline(q, self.marker_arc_lengths(q), frames=False)[0]
        g = self.geometry
        L = g.bending_length_mm
        return np.array(self._on_arc(q, (0.5 * L, L + g.b_offset_mm, L + g.tip_offset_mm)))

    def tip(self, q: np.ndarray) -> np.ndarray:
        """C, the tip, in C0 (3,), as `points` (the simulation logs it every cycle)."""
        g = self.geometry
        if self.mismatch.curvature_variation != 0.0:
            return self.centreline(q, self.marker_arc_lengths(q)[2:], frames=False)[0][0]
        return np.array(self._on_arc(q, (g.bending_length_mm + g.tip_offset_mm,))[0])

    def _on_arc(self, q, along: tuple[float, ...]) -> list[tuple[float, float, float]]:
        """`centreline` positions in plain floats for the model's constant-curvature arc,
        at these arc lengths past the end of the straight shaft (q1)."""
        g = self.geometry
        q1, q2, q3 = q.tolist() if isinstance(q, np.ndarray) else (float(v) for v in q)
        L = g.bending_length_mm
        end = L + g.distal_length_mm
        c2, s2 = math.cos(q2), math.sin(q2)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R_t
        px, py, pz = self._p_t
        ox, oy, oz = px + q1 * r02, py + q1 * r12, pz + q1 * r22
        out = []
        for rel in along:
            rel = min(max(rel, -q1), end)  # the centreline's own clip to [0, total]
            u = min(max(rel, 0.0), L)
            theta = q3 * u / L
            if abs(theta) < 1e-9:
                x, z = 0.5 * theta * u, u
            else:
                x, z = u * (1 - math.cos(theta)) / theta, u * math.sin(theta) / theta
            beyond, before = max(rel - L, 0.0), min(rel, 0.0)
            lx = x + beyond * math.sin(theta)
            lz = before + z + beyond * math.cos(theta)
            vx, vy = c2 * lx, s2 * lx  # R02 = R Rz(q2); R02 (lx, 0, lz)
            out.append((ox + r00 * vx + r01 * vy + r02 * lz, oy + r10 * vx + r11 * vy + r12 * lz,
                        oz + r20 * vx + r21 * vy + r22 * lz))
        return out
