"""The model-based tracker: A, B, C in pixels -> joint state q, its covariance, the tip.

Maximum a posteriori q from the seen points (undistorted, weighted by their pixel noise) and
a Gaussian prior from the encoders, by damped Gauss-Newton on the joint limits, warm started;
points gated before and after the fit; the covariance the inverse information at the
solution. The method, step by step, is in ``docs/estimator.md`` (after Reilink et al. 2013).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import sym3
from .camera import MIN_DEPTH_MM, CameraModel
from .estimate import (
    EstimateReason,
    PointStatus,
    PoseEstimate,
    TrackerSettings,
    agrees,
    chi2_2dof_threshold,
    chi2_3dof_threshold,
    encoder_reading,
)
from .fit import Evaluation, Prior, evaluate, free_joints
from .model import InstrumentModel
from .modelerror import residual_spread
from .motion import ConstantVelocity
from .observe import observations
from .selfcal import ModelTerms

__all__ = ["EstimateReason", "PointStatus", "PoseEstimate", "Tracker", "TrackerSettings",
           "chi2_2dof_threshold"]


class _Offset(NamedTuple):
    """A valid plain fit's offset from the encoders, as a later frame is refitted with it."""

    time_s: float
    offset: np.ndarray  # (3,) the fit's joints minus the encoders'
    cov: np.ndarray  # (3, 3) its covariance
    points: str  # the points the fit used, e.g. "ABC"


class Tracker:
    """Per-instrument tracker; keeps only the last estimate and encoder reading."""

    def __init__(self, model: InstrumentModel, camera: CameraModel,
                 settings: TrackerSettings = TrackerSettings()) -> None:
        self.model = model
        self.camera = camera
        self.settings = settings
        self._prior_info_t = tuple(1.0 / s**2 for s in settings.prior_std)
        self._gate_var_t = tuple((s * settings.gate_prior_scale) ** 2
                                 for s in settings.prior_std)
        self._prior_var_t = tuple(s * s for s in settings.prior_std)
        self._gate_threshold = chi2_2dof_threshold(settings.gate_probability)
        self._prior_gate = chi2_3dof_threshold(settings.gate_probability)
        self._lo_t = tuple(float(x) for x in model.limits.lower)
        self._hi_t = tuple(float(x) for x in model.limits.upper)
        self._lower = np.asarray(model.limits.lower, dtype=float)
        self._upper = np.asarray(model.limits.upper, dtype=float)
        self._range_variance = np.square(0.5 * (self._upper - self._lower))
        # per-frame buffers
        self._eval: Evaluation | None = None  # the fit's last evaluation
        self._obs_in_front: list[tuple] = []
        # each point's whitening of a pixel displacement, as `observe.observations` made it
        self._pixel_whitening: list[tuple] = [(0.0,) * 4] * 3
        # the model's share of the tip: its considered spread, or what is learnt of it
        self.model_terms = ModelTerms(model, camera, settings.model_error,
                                      settings.learn_model)
        self._last_q: tuple[float, float, float] | None = None
        self._last_q_encoder: tuple[float, float, float] | None = None
        self._offset: _Offset | None = None  # the last valid plain fit's
        # without encoders, the prior from the last estimates (`motion`)
        self._motion = ConstantVelocity(settings.motion_acceleration, settings.motion_speed,
                                        self._clip)
        self._prior_cov0 = np.diag(self._prior_var_t)
        p0, p1, p2 = self._prior_info_t
        self._diag_info = (p0, 0.0, 0.0, p1, 0.0, p2)  # the plain prior's, as ``Prior``

    def predict(self, q_encoder: np.ndarray | None = None) -> np.ndarray:
        """The joints expected in the next frame: the last estimate moved by the encoders
        since, else the encoders (what a detector centres its search on), (3,)."""
        q_enc = encoder_reading(q_encoder, self._lo_t, self._hi_t, self.settings.prior_std)
        return np.array(self._initial_q(q_enc))

    def reset(self) -> None:
        """Forget the last estimate (after a lost track or a re-homing)."""
        self._last_q = None
        self._last_q_encoder = None
        self._offset = None
        self._motion.reset()
        self.model_terms.reset()

    @property
    def tracking(self) -> bool:
        """Whether the tracker has a last estimate to predict from."""
        return self._last_q is not None

    def seed(self, q) -> None:
        """Start the next fit from ``q`` (3,) as if it were the last estimate: a pose found
        without the encoders (`acquire.Acquirer`)."""
        self._last_q = self._clip(tuple(float(x) for x in q))
        self._last_q_encoder = None
        self._offset = None
        self._motion.reset()

    def last_whitened_residuals(self) -> list[float]:
        """Each used point's squared residual in its own sigmas at the last fit (empty
        without one)."""
        return list(self._eval.e2) if self._eval is not None else []

    # -- the per-frame entry point -------------------------------------------------------
    def update(self, pixels: np.ndarray, sigma_px, q_encoder: np.ndarray | None = None,
               time_s: float = math.nan, pixel_cov: np.ndarray | None = None,
               carry: bool = True) -> PoseEstimate:
        """Estimate from one frame.

        ``pixels`` : array (3, 2) -- A, B, C in pixels, NaN rows for points not seen.
        ``sigma_px`` : float or array (3,) -- pixel noise of each point (1 sigma).
        ``q_encoder`` : array (3,) or None -- q predicted from the motor encoders at the
        frame's capture time; gives the prior, the branch and the gate.
        ``pixel_cov`` : array (3, 2, 2) or None -- full pixel covariances instead of
        ``sigma_px``, for measurements that pin a point in one image direction only (an
        edge, a silhouette's centre line).
        ``carry`` : False keeps this frame from being refitted with a carried offset (the
        module's note): the detector has reason to doubt its points (one predicted behind
        another instrument, where what it measured may be that instrument's silhouette).
        """
        uv = np.asarray(pixels, dtype=float).tolist()
        if pixel_cov is not None:
            cov = np.asarray(pixel_cov, dtype=float).reshape(3, 2, 2)
            sigma = tuple(math.sqrt(max(c[0, 0], c[1, 1])) if np.all(np.isfinite(c)) else
                          math.nan for c in cov)
        elif np.ndim(sigma_px) == 0:
            sigma = (float(sigma_px),) * 3
        else:
            sigma = tuple(float(s) for s in np.asarray(sigma_px, dtype=float).reshape(3))
        # a broken encoder reading must not steer the estimate: no prior then
        q_enc = encoder_reading(q_encoder, self._lo_t, self._hi_t, self.settings.prior_std)
        prior = Prior(q_enc, self._diag_info) if q_enc is not None else \
            self._motion.prior(time_s)
        status = [PointStatus.USED] * 3
        obs = observations(self.camera, uv, sigma, status, self._pixel_whitening,
                           None if pixel_cov is None else cov)
        q = self._initial_q(q_enc)
        if q_enc is not None and obs:
            # the gate stays on the encoders and the plain spread: a carried offset is no
            # ground to reject a point on (a direction reversal changes it)
            obs = self._gate(self._clip(q_enc), obs, status, self._gate_var_t)
            if len(obs) == 1:
                # a lone point has no other to be checked against: it must agree with the
                # encoders within their stated spread, not the widened one
                obs = self._gate(self._clip(q_enc), obs, status, self._prior_var_t, lone=True)
        q, iterations, converged = self._solve(q, prior, obs, status)
        if len(obs) > 1 and (prior is not None or len(obs) > 2) and self._eval is not None \
                and max(self._eval.e2) > self._gate_threshold \
                and not self._explained_by_model(q, obs, uv):
            q, obs, more, converged = self._drop_outlier(
                q, prior, obs, status, try_each=len(obs) == 3 and pixel_cov is None,
                informative=q_enc is None)
            iterations += more
        estimate = self._finish(q, prior, q_enc, obs, sigma, status, iterations, converged,
                                time_s, plain=True, uv=uv, loose=pixel_cov is not None)
        if carry and estimate.reason is EstimateReason.UNCERTAIN and obs:
            carried = self._carried_prior(q_enc, time_s, estimate.points_used)
            if carried is not None and agrees(estimate, *carried):
                mean, C = carried
                info = np.linalg.inv(C)
                refit = Prior(mean, (info[0, 0], info[0, 1], info[0, 2], info[1, 1],
                                      info[1, 2], info[2, 2]))
                q, more, converged = self._solve(q, refit, obs, status)
                estimate = self._finish(q, refit, q_enc, obs, sigma, status, iterations + more,
                                        converged, time_s, plain=False, uv=uv)
        return estimate

    def _slid(self, q, q_enc) -> bool:
        """Whether a fit of points each measured in one direction (marker-less; the caller
        asks only for those) lies beyond the encoders' prior at the gate's probability
        (chi-square, 3 dof): the prior holds what they leave free, and a fit that far from
        it slid (`bench images` seed 4's hard scene: a marker-less fit at the insertion's
        limit, 2.3 mm from the encoders, 5.6 mm from the truth). Marker points pin a pose
        well enough to overrule the encoders."""
        if q_enc is None:
            return False
        return sum((a - b) ** 2 / v for a, b, v in zip(q, q_enc, self._prior_var_t,
                                                       strict=True)) > self._prior_gate

    def _residual_fails(self, q, obs, uv) -> bool:
        """Whether a used point's residual at the final fit lies beyond the chi-square gate
        of its own noise and the model's spread (`_explained_by_model`): the points do not
        fit the model at any pose, and the estimate is not valid (a fit held to the near
        shaft with a residual of 12 px, one of 156 px, were reported valid before)."""
        ev = self._eval
        if not obs or ev is None or ev.q != q or max(ev.e2) <= self._gate_threshold:
            return False
        return not self._explained_by_model(q, obs, uv)

    def _explained_by_model(self, q, obs, uv) -> bool:
        """Whether every point's residual after the fit lies within what the pixel noise and
        the model's spread together explain (the same chi-square gate): then none is an
        outlier. Without a model spread, never (the plain test has spoken)."""
        ev = self._eval
        if self.settings.model_error.exact or ev is None or ev.q != q:
            return False
        cov_q = sym3.inverse_psd(ev.A, self._range_variance)
        spread = residual_spread(self.model, self.camera, self.settings.model_error, ev, obs,
                                 uv, self._pixel_whitening, cov_q)
        for (r0, r1), C in zip(ev.r, spread, strict=True):
            a, b, d = 1.0 + C[0, 0], C[0, 1], 1.0 + C[1, 1]
            if (d * r0 * r0 - 2.0 * b * r0 * r1 + a * r1 * r1) / (a * d - b * b) \
                    > self._gate_threshold:
                return False
        return True

    def _carried_prior(self, q_enc, time_s: float, points: str):
        """The carried prior for this frame, ``(mean, covariance)`` (module's note), or None
        when there is none for a frame of these ``points``."""
        tau, carried = self.settings.offset_correlation_s, self._offset
        if q_enc is None or carried is None or not tau > 0 or carried.points != points:
            return None
        dt = time_s - carried.time_s
        if not (math.isfinite(dt) and dt >= 0.0):
            return None
        a = math.exp(-dt / tau)
        mean = tuple(e + a * o for e, o in zip(q_enc, carried.offset.tolist(), strict=True))
        return mean, (a * a) * carried.cov + (1.0 - a * a) * self._prior_cov0

    # -- steps -------------------------------------------------------------------------
    def _drop_outlier(self, q, prior, obs, status, try_each: bool, informative: bool = False):
        """One point failed the residual test after the fit: drop one and refit. Returns
        (q, the points kept, iterations, converged).

        The outlier need not be the point left with the largest residual: a biased point
        pulls the fit and can leave the residual on another. With ``try_each`` (three
        marker points), each is left out in turn and the one whose removal leaves the other
        two (and the prior) most consistent goes. Not with two points, where either one
        alone fits the prior about as well; nor with points measured in one direction only
        (``pixel_cov``), which constrain unequally, so that their costs do not compare.
        There the largest residual goes. ``informative`` (without encoders, whose prior
        would bound a loose point): of the subsets that pass the test, the one that pins the
        tip down best; a loose point (a blob merged with another, its sigma large) fits
        anything, and would win by its low cost."""
        assert self._eval is not None  # the fit that found an outlier evaluated it
        e2, iterations, best = self._eval.e2, 0, None
        if try_each:
            for k in range(len(obs)):
                rest = obs[:k] + obs[k + 1:]
                q_k, more, converged_k = self._solve(q, prior, rest, status)
                iterations += more
                ev = self._eval
                if ev is None:
                    continue
                passes = informative and max(ev.e2) <= self._gate_threshold
                rank = (not passes, self._tip_variance(ev) if passes else ev.cost)
                if best is None or rank < best[0]:
                    best = (rank, k, q_k, converged_k, ev, rest)
        if best is not None:
            _, k, q, converged, self._eval, rest = best
        else:
            k = max(range(len(obs)), key=e2.__getitem__)
            rest = obs[:k] + obs[k + 1:]
            q, more, converged = self._solve(q, prior, rest, status)
            iterations += more
        status[obs[k][0]] = PointStatus.RESIDUAL
        return q, rest, iterations, converged

    def _tip_variance(self, ev: Evaluation) -> float:
        """The trace of the tip's covariance from the fit ``ev``'s information."""
        cov_q = sym3.inverse_psd(ev.A, self._range_variance)
        J = np.array(ev.columns[2]).T  # dC/dq
        return float(np.trace(J @ cov_q @ J.T))

    def _initial_q(self, q_enc) -> tuple[float, float, float]:
        last, last_enc = self._last_q, self._last_q_encoder
        if last is not None:
            if q_enc is not None and last_enc is not None:  # the motors moved since
                return self._clip(tuple(a + p - e for a, p, e in zip(last, q_enc, last_enc,
                                                                       strict=True)))
            return last
        if q_enc is not None:
            return self._clip(q_enc)
        # cold start without encoders: mid-range, slightly bent so roll is observable
        lo, hi = self._lo_t, self._hi_t
        return (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.25 * hi[2])

    def _clip(self, q) -> tuple[float, float, float]:
        lo, hi = self._lo_t, self._hi_t
        return (min(max(q[0], lo[0]), hi[0]), min(max(q[1], lo[1]), hi[1]),
                min(max(q[2], lo[2]), hi[2]))

    def _solve(self, q, prior, obs, status):
        """Projected Levenberg-Marquardt from q; returns (q, iterations, converged)."""
        if not obs:
            self._eval: Evaluation | None = None  # the fit's last evaluation
            return (q if prior is None else self._clip(prior.mean)), 0, prior is not None
        ev = evaluate(self.model, q, prior, obs)
        if ev is None:  # the start itself puts a point behind the camera
            ev = self._retry_without_behind(q, prior, obs, status)
            if ev is None:
                return self._solve(q, prior, [], status)
            obs = self._obs_in_front
        mu = 1e-3
        tol = self.settings.step_tolerance
        for it in range(1, self.settings.max_iterations + 1):
            cost = ev.cost
            A, g = free_joints(q, ev.A, ev.g, self._lo_t, self._hi_t)
            step = sym3.solve_damped(A, g, mu)
            q_new = self._clip((q[0] + step[0], q[1] + step[1], q[2] + step[2]))
            # converged when the step that is left (inside the limits) is negligible
            if max(abs(q_new[0] - q[0]) * 0.1, abs(q_new[1] - q[1]),
                   abs(q_new[2] - q[2])) < tol:
                self._eval = ev
                return q, it, True
            ev_new = evaluate(self.model, q_new, prior, obs)
            if ev_new is not None and ev_new.cost <= cost:
                q, ev = q_new, ev_new
                mu = max(mu * 0.3, 1e-9)
            else:
                mu *= 10.0
                if mu > 1e8:  # no descent left: converged if the gradient is negligible
                    break
        self._eval = ev
        A, g = free_joints(q, ev.A, ev.g, self._lo_t, self._hi_t)
        return q, self.settings.max_iterations, sym3.newton_decrement(A, g) < 1e-6

    def _retry_without_behind(self, q, prior, obs, status):
        kinematics = self.model.kinematics(q[0], q[1], q[2])
        front = []
        for o in obs:
            if kinematics[0][o[0]][2] > MIN_DEPTH_MM:
                front.append(o)
            else:
                status[o[0]] = PointStatus.BEHIND_CAMERA
        obs[:] = front
        self._obs_in_front = front
        return evaluate(self.model, q, prior, front, kinematics) if front else None

    def _gate(self, q_pred, obs, status, variance, lone: bool = False) -> list[tuple]:
        """Drop points whose innovation against the encoder prediction is implausible:
        ``r^T S^-1 r`` above the gate, ``S = I + H diag(variance) H^T``. ``lone``: the last
        point; when it fails, nothing is kept."""
        kinematics = self.model.kinematics(*q_pred)
        front = []
        for o in obs:
            if kinematics[0][o[0]][2] > MIN_DEPTH_MM:
                front.append(o)
            else:
                status[o[0]] = PointStatus.BEHIND_CAMERA
        if not front:
            return front
        ev = evaluate(self.model, q_pred, None, front, kinematics)
        if ev is None:  # not reached: every point in front was checked to be in front
            return front
        v0, v1, v2 = variance
        kept = []
        for o, (h0, h1), (r0, r1) in zip(front, ev.H, ev.r, strict=True):
            s00 = 1.0 + v0 * h0[0] * h0[0] + v1 * h0[1] * h0[1] + v2 * h0[2] * h0[2]
            s01 = v0 * h0[0] * h1[0] + v1 * h0[1] * h1[1] + v2 * h0[2] * h1[2]
            s11 = 1.0 + v0 * h1[0] * h1[0] + v1 * h1[1] * h1[1] + v2 * h1[2] * h1[2]
            d2 = (s11 * r0 * r0 - 2.0 * s01 * r0 * r1 + s00 * r1 * r1) / (s00 * s11 - s01 * s01)
            if d2 > self._gate_threshold:
                status[o[0]] = PointStatus.GATED
            else:
                kept.append(o)
        if not kept and not lone:
            # Every point disagrees with the prediction: the prediction is the suspect (a
            # slipped cable, a stale encoder), not three detections at once. Fit them all and
            # let the residual test after the fit judge.
            for o in front:
                status[o[0]] = PointStatus.USED
            return front
        return kept

    def _finish(self, q, prior, q_enc, obs, sigma, status, iterations, converged, time_s,
                plain: bool, uv, loose: bool = False):
        """``prior``: the fit's `Prior` (None without encoders); ``q_enc`` the encoders;
        ``plain``: the prior is the encoders' own, not a carried offset; ``uv`` the
        frame's pixels; ``loose``: each point measured in one direction (`_slid`)."""
        for o in obs:
            status[o[0]] = PointStatus.USED
        ev = self._eval if obs else None
        residual = math.nan
        if ev is not None:
            A = ev.A
            # whitened residuals are in sigmas: back to (linearised) pixels
            residual = math.sqrt(sum(e * sigma[o[0]] ** 2 for e, o in zip(ev.e2, obs,
                                                                          strict=True))
                                 / len(obs))
        else:
            A = (0.0,) * 6 if prior is None else prior.info
        q_arr = np.array(q, dtype=float)
        cov_q = sym3.inverse_psd(A, self._range_variance)
        # the fit's last evaluation was at q: its kinematics are the solution's
        points, columns = (ev.points, ev.columns) if ev is not None and ev.q == q else \
            self.model.kinematics(q[0], q[1], q[2])
        J_tip = np.array(columns[2]).T  # dC/dq, (3, 3)
        cov_tip = J_tip @ cov_q @ J_tip.T
        used = len(obs)
        if used == 0:
            reason = EstimateReason.NO_POINTS
        elif q_enc is None and used < 2:
            reason = EstimateReason.TOO_FEW_POINTS
        elif not converged:
            reason = EstimateReason.NOT_CONVERGED
        elif self._residual_fails(q, obs, uv) or (plain and loose and self._slid(q, q_enc)):
            reason = EstimateReason.RESIDUAL
        elif not cov_tip.trace() <= self.settings.max_tip_std_mm**2:
            reason = EstimateReason.UNCERTAIN
        else:
            reason = EstimateReason.OK
        valid = reason is EstimateReason.OK
        tip = points[2]
        if ev is not None and ev.q == q and not self.settings.model_error.exact:
            # what the model may be off by, beside the noise (judged valid on the noise).
            # A motion prior is earlier fits, which the same model error moved the same
            # way: it holds the bias, so the model's effect is this frame's points' alone
            cov_q_model = cov_q if q_enc is not None or prior is None else sym3.inverse_psd(
                tuple(a - p for a, p in zip(A, prior.info, strict=True)), self._range_variance)
            teach = valid and plain and q_enc is not None and len(obs) == 3
            correction, cov_model = self.model_terms.at(
                q, ev, obs, uv, self._pixel_whitening, cov_q_model, teach, time_s,
                (q_enc[0], self.settings.prior_std[0]) if teach else None)
            cov_tip = cov_tip + cov_model
            if correction is not None:
                tip = [a + c for a, c in zip(tip, correction.tolist(), strict=True)]
        if reason in (EstimateReason.OK, EstimateReason.UNCERTAIN):
            # an uncertain fit still predicts the next frame better than the encoders alone
            # (which stay the prior either way)
            self._last_q = tuple(q)
            self._last_q_encoder = q_enc
            # without encoders, the next frame's prior (`motion`)
            if q_enc is None:
                self._motion.update(time_s, q, cov_q)
            else:
                self._motion.reset()
        estimate = PoseEstimate(q=q_arr, cov_q=cov_q, p_cam_tip=np.array(tip),
                                cov_tip=cov_tip, residual_px=residual, point_status=tuple(status),
                                valid=valid, reason=reason, iterations=iterations,
                                time_s=time_s, model=self.model_terms.learnt())
        if valid and plain and q_enc is not None and math.isfinite(time_s):
            # what a later uncertain frame of the same points is refitted with
            self._offset = _Offset(time_s, q_arr - np.array(q_enc), cov_q,
                                   estimate.points_used)
        return estimate
