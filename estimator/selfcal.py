"""What the model gets wrong, learnt online from what the fits leave unexplained.

Three points give six image coordinates a frame for three joints. The residual a fit leaves
is what the model got wrong, and noise. For a fit with whitened Jacobian ``H``, information
``S`` and the model parameters' whitened effect ``E`` (`modelerror.sensitivity`), a
parameter error ``theta`` leaves the residual ``r = P E theta + noise`` in the part
``P = I - H H^+`` no joint can take up. The encoders' insertion is one more row of that
residual (whitened by its prior's spread, ``E`` zero: the model does not move the encoders):
the camera sees insertion mostly along its line of sight, so what the model gets wrong there
(the exit's play, the focal length) moves the fit's insertion away from the encoders', and
only they tell it. Insertion only: the station's prior for roll and bending carries the
law's offset, learnt from the estimates themselves (`servo.station.PRIOR_SLOW_OFFSET`), and
their backlash is a bias of its own, which ``P`` removes (it moves the fit along ``H``
only). So each frame adds ``(P E)^T (P E)`` to the information on theta and
``(P E)^T P r`` to its evidence, and the estimate is the posterior mean from the declared
spread (`ModelError`, zero mean):

- **each frame counts for at most ``dt / correlation_s`` of an independent one**:
  consecutive frames of a slow motion repeat one another, and an error not in the
  parametrisation (a detector's bias, a bend that is not planar) would otherwise look like
  evidence many times over;
- **the encoders' row counts by travel, not time**: their error (what the transmission's
  model leaves of the backlash, a lead error) stays the same while the insertion stands
  still, so their row is weighed by the share of ``ENCODER_TRAVEL_SIGMAS`` of their spread
  the insertion travelled in ``correlation_s``; held still, it teaches nothing;
- **everything learnt fades** with ``memory_s``, so a parameter that drifts is followed and a
  stretch of motion that says nothing of a parameter leaves it where it was, its spread
  growing back towards the declared one only as the evidence fades;
- **theta is clipped** to `CLIP_SIGMAS` of the declared spread, and a parameter pinned there
  is reported (`pinned`), not hidden;
- **only good fits teach**: the tracker passes a frame only when it is valid (its residual
  test passed), fitted on the encoders' own prior, with three points; and a frame whose
  residual the learnt model and the noise do not explain (`EXPLAINED_CHI2`) teaches
  nothing (`rejected`; 3 degrees of freedom, 4 with the encoders' row).

The tip is corrected by ``-G theta`` (``G``: the tip's error per unit of each parameter, the
same first-order effect the considered covariance uses) and its covariance takes the
posterior's ``G Sigma G^T`` instead of the declared spread's, once the learnt model is
trusted (`ModelLearner.trusted`): it must have explained each frame, before learning from
it, better than the calibrated model, by more than twice the spread of that gain. A model
fitted to noise explains the next frames worse. Re-initialising the tracker resets all
of it.
"""

from __future__ import annotations

import math

import numpy as np

from .camera import CameraModel
from .consistency import CHI2_3_99, CHI2_4_99
from .estimate import LearntModel
from .fit import Evaluation
from .model import InstrumentModel
from .modelerror import PARAMETERS, ModelError, sensitivity

__all__ = ["CLIP_SIGMAS", "ModelLearner", "ModelTerms"]

CLIP_SIGMAS = 3.0
# six coordinates (and the encoders' insertion), three joints: 3 (4) degrees of freedom
EXPLAINED_CHI2 = {3: CHI2_3_99, 4: CHI2_4_99}
# the encoders' error is independent again once the insertion has travelled this many of
# their spreads (the backlash band is two: 1 mm of it at the shipped 0.5 mm)
ENCODER_TRAVEL_SIGMAS = 2.0
# how far the pose may move before the model's share of the covariance is computed again
# (insertion mm, roll rad, bending rad), without a learner
REUSE = (0.25, 0.01, 0.01)


class ModelLearner:
    """The model's parameters (`PARAMETERS`) with their covariance, from the fits."""

    def __init__(self, error: ModelError, correlation_s: float = 0.5,
                 memory_s: float = 120.0) -> None:
        if not (correlation_s > 0 and memory_s > 0):
            raise ValueError(f"learner correlation {correlation_s} s, memory {memory_s} s: "
                             "both must be > 0")
        v = error.variances()
        self.active = np.flatnonzero(v > 0)
        self._prior_info = np.diag(1.0 / v[self.active])
        self.bound = CLIP_SIGMAS * np.sqrt(v)
        self.correlation_s, self.memory_s = correlation_s, memory_s
        self.reset()

    def reset(self) -> None:
        """Back to the declared spread: nothing learnt."""
        k = len(self.active)
        self._info = np.zeros((k, k))
        self._evidence = np.zeros(k)
        self.theta = np.zeros(len(PARAMETERS))
        self.cov = np.zeros((len(PARAMETERS),) * 2)
        self.cov[np.ix_(self.active, self.active)] = np.linalg.inv(self._prior_info)
        self.pinned = np.zeros(len(PARAMETERS), bool)
        self.frames = 0
        self.rejected = 0  # frames whose residual the learnt model did not explain
        self._last_s: float | None = None
        # each frame's residual, before it is learnt from, with the model learnt so far
        # against without: the faded sum of what the model took off it, and of its square
        self._gain = self._gain2 = 0.0
        self._learnt: LearntModel | None = None  # `learnt`, until the next update

    def update(self, effects: list, r: list, H: list, time_s: float) -> bool:
        """One fit's evidence: ``effects`` (E's rows), ``r`` its whitened residuals and
        ``H`` its Jacobian's rows, in the same order (six image rows, and the encoders' when
        they count). False (nothing learnt) for a frame without a time, out of order, or
        whose numbers are not finite."""
        if not math.isfinite(time_s) or not self.active.size:
            return False
        dt = self.correlation_s if self._last_s is None else time_s - self._last_s
        E = np.asarray(effects, float)[:, self.active]
        Hm, rv = np.asarray(H, float), np.asarray(r, float)
        if not (dt > 0 and np.isfinite(E).all() and np.isfinite(Hm).all()
                and np.isfinite(rv).all()):
            return False
        perp = np.eye(len(Hm)) - Hm @ np.linalg.pinv(Hm, rcond=1e-6)
        PE = perp @ E
        # what the learnt model and the noise predict of the residual no joint takes up: a
        # frame they do not explain (a detection biased by something not in the model)
        # teaches nothing
        k = self.active
        s0 = perp @ rv
        s = s0 - PE @ self.theta[k]
        C = perp + PE @ self.cov[np.ix_(k, k)] @ PE.T
        limit = EXPLAINED_CHI2.get(len(Hm) - 3)
        if limit is None or float(s @ np.linalg.pinv(C, rcond=1e-9, hermitian=True) @ s) \
                > limit:
            self.rejected += 1
            return False
        gain = float(s0 @ s0 - s @ s)
        weight = min(1.0, dt / self.correlation_s)
        fade = math.exp(-dt / self.memory_s)
        self._gain = fade * self._gain + weight * gain
        self._gain2 = fade * self._gain2 + weight * gain * gain
        self._last_s = time_s
        self._info = fade * self._info + weight * (PE.T @ PE)
        self._evidence = fade * self._evidence + weight * (PE.T @ (perp @ rv))
        post = np.linalg.inv(self._prior_info + self._info)
        theta = post @ self._evidence
        bound = self.bound[self.active]
        self.pinned[:] = False
        self.pinned[self.active] = np.abs(theta) >= bound
        self.theta[:] = 0.0
        self.theta[self.active] = np.clip(theta, -bound, bound)
        self.cov[np.ix_(self.active, self.active)] = post
        self.frames += 1
        self._learnt = None
        return True

    @property
    def trusted(self) -> bool:
        """Whether the model learnt so far has explained the frames it then learnt from
        better than the calibrated one: the faded sum of what it took off each frame's
        residual, before learning from it, more than twice its own spread. A model fitted
        to noise makes the next frames' residuals larger, not smaller."""
        return self._gain > 2.0 * math.sqrt(self._gain2)

    def std(self) -> np.ndarray:
        """Each parameter's posterior 1 sigma (`PARAMETERS` order)."""
        return np.sqrt(np.diag(self.cov))

    def learnt(self) -> LearntModel:
        """The state as published with every estimate: made again only after an update
        (most frames of a tracker that learns read it unchanged)."""
        if self._learnt is None:
            self._learnt = LearntModel(tuple(self.theta.tolist()),
                                       tuple(self.std().tolist()),
                                       tuple(bool(p) for p in self.pinned), self.frames,
                                       self.trusted)
        return self._learnt


class ModelTerms:
    """The model's share of a fit's tip: (a correction or None, its covariance), with the
    `ModelLearner` when asked for, else the considered covariance of the declared spread,
    reused while the pose stays within `REUSE` of the last and the same points are used
    (the effect is smooth in q, a first-order figure itself, and computing it doubled the
    frame)."""

    def __init__(self, model: InstrumentModel, camera: CameraModel, error: ModelError,
                 learn: bool, correlation_s: float = 0.5, memory_s: float = 120.0) -> None:
        self.model, self.camera, self.error = model, camera, error
        self._variances = error.variances()
        self.learner = ModelLearner(error, correlation_s, memory_s) \
            if learn and not error.exact else None
        self._last: tuple | None = None  # (points used, q, the tip's covariance)
        self._encoders: tuple[float, float] | None = None  # last taught: (time s, insertion)

    def reset(self) -> None:
        self._encoders = None
        if self.learner is not None:
            self.learner.reset()

    def learnt(self) -> LearntModel | None:
        return None if self.learner is None else self.learner.learnt()

    def at(self, q, ev: Evaluation, obs: list[tuple], uv: list, whitening: list,
           cov_q: np.ndarray, teach: bool, time_s: float,
           encoder: tuple[float, float] | None = None
           ) -> tuple[np.ndarray | None, np.ndarray]:
        """For the fit ``ev`` at ``q`` of the points ``obs`` seen at ``uv``; ``teach``: this
        fit's residual is evidence (`ModelLearner.update`), with ``encoder``'s (the
        encoders' insertion, its 1 sigma: the fit's prior) when given."""
        used = tuple(o[0] for o in obs)
        learner, last = self.learner, self._last
        if learner is None and last is not None and last[0] == used and all(
                abs(a - b) <= r for a, b, r in zip(q, last[1], REUSE, strict=True)):
            return None, last[2]
        effects: list | None = [] if learner is not None and teach else None
        G = sensitivity(self.model, self.camera, ev, obs, uv, whitening, cov_q, effects)
        if learner is None:
            cov = (G * self._variances) @ G.T
            self._last = (used, tuple(q), cov)
            return None, cov
        if effects:
            r = [x for pair in ev.r for x in pair]
            H = [row for pair in ev.H for row in pair]
            row = self._encoder_row(q, encoder, time_s)
            if row is not None:
                effects.append([0.0] * len(PARAMETERS))
                H.append(row[0])
                r.append(row[1])
            learner.update(effects, r, H, time_s)
        if not learner.trusted:  # the declared spread's, as without a learner
            return None, (G * self._variances) @ G.T
        return -(G @ learner.theta), G @ learner.cov @ G.T

    def _encoder_row(self, q, encoder: tuple[float, float] | None, time_s: float
                     ) -> tuple[tuple[float, float, float], float] | None:
        """The encoders' insertion as the learner's row (its Jacobian row, its whitened
        residual), weighed by the share of `ENCODER_TRAVEL_SIGMAS` spreads it travelled
        in the learner's correlation time since the last frame taught; None without it."""
        last = self._encoders
        if encoder is None or self.learner is None:
            return None
        q1, std = encoder
        self._encoders = (time_s, q1)
        if last is None or not (time_s > last[0] and std > 0):
            return None
        speed = abs(q1 - last[1]) / (time_s - last[0])
        share = min(1.0, speed * self.learner.correlation_s / (ENCODER_TRAVEL_SIGMAS * std))
        w = math.sqrt(share) / std
        if not w > 0:
            return None
        return (w, 0.0, 0.0), w * (q1 - float(q[0]))
