"""The 3-DOF instrument model: forward kinematics and the twist Jacobian of points A, B, C.

Frames (Reilink, Stramigioli & Misra, Int J CARS 8:407-417, 2013, appendix; names here follow
``estimator.se3``):

- ``cam`` (C0): the endoscope camera, OpenCV convention (x right, y down, z forward), mm.
- ``exit`` (C1): the channel exit, fixed in C0 by calibration, z along the instrument.
- ``c2``: end of the straight shaft, ``T_exit_c2 = Trans_z(q1) Rot_z(q2)``.
- ``c3`` / ``c4``: middle / end of the constant-curvature bending section of length L.
  The bend is the finite twist ``(omega, v) = ((0, q3, 0), (0, 0, L))`` of c2: a rotation by
  q3 about the y axis of c2 through ``(L/q3, 0, 0)``, bending toward +x of c2. c3 is the same
  twist with L/2 and q3/2. The straight limit q3 -> 0 is exact (a pure translation by L).
- Points: A at the origin of c3, B at ``b_offset`` along z of c4, C (the tip) at
  ``tip_offset`` along z of c4. A rigid distal part of ``distal_length`` follows c4.

Joint vector ``q = (q1 [mm] insertion, q2 [rad] roll, q3 [rad] bending angle)``.

Model facts the callers must respect: when q3 = 0 roll moves nothing (J has rank 2), and
``(q1, q2, q3)`` and ``(q1, q2 + pi, -q3)`` give the same shape; the branch is chosen by
continuity with the encoders, never by canonicalising.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import GeometryError
from .se3 import _sinc_terms, is_rotation, rot_y

__all__ = ["InstrumentGeometry", "InstrumentModel", "JointLimits", "POINT_NAMES"]

POINT_NAMES = ("A", "B", "C")


@dataclass(frozen=True)
class JointLimits:
    """Joint range ``lower[i] <= q[i] <= upper[i]``; units (mm, rad, rad)."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def __post_init__(self) -> None:
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise GeometryError(f"joint {i + 1}: limits [{lo}, {hi}] need lower < upper")

    def clip(self, q: np.ndarray) -> np.ndarray:
        """q clipped into the range, a new array of shape (3,)."""
        return np.minimum(np.maximum(q, self.lower), self.upper)

    def contains(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        return bool(np.all(q >= lo - tol) and np.all(q <= hi + tol))


@dataclass(frozen=True, eq=False)
class InstrumentGeometry:
    """Geometry of one instrument and its channel exit.

    ``T_cam_exit`` : array, shape (4, 4) -- pose of the channel exit C1 in the camera C0.
    Lengths in mm. ``b_offset_mm`` / ``tip_offset_mm`` place B and C along z of c4.
    """

    name: str
    bending_length_mm: float
    distal_length_mm: float
    tip_offset_mm: float
    diameter_mm: float
    T_cam_exit: np.ndarray = field(repr=False)
    limits: JointLimits
    b_offset_mm: float = 0.0

    def __post_init__(self) -> None:
        T = np.array(self.T_cam_exit, dtype=float)
        if T.shape != (4, 4) or not is_rotation(T[:3, :3]) or not np.all(np.isfinite(T)):
            raise GeometryError(f"{self.name}: T_cam_exit must be a 4x4 rigid transform")
        T.setflags(write=False)
        object.__setattr__(self, "T_cam_exit", T)
        if not self.bending_length_mm > 0 or not self.diameter_mm > 0:
            raise GeometryError(f"{self.name}: bending length and diameter must be > 0")
        if not 0 <= self.tip_offset_mm <= self.distal_length_mm:
            raise GeometryError(
                f"{self.name}: tip offset {self.tip_offset_mm} mm must lie on the distal part"
                f" [0, {self.distal_length_mm}] mm"
            )
        if not 0 <= self.b_offset_mm <= self.tip_offset_mm:
            raise GeometryError(f"{self.name}: B offset must lie in [0, tip offset]")


def _arc(angle_rad: float, length_mm: float) -> tuple[float, float, float, float]:
    """End of a constant-curvature arc in the plane of its start frame.

    Returns ``(x, z, h1, h2)``: the end point ``(x, 0, z)`` of an arc of ``length_mm``
    turning by ``angle_rad`` about y, and the factors of its unit twist (see `_bend_twist`).
    """
    a, b, c = _sinc_terms(angle_rad)
    # x = L (1 - cos w) / w, z = L sin w / w; h1 = (1 - cos w)/w^2, h2 = (w - sin w)/w^2
    return length_mm * angle_rad * b, length_mm * a, b, angle_rad * c


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


class InstrumentModel:
    """Forward kinematics and the analytic Jacobian of one instrument.

    Stateless apart from the geometry; every method takes the joint vector q (3,).
    """

    def __init__(self, geometry: InstrumentGeometry) -> None:
        self.geometry = geometry
        self.limits = geometry.limits
        T = geometry.T_cam_exit
        self._R_cam_exit = np.array(T[:3, :3])
        self._p_cam_exit = np.array(T[:3, 3])
        self._z_exit = self._R_cam_exit[:, 2].copy()
        # Unit twists of c2 for q1 and q2 in C0: Ad(T_cam_exit) applied to the translation
        # and the rotation about z of C1 (appendix, straight section). Constant.
        self._twist_q1 = np.concatenate([np.zeros(3), self._z_exit])
        self._twist_q2 = np.concatenate([self._z_exit, np.cross(self._p_cam_exit, self._z_exit)])
        self._R_rows = tuple(tuple(float(x) for x in row) for row in self._R_cam_exit)
        self._p_exit = tuple(float(x) for x in self._p_cam_exit)
        self._twist_q2_t = (tuple(self._twist_q2[:3].tolist()), tuple(self._twist_q2[3:].tolist()))
        self._L = geometry.bending_length_mm
        self._offsets = (0.0, geometry.b_offset_mm, geometry.tip_offset_mm)

    # -- frames ---------------------------------------------------------------------------
    def _pose_c2(self, q1: float, q2: float) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(q2), math.sin(q2)
        R = self._R_cam_exit
        R_cam_c2 = np.empty((3, 3))
        R_cam_c2[:, 0] = c * R[:, 0] + s * R[:, 1]
        R_cam_c2[:, 1] = c * R[:, 1] - s * R[:, 0]
        R_cam_c2[:, 2] = R[:, 2]
        return R_cam_c2, self._p_cam_exit + q1 * self._z_exit

    def frames(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Poses ``T_cam_c2``, ``T_cam_c3``, ``T_cam_c4``, each (4, 4), keyed by frame name."""
        R02, p02 = self._pose_c2(q[0], q[1])
        out = {}
        for name, angle, length in (("c2", 0.0, 0.0), ("c3", q[2] / 2, self._L / 2),
                                    ("c4", q[2], self._L)):
            x, z, _, _ = _arc(angle, length)
            T = np.eye(4)
            T[:3, :3] = R02 @ rot_y(angle)
            T[:3, 3] = p02 + R02 @ np.array([x, 0.0, z])
            out[f"T_cam_{name}"] = T
        return out

    # -- points and Jacobian ----------------------------------------------------------------
    def points(self, q: np.ndarray) -> np.ndarray:
        """A, B, C in the camera frame; shape (3, 3), one point per row, mm."""
        return self.points_and_jacobian(q)[0]

    def tip(self, q: np.ndarray) -> np.ndarray:
        """Tip C in the camera frame, shape (3,), mm."""
        return self.points_and_jacobian(q)[0][2]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """``J_cam_q``: d(A, B, C)/dq, shape (9, 3); rows A(xyz), B(xyz), C(xyz)."""
        return self.points_and_jacobian(q)[1]

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """d C / d q in the camera frame, shape (3, 3)."""
        return self.points_and_jacobian(q)[1][6:9]

    def points_and_jacobian(
        self, q: np.ndarray, out_points: np.ndarray | None = None,
        out_jacobian: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A, B, C (3, 3) and the Jacobian J_cam_q (9, 3) in one pass.

        ``out_*`` are optional preallocated outputs. See `kinematics` for the method.
        """
        P = np.empty((3, 3)) if out_points is None else out_points
        J = np.empty((9, 3)) if out_jacobian is None else out_jacobian
        points, columns = self.kinematics(float(q[0]), float(q[1]), float(q[2]))
        P[:] = points
        for i, (j1, j2, j3) in enumerate(columns):
            J[3 * i:3 * i + 3] = tuple(zip(j1, j2, j3, strict=True))
        return P, J

    def kinematics(self, q1: float, q2: float, q3: float, which: tuple[int, ...] = (0, 1, 2)):
        """A, B, C and their Jacobian columns as plain floats, for per-frame loops.

        Returns ``(points, columns)``: ``points[k]`` is point ``which[k]`` (0 A, 1 B, 2 C)
        in C0 as an (x, y, z) tuple; ``columns[k] = (dp/dq1, dp/dq2, dp/dq3)`` for that
        point, each a 3-tuple in C0.

        Built from unit twists as in the reference appendix: q1 and q2 move all three points
        with the constant twists of c2 (``_twist_q1``, ``_twist_q2``: Ad(T_cam_exit) applied
        to the translation along and the rotation about z of C1); q3 moves c3 and c4 with
        the bend's unit twist, formed in c2 and carried to C0 by the adjoint of
        ``T_cam_c2``. A point p fixed to a frame moving with twist (omega, v) has velocity
        ``omega x p + v``. Scalar arithmetic: numpy's per-call overhead on 3-vectors would
        dominate here.
        """
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._R_rows
        px, py, pz = self._p_exit
        c, s = math.cos(q2), math.sin(q2)
        # columns e0, e1 of R_cam_c2 = R_cam_exit Rot_z(q2); e2 = z of the exit
        e0 = (c * r00 + s * r01, c * r10 + s * r11, c * r20 + s * r21)
        e1 = (c * r01 - s * r00, c * r11 - s * r10, c * r21 - s * r20)
        e2 = (r02, r12, r22)
        o = (px + q1 * r02, py + q1 * r12, pz + q1 * r22)  # origin of c2 in C0
        wq2, vq2 = self._twist_q2_t
        L = self._L
        s3, c3 = math.sin(q3), math.cos(q3)
        full = _arc(q3, L)
        half = _arc(0.5 * q3, 0.5 * L) if 0 in which else full  # full: A not asked for
        points, columns = [], []
        for i in which:
            offset = self._offsets[i]
            if i == 0:  # A: origin of c3 (half the bend: L/2, q3/2, d/dq3 = 1/2 d/d(q3/2))
                x, z, h1, h2 = half
                w, vx, vz = 0.5, -0.25 * L * h1, 0.25 * L * h2
            else:  # B, C: along z of c4 (the whole bend)
                x, z, h1, h2 = full
                x, z = x + offset * s3, z + offset * c3
                w, vx, vz = 1.0, -L * h1, L * h2
            p = (o[0] + x * e0[0] + z * e2[0], o[1] + x * e0[1] + z * e2[1],
                 o[2] + x * e0[2] + z * e2[2])
            # bend twist in c2: ((0, w, 0), (vx, 0, vz)); Ad(T_cam_c2):
            # omega = R02 (0, w, 0), v = o x omega + R02 (vx, 0, vz)
            om = (w * e1[0], w * e1[1], w * e1[2])
            ox = _cross(o, om)
            j2 = _cross(wq2, p)
            j3 = _cross(om, p)
            points.append(p)
            columns.append((
                e2,
                (j2[0] + vq2[0], j2[1] + vq2[1], j2[2] + vq2[2]),
                (j3[0] + ox[0] + vx * e0[0] + vz * e2[0], j3[1] + ox[1] + vx * e0[1] + vz * e2[1],
                 j3[2] + ox[2] + vx * e0[2] + vz * e2[2]),
            ))
        return points, columns

    # -- centreline ---------------------------------------------------------------------
    def total_length_mm(self, q: np.ndarray) -> float:
        """Arc length from the exit to the end of the distal part, mm."""
        return float(q[0]) + self._L + self.geometry.distal_length_mm

    def centreline(self, q: np.ndarray, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 3) and orientations (N, 3, 3) of the centreline in C0.

        ``s_mm`` : array (N,) -- arc length from the channel exit, clipped to
        ``[0, total_length_mm(q)]``: straight shaft for s <= q1, the bend, then the rigid
        distal part. Column 2 of each orientation is the tangent.
        """
        positions, frames = self.centrelines(np.asarray(q, float)[None],
                                             np.asarray(s_mm, float)[None])
        return positions[0], frames[0]

    def centrelines(self, qs: np.ndarray, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`centreline` of many poses at once: ``qs`` (P, 3), ``s_mm`` (P, N) each pose's
        arc lengths -> positions (P, N, 3) and orientations (P, N, 3, 3) in C0."""
        qs = np.asarray(qs, dtype=float)
        L = self._L
        q1, q2, q3 = (qs[:, k:k + 1] for k in range(3))  # (P, 1) each
        s = np.clip(np.asarray(s_mm, dtype=float), 0.0, q1 + L + self.geometry.distal_length_mm)
        R = self._R_cam_exit
        c, sn = np.cos(q2)[..., None], np.sin(q2)[..., None]  # (P, 1, 1)
        x2 = c * R[:, 0] + sn * R[:, 1]  # the axes of c2 (`_pose_c2`), (P, 1, 3)
        y2 = c * R[:, 1] - sn * R[:, 0]
        z2 = R[:, 2]
        p02 = self._p_cam_exit + q1[..., None] * self._z_exit
        u = np.clip(s - q1, 0.0, L)  # arc length inside the bend
        beyond = np.maximum(s - q1 - L, 0.0)  # along the distal part
        before = np.minimum(s - q1, 0.0)  # negative on the shaft
        theta = q3 * u / L
        small = np.abs(theta) < 1e-4
        th_safe = np.where(small, 1.0, theta)
        # x = u (1 - cos t)/t, z = u sin t / t, with their series near t = 0
        fx = np.where(small, theta / 2 - theta**3 / 24, (1 - np.cos(th_safe)) / th_safe)
        fz = np.where(small, 1 - theta**2 / 6, np.sin(th_safe) / th_safe)
        st, ct = np.sin(theta)[..., None], np.cos(theta)[..., None]
        lx = (u * fx)[..., None] + beyond[..., None] * st
        lz = (before + u * fz)[..., None] + beyond[..., None] * ct
        positions = p02 + lx * x2 + lz * z2
        frames = np.stack([ct * x2 - st * z2, np.broadcast_to(y2, positions.shape),
                           st * x2 + ct * z2], axis=-1)  # columns: R02 rot_y(theta)
        return positions, frames

    # -- branch --------------------------------------------------------------------------
    def mirror(self, q: np.ndarray) -> np.ndarray | None:
        """The other branch ``(q1, q2 +/- pi, -q3)`` with the same shape, inside the roll
        limits, or None when neither sign fits."""
        lo, hi = self.limits.lower[1], self.limits.upper[1]
        for q2 in (q[1] + math.pi, q[1] - math.pi):
            if lo <= q2 <= hi:
                return np.array([q[0], q2, -q[2]])
        return None
