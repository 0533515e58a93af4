"""The visual-servoing laws: where the motors must go so that the tip goes to the target.

The motors are commanded to ``q_ref = q*(t) - d``: ``q*`` the joints that put the model's
tip at the teleop target (tip IK, every cycle, on the branch of the previous one: the
feed-forward of the target's motion), ``d`` the estimated offset between the true joints and
the motors' (backlash, slack, cable stretch), which the camera measures.

Each new estimate corrects ``d``, latency-aware: it is compared with the motors at the
frame's *capture* time, ``q_m(t_c) + d``, not with the motors now.

- ``tip`` law: the tip error ``e = p_est - f_C(q_m(t_c) + d)`` through the damped inverse of
  the 3x3 tip Jacobian, ``d += gain J^+ e``;
- ``ibvs`` law (image-based, Chaumette & Hutchinson 2006): the feature error
  ``e = s - s_hat`` of the measured A, B, C against their projections at
  ``q_m(t_c) + d``, through the damped pseudo-inverse of the image Jacobian
  ``J = d pi(f(q)) / dq`` at the estimate, ``d += gain J^+ e`` (the classic
  ``q_dot = -lambda J^+ (s* - s)`` with the target's features moved into ``q*``).

Damped least squares (Nakamura 1991) keeps both finite at the straight-roll singularity, where
roll is neither seen nor corrected. With ``offset_drift`` set (the default) the fixed gain
gives way to a Kalman gain: the offset is a random walk of that drift per frame, and each
feature is weighed by its detector's pixel sigma (the tip law: by the estimate's covariance),
so a joint the camera sees poorly (insertion, mostly along the view) takes little of the
noise.

Backlash (beyond the reference method): each joint is modelled as a play operator, the
output a band of width ``b`` whose position follows the motor once the motor pushes one of
its edges, plus a slowly varying offset ``d0``. The band's state is advanced every cycle
with the motor positions; each estimate corrects ``d0``, and ``b`` when the band was engaged
at the frame's capture time (the error's gradient with respect to ``b`` is -1/2 pushed from
below, +1/2 from above, 0 inside). The reference inverts the operator: the motor is aimed
half a band beyond the target in the direction the output must go, so a reversal crosses the
band at once instead of waiting for the camera to see the tip lag. ``backlash_compensation=
False`` keeps the plain offset law (``b`` stays 0); `backlash` is the online estimate,
starting from the configured width (``calibrate exit`` measures it).

Behind the band sits the tendon (``lag_s``, ``friction``): the output follows the band with a
first-order lag once the pull exceeds the static friction, and sticks inside it. The law
predicts the joints through that model (so the camera seeing the tip lag during a move is not
taken for an offset, which made the motors hunt across the band at rest), pushes the band
the friction further, and leads a target moving within the speed limit by the lag.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from estimator import InstrumentModel, PoseEstimate, sym3, track_tip
from estimator.camera import CameraModel

__all__ = ["LawKind", "LawSettings", "ServoLaw"]

IK_TOL_MM = 1e-4  # the tip IK's tolerance: farther, the target is out of reach
CONFIRM_GATE = 11.8  # chi-square, 2 dof, 99.7 %: a seen point that confirms the model
POINT_BIAS_GAIN = 0.2  # of a valid frame's point residual taken into its bias (the image law)


Vector = np.ndarray | Sequence[float]  # three joints, as an array or plain floats
Points = np.ndarray | Sequence[Sequence[float]]  # (m, 2) pixels, as an array or rows


class LawKind(enum.Enum):
    IBVS = "ibvs"
    TIP = "tip"
    IMAGE = "image"


@dataclass(frozen=True)
class LawSettings:
    kind: LawKind = LawKind.IBVS
    gain: float = 0.5  # of the measured offset error corrected per camera frame
    damping: float = 0.02  # DLS: lambda^2 relative to the largest squared singular value
    max_offset: tuple[float, float, float] = (3.0, 0.4, 0.5)  # mm, rad, rad
    feedback: bool = True  # False: the open-loop baseline, motors driven by the IK alone
    backlash_compensation: bool = True
    backlash_gain: float = 0.25  # of the error attributed to the band's width, per frame
    # the offset as a random walk, corrected by a Kalman gain (0 keeps the fixed ``gain``):
    # its drift per camera frame, 1 sigma (mm, rad, rad), and the pixel noise of a feature
    offset_drift: tuple[float, float, float] = (0.05, 0.005, 0.005)
    pixel_sigma_px: float = 0.7
    max_backlash: tuple[float, float, float] = (3.0, 0.3, 0.4)  # mm, rad, rad
    hysteresis: tuple[float, float, float] = (0.01, 0.001, 0.001)  # a reversal's threshold
    # the transmission behind the band, per joint (mm or rad; 0 for none): the width the
    # band starts from (``calibrate exit`` measures it), the tendon's first-order lag, and
    # its static friction (the output sticks while the pull stays inside it)
    backlash: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lag_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _dls(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
    """Damped least-squares solution of ``J x = e``, each joint damped by its own diagonal
    (insertion in mm and the angles in rad differ in scale by orders of magnitude: a common
    damping would all but freeze the joint with the small column), plus a floor so a column
    that vanishes (roll of a straight instrument) gets no correction."""
    JTJ = J.T @ J
    d = np.diag(JTJ)
    floor = 1e-6 * max(float(d.max()), 1e-12)
    return np.linalg.solve(JTJ + damping * np.diag(d) + floor * np.eye(J.shape[1]), J.T @ e)


def _information(J, e, var):
    """``J^T R^-1 J`` (as `estimator.sym3` upper entries) and ``J^T R^-1 e`` of independent
    features: rows ``J`` (m, 3), errors ``e`` (m,) and variances ``var`` (m,), plain floats."""
    h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = 0.0
    for (j0, j1, j2), ek, vk in zip(J, e, var, strict=True):
        w0, w1, w2 = j0 / vk, j1 / vk, j2 / vk
        h00, h01, h02 = h00 + w0 * j0, h01 + w0 * j1, h02 + w0 * j2
        h11, h12, h22 = h11 + w1 * j1, h12 + w1 * j2, h22 + w2 * j2
        g0, g1, g2 = g0 + w0 * ek, g1 + w1 * ek, g2 + w2 * ek
    return (h00, h01, h02, h11, h12, h22), (g0, g1, g2)


class ServoLaw:
    """One instrument's law: ``target_joints`` (IK, feed-forward), ``reference`` and the
    camera correction ``correct``."""

    def __init__(self, model: InstrumentModel, camera: CameraModel, settings: LawSettings,
                 q0: np.ndarray, period_s: float) -> None:
        self.model = model
        self.camera = camera
        self.settings = settings
        self.d0 = np.zeros(3)  # slow offset: true joints minus the modelled output
        # the image law: where each point lies against the model (`_learn_point_bias`)
        self._point_bias = [[0.0, 0.0] for _ in range(3)]
        # the band's estimated width (the backlash), from the configured one
        # (the open-loop baseline is the IK alone: no model of the transmission either)
        model_on = settings.feedback and settings.backlash_compensation
        self.width = np.asarray(settings.backlash, float) * model_on
        # per joint, plain floats (the per-cycle path): where the band's centre is, the
        # band seen through the tendon's lag and friction (the output), the motors
        self._band = np.asarray(q0, float).tolist()
        self._out = list(self._band)
        self._motor_f = list(self._band)
        # per joint, as floats for the per-cycle path (numpy's call overhead on 3-vectors
        # would dominate it): the tendon's lag, its per-cycle smoothing, its friction
        lag = np.asarray(settings.lag_s, float) * settings.feedback
        alpha = np.where(lag > 0.0, -np.expm1(-period_s / np.maximum(lag, 1e-12)), 1.0)
        self._lag, self._alpha = tuple(lag.tolist()), tuple(alpha.tolist())
        self._friction = tuple((np.asarray(settings.friction, float)
                                * settings.feedback).tolist())
        self._hyst = tuple(float(x) for x in settings.hysteresis)
        self._ik_cache: dict = {}  # the tip's kinematics at the last q*, for the next IK
        self.q_star = np.asarray(q0, float).copy()
        self.unreachable = 0
        self._max = np.asarray(settings.max_offset)
        self._max_b = np.asarray(settings.max_backlash)
        self._aim = [0.0, 0.0, 0.0]  # -1 / +1: the side the motor was last aimed past
        self._max_t = tuple(float(x) for x in self._max)
        self._max_b_t = tuple(float(x) for x in self._max_b)
        # the offset's covariance (unknown at first) and its drift per frame, as
        # `estimator.sym3` upper entries and a diagonal
        m0, m1, m2 = (x * x for x in self._max_t)
        self._P = (m0, 0.0, 0.0, m1, 0.0, m2)
        self._Q_t = tuple(float(x) ** 2 for x in settings.offset_drift)
        self._kalman = any(self._Q_t)  # else the fixed gain through damped least squares

    @property
    def band(self) -> np.ndarray:
        """Where each joint's band is centred (3,)."""
        return np.array(self._band)

    @property
    def output(self) -> np.ndarray:
        """The modelled joint output (3,): the band through the tendon."""
        return np.array(self._out)

    @property
    def offset(self) -> np.ndarray:
        """True joints minus motor joints as the model predicts them now (3,)."""
        return np.array([o + d - m for o, d, m in zip(self._out, self.d0.tolist(),
                                                      self._motor_f, strict=True)])

    @property
    def backlash(self) -> np.ndarray:
        return self.width.copy()

    def reset_at(self, q: np.ndarray) -> None:
        """At rest at the motors ``q`` (after enabling, after a reset): the band and the
        output there, the target where the offset puts them."""
        self._band = np.asarray(q, float).tolist()
        self._out = list(self._band)
        self._motor_f = list(self._band)
        self.q_star = np.asarray(q, float) + self.d0

    def advance(self, q_motor: np.ndarray) -> np.ndarray:
        """The play operator driven by the motors this cycle; returns the band's state
        (whether each joint is pushed from below, -1, from above, +1, or free, 0). The
        array form of `advance_floats`, which the cycle calls."""
        return np.array(self.advance_floats(q_motor)[0])

    def advance_floats(self, q_motor) -> tuple[list[int], list[float]]:
        """`advance` in plain floats (a list or an array in): the engagement and the
        modelled output (the law's own list: read it, do not keep it)."""
        qm = q_motor.tolist() if isinstance(q_motor, np.ndarray) else [float(x)
                                                                       for x in q_motor]
        width, band, out = self.width.tolist(), self._band, self._out
        friction, alpha = self._friction, self._alpha
        engaged = [0, 0, 0]
        for j in range(3):
            half = 0.5 * width[j]
            low, high = qm[j] - half, qm[j] + half
            b = band[j]
            if b < low:
                engaged[j], b = -1, low
            elif b > high:
                engaged[j], b = 1, high
            band[j] = b
            # the tendon: the output follows the band with its lag once the pull exceeds
            # the static friction, and sticks inside it (as the transmission is modelled)
            gap = b - out[j]
            if abs(gap) > friction[j]:
                out[j] += alpha[j] * (gap - math.copysign(friction[j], gap))
        self._motor_f = qm
        return engaged, out

    def target_joints(self, p_target: np.ndarray) -> np.ndarray:
        """q* for a tip target, on the branch of the last one; the closest reachable pose
        when the target is out of reach (counted)."""
        target = p_target.tolist() if isinstance(p_target, np.ndarray) else p_target
        q, err = track_tip(self.model, target, self.q_star.tolist(), IK_TOL_MM,
                           cache=self._ik_cache)
        if not err < IK_TOL_MM:
            self.unreachable += 1
        self.q_star = np.array(q)
        return self.q_star

    def reference(self, velocity: np.ndarray | None = None) -> np.ndarray:
        """Motor reference, the transmission inverted: the output must reach ``q* - d0``;
        the band leads it by the lag times the target's joint velocity and by the friction
        in the direction it must move, and the motor pushes the band from half a band
        behind (the direction held inside the hysteresis). The array form of
        `reference_floats`."""
        lead, crossing = self.reference_floats(velocity)
        return np.array(lead) + np.array(crossing)

    def reference_floats(self, velocity: Vector | None = None
                         ) -> tuple[list[float], list[float]]:
        """The motor reference in two parts, as lists of floats (the per-cycle path): where
        the band must lead the output, and the motor's place relative to the band (half a
        band and the friction, on the side it must push from), which a reversal crosses
        while the tip stays put."""
        q_star, d0, out = self.q_star.tolist(), self.d0.tolist(), self._out
        width, aim = self.width.tolist(), self._aim
        lag, hyst, friction = self._lag, self._hyst, self._friction
        vel = None if velocity is None else [float(v) for v in velocity]
        lead, crossing = [0.0] * 3, [0.0] * 3
        for j in range(3):
            x = q_star[j] - d0[j]
            if vel is not None:
                x = x + lag[j] * vel[j]
            gap = x - out[j]
            if gap > hyst[j]:
                aim[j] = 1.0
            elif gap < -hyst[j]:
                aim[j] = -1.0
            lead[j] = x
            crossing[j] = aim[j] * (0.5 * width[j] + friction[j])
        return lead, crossing

    @property
    def crossing_reach(self) -> np.ndarray:
        """How far the crossing part can ever go: half the largest band, and the friction."""
        return 0.5 * self._max_b + np.array(self._friction)

    def confirms(self, pixels: Points, output_at_capture: np.ndarray,
                 sigma_px: np.ndarray | None = None, gate: float = CONFIRM_GATE) -> bool:
        """Whether the seen points (NaN rows not) lie where the model predicted them at
        the frame's capture time, each within ``gate`` of its pixel noise (chi-square,
        two degrees of freedom: 11.8 is 99.7 %)."""
        pixels = np.asarray(pixels, float).tolist()
        sig = None if sigma_px is None else np.asarray(sigma_px, float).tolist()
        q1, q2, q3 = (np.asarray(output_at_capture, float) + self.d0).tolist()
        points, _ = self.model.kinematics(q1, q2, q3)
        seen = 0
        for i, (u, v) in enumerate(pixels):
            if not (math.isfinite(u) and math.isfinite(v)):
                continue
            seen += 1
            uv = self.camera.project_point(*points[i])
            if uv is None:
                return False
            s = self._sigma(sig, i)
            bu, bv = self._point_bias[i]
            if ((u - uv[0] - bu) ** 2 + (v - uv[1] - bv) ** 2) / (s * s) > gate:
                return False
        return seen > 0

    def _sigma(self, sigma_px: list | None, i: int) -> float:
        """Point i's pixel noise: the detector's, else the configured one."""
        if sigma_px is None or not math.isfinite(sigma_px[i]):
            return self.settings.pixel_sigma_px
        return sigma_px[i]

    def _features(self, pixels: Points, q_pred: np.ndarray, q_est: np.ndarray,
                  sigma_px: np.ndarray | None):
        """The error ``e`` (2m,) of the m usable points (seen, projecting at the prediction
        and the estimate; the image law's against where it has seen each, as `confirms`),
        its Jacobian ``J`` (2m, 3) at the estimate and each feature's variance, as plain
        floats (numpy's calls would cost more than the arithmetic); None without any."""
        pixels = np.asarray(pixels, float).tolist()
        sig = None if sigma_px is None else np.asarray(sigma_px, float).tolist()
        predicted, _ = self.model.kinematics(*np.asarray(q_pred, float).tolist())
        points, columns = self.model.kinematics(*np.asarray(q_est, float).tolist())
        project = self.camera.project_point
        e, J, var = [], [], []
        for i, (u, v) in enumerate(pixels):
            if not (math.isfinite(u) and math.isfinite(v)):
                continue
            uv = project(*predicted[i])
            x, y, z = points[i]
            pj = project(x, y, z, jacobian=True)
            if uv is None or pj is None:
                continue
            _, _, a0, a1, a2, b0, b1, b2 = pj
            bu, bv = self._point_bias[i]  # the image law's: where it has seen the point
            e += [u - uv[0] - bu, v - uv[1] - bv]
            J += [[a0 * c[0] + a1 * c[1] + a2 * c[2] for c in columns[i]],
                  [b0 * c[0] + b1 * c[1] + b2 * c[2] for c in columns[i]]]
            s2 = self._sigma(sig, i) ** 2
            var += [s2, s2]
        if not e:
            return None
        return e, J, var

    def _tip_features(self, pixels: Points, q_pred: np.ndarray, estimate: PoseEstimate,
                      sigma_px: np.ndarray | None):
        """The image law's error where the tip (C) is seen in a valid estimate: C's image
        position against its projection at the prediction (two features, measured, no
        model in them but the camera's), and the tip's range along its line of sight
        against the prediction's (one feature, the estimate's, weighed by its variance
        along that line, the model's spread included). Their Jacobian at the estimate, and
        the variances, as `_features` gives them; None where C is not usable."""
        rows = np.asarray(pixels, float).tolist()
        u, v = rows[2]
        if not (math.isfinite(u) and math.isfinite(v)):
            return None
        a0, a1, a2 = np.asarray(q_pred, float).tolist()
        predicted, _ = self.model.kinematics(a0, a1, a2, which=(2,))
        e0, e1, e2 = np.asarray(estimate.q, float).tolist()
        points, columns = self.model.kinematics(e0, e1, e2, which=(2,))
        project = self.camera.project_point
        (px, py, pz), (cx, cy, cz) = predicted[0], points[0]
        uv = project(px, py, pz)
        pj = project(cx, cy, cz, jacobian=True)
        tip = estimate.p_cam_tip.tolist()
        norm = math.sqrt(sum(x * x for x in tip))
        if uv is None or pj is None or not norm > 0.0:
            return None
        ray = [x / norm for x in tip]
        r_var = float(np.asarray(ray) @ estimate.cov_tip @ np.asarray(ray))
        if not (math.isfinite(r_var) and r_var > 0.0):
            return None
        _, _, a0, a1, a2, b0, b1, b2 = pj
        cols = columns[0]
        r_est = sum(r * x for r, x in zip(ray, tip, strict=True))
        r_pred = sum(r * x for r, x in zip(ray, predicted[0], strict=True))
        e = [u - uv[0], v - uv[1], r_est - r_pred]
        J = [[a0 * c[0] + a1 * c[1] + a2 * c[2] for c in cols],
             [b0 * c[0] + b1 * c[1] + b2 * c[2] for c in cols],
             [ray[0] * c[0] + ray[1] * c[1] + ray[2] * c[2] for c in cols]]
        s2 = self._sigma(None if sigma_px is None else np.asarray(sigma_px, float).tolist(),
                         2) ** 2
        return e, J, [s2, s2, r_var]

    def correct(self, estimate: PoseEstimate, pixels: Points,
                output_at_capture: np.ndarray, engaged_at_capture: np.ndarray,
                sigma_px: np.ndarray | None = None) -> None:
        """Update ``d0`` (and the backlash) from one estimate (the tip law: a valid one)
        and its pixels (IBVS: NaN for the points not to use), compared with what the
        model predicted at the frame's capture time."""
        s = self.settings
        if not s.feedback or (s.kind is LawKind.TIP and not estimate.valid):
            return
        q_pred = output_at_capture + self.d0
        if s.kind is LawKind.TIP:
            e = estimate.p_cam_tip - self.model.tip(q_pred)
            J = self.model.tip_jacobian(estimate.q)
        else:
            features = None
            if s.kind is LawKind.IMAGE and estimate.valid:
                features = self._tip_features(pixels, q_pred, estimate, sigma_px)
            if features is None:
                features = self._features(pixels, q_pred, estimate.q, sigma_px)
            if features is None:
                return
            e, J, feature_var = features
        if self._kalman:
            if s.kind is LawKind.TIP:  # R: the estimate's tip covariance
                W = np.linalg.inv(estimate.cov_tip + 1e-6 * np.eye(3))
                H, g = J.T @ W @ J, J.T @ W @ e
                H, g = tuple(H[np.triu_indices(3)].tolist()), g.tolist()
            else:  # R: each feature's own variance
                H, g = _information(J, e, feature_var)
            step = self._kalman_step(H, g)
            self.d0 = np.array([min(max(d + x, -m), m) for d, x, m in
                                zip(self.d0.tolist(), step, self._max_t, strict=True)])
        else:
            step = _dls(np.asarray(J, float), np.asarray(e, float), s.damping).tolist()
            self.d0 = np.clip(self.d0 + s.gain * np.array(step), -self._max, self._max)
        if s.kind is LawKind.IMAGE and estimate.valid:
            self._learn_point_bias(pixels, output_at_capture)
        if s.backlash_compensation:
            # d(prediction)/db: pushed up (-1) the output sits at u - b/2 (-1/2), pushed
            # down (+1) at u + b/2 (+1/2), free (0) it does not depend on b; gradient
            # descent on the squared error moves b along error x that derivative:
            # b += gain x 2 dy/db x step, and 2 dy/db is the engagement itself
            gain = s.backlash_gain
            self.width = np.array([min(max(b + gain * float(u) * x, 0.0), m) for b, u, x, m in
                                   zip(self.width.tolist(), engaged_at_capture, step,
                                       self._max_b_t, strict=True)])

    def _learn_point_bias(self, pixels: Points, output_at_capture: np.ndarray) -> None:
        """Where each seen point lies against the model at the corrected offset, smoothed
        over valid frames: the image law's offset puts C's pixel where it is seen, so A and
        B carry the model's error, and one of them seen alone would fail `confirms` on it
        (a hold, which the held pose then keeps)."""
        q1, q2, q3 = (np.asarray(output_at_capture, float) + self.d0).tolist()
        points, _ = self.model.kinematics(q1, q2, q3)
        a = POINT_BIAS_GAIN
        for i, (u, v) in enumerate(np.asarray(pixels, float).tolist()):
            uv = self.camera.project_point(*points[i])
            if uv is None or not (math.isfinite(u) and math.isfinite(v)):
                continue
            b = self._point_bias[i]
            b[0] += a * (u - uv[0] - b[0])
            b[1] += a * (v - uv[1] - b[1])

    def _kalman_step(self, H, g) -> tuple[float, float, float]:
        """One Kalman update of the offset's covariance, returning the offset's step:
        each joint corrected by what this frame tells about it, so a weakly seen joint
        (insertion, mostly along the view) takes little of the pixel noise. In information
        form, 3x3 throughout (``H = J^T R^-1 J``, ``g = J^T R^-1 e``, both given):
        ``P <- ((P + Q)^-1 + H)^-1``, step ``P g``; the gain form
        ``K = P J^T (J P J^T + R)^-1`` gives the same, through a matrix of the features'
        size."""
        p00, p01, p02, p11, p12, p22 = self._P
        q0, q1, q2 = self._Q_t
        info = sym3.inverse((p00 + q0, p01, p02, p11 + q1, p12, p22 + q2))
        P = None if info is None else sym3.inverse(tuple(i + h for i, h in
                                                         zip(info, H, strict=True)))
        if P is None:  # cannot be, with P and Q positive definite
            raise FloatingPointError(f"offset covariance lost its definiteness: {self._P}")
        self._P = P
        return sym3.matvec(P, g)
