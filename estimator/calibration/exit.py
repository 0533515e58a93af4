"""Channel exits from images of the instruments at known joint positions.

For each instrument, the pose ``T_cam_exit`` of its channel exit (and optionally its bending
length and the offsets of B and C) is the joint least-squares fit of the model's projected
A, B, C to the markers detected in every frame, the joints read from the motors:

    min over theta  sum_frames sum_markers rho(|pi(f(q_k - s_k h + delta; theta)) - uv_k|^2
                                                / sigma^2)

with ``T_cam_exit = T_nominal @ exp(xi)`` (a twist in the exit frame), ``s_k`` the side
each joint approached its value from (+1 from below, -1 from above), ``h`` the half
backlash per joint, ``delta = (0, 0, d3)`` the bending reading's offset, and ``rho`` Huber's
loss, so that a misdetected marker pulls with a bounded force. Detection and fit run twice:
the second detection predicts the markers from the first fit.

What the images can and cannot tell:

- the frames must be taken quasi-statically, each joint approaching its value from a known
  side: the backlash then leaves each joint the offset ``-s h`` instead of a random one;
- with every pose taken from both sides (the default procedure), ``h`` is fitted: the
  backlash is measured, and the exit is the physical one;
- from one side only, ``h`` cannot be told from the exit: a constant insertion or roll offset
  is exactly a shift of the exit along, or a turn about, its own axis. It is then absorbed
  into ``T_cam_exit``, the exit as the encoders see it from that side, biased by half the
  backlash (0.5 mm and 3 deg with the default transmission);
- a constant bending offset is not such a motion (the bend turns with the roll), so ``d3`` is
  fitted either way, and reported with the rest;
- roll is unseen when the instrument is straight, so bent frames at several rolls are needed;
- the bending length: a real section's curvature is not uniform, and the constant-curvature
  arc that best matches it is shorter or longer than the section (about 5 % shorter for
  curvature varying +/-15 % along it). Fitting the exit with the configured length then
  moves the exit along its axis to make up for it (1.6 mm for that section), and the model
  misses the tip at other bends. By default ("auto") the fit is tried with the length free
  on the final detections, and the length is fitted only when the configured one is
  rejected (more than ``bending_length_z`` standard deviations away): where the configured
  length is right, freeing it only lets the detector's biases move it.

Standard deviations: the larger of the Gauss-Newton covariance at the solution (scaled by
the residual variance) and the cluster-robust one with each frame a cluster. A fit whose
position or angle standard deviation exceeds the caller's bounds is refused as degenerate
instead of written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..camera import CameraModel
from ..detect import DetectorSettings, MarkerDetector
from ..markers import MarkerSet
from ..model import InstrumentGeometry, InstrumentModel, JointLimits
from ..se3 import exp_twist
from .errors import CalibrationError

__all__ = ["ExitCalibration", "ExitOptions", "calibrate_exits", "calibration_poses",
           "fit_exit"]


@dataclass(frozen=True)
class ExitOptions:
    """What to fit beyond the exit pose, and when to refuse a result."""

    fit_bending_length: bool | str = "auto"
    fit_marker_offsets: bool = False
    fit_bending_offset: bool = True
    min_frames: int = 8
    min_insertion_span_mm: float = 3.0
    min_bending_span_rad: float = 0.4
    min_roll_span_rad: float = 0.8  # over the bent frames (|q3| > 0.2 rad)
    max_position_std_mm: float = 0.5
    max_angle_std_deg: float = 0.5
    # Huber knee in pixel sigmas: of 1, 1.5, 2 and 3, 1 fitted the exits best over four seeds
    # (the detector's biased markers at strong bends pull least)
    loss_scale: float = 1.0
    # detect and fit this many times, each detection predicting the bands (where they lie,
    # how much of each shows, the visible-side correction) from the last fit. From the
    # 0.8 mm / 1.5 deg guess of `bench calibration`, seeds 0-5, the worst exit was
    # 0.194 mm / 0.246 deg after 2 rounds, 0.075 / 0.093 after 3, 0.056 / 0.079 after 4,
    # 0.067 / 0.075 after 6 (the detections' own scatter from there on), with tracking's
    # coarse view of the bands; with `detector`'s finer one, 0.053 / 0.070 after 4
    rounds: int = 4
    # "auto": the configured bending length is kept unless the images reject it, its fitted
    # value this many standard deviations away. Over seeds 0-5 of `bench calibration` (4
    # rounds), a section of uniform curvature gave at most 1.3 (the detector's biases);
    # curvature varying +/-15 % along it, at least 9.8
    bending_length_z: float = 6.5
    # the detector predicts each band's visible part from a finer view than in tracking
    # (36 facets a ring, rings 0.25 mm apart, full resolution: 7.7 ms a frame against
    # 2.5 ms): stills can afford it, and the fit cannot average out what the coarse view
    # gets wrong at a pose. On `bench calibration`'s stills (seed 1, at the true joints) the
    # detected axis points lie 0.91 px RMS from the true ones, against 1.56 px coarse
    detector: DetectorSettings = DetectorSettings(synthesis_scale=1.0, ring_facets=36,
                                                  ring_spacing_mm=0.25)

    def __post_init__(self) -> None:
        if self.fit_bending_length not in (True, False, "auto"):
            raise ValueError(f"fit_bending_length must be True, False or 'auto', not "
                             f"{self.fit_bending_length!r}")


@dataclass(frozen=True, eq=False)
class ExitCalibration:
    """One instrument's result: the calibrated ``geometry``, the bending reading's offset
    ``bending_offset_rad`` (model q3 = reading + offset), the ``backlash`` per joint (mm,
    rad, rad; NaN when every pose came from one side), 1-sigma of the exit position (mm,
    camera axes) and rotation (deg, about the exit's axes), of the other fitted parameters by
    name, the RMS reprojection error and per-frame RMS (px, NaN where nothing was seen), and
    the frames and markers used; ``bending_length_fitted`` whether the bending length was
    fitted (``"auto"`` decides by ``bending_length_z``, how many standard deviations the
    fitted length lay from the configured one, NaN when not tested)."""

    geometry: InstrumentGeometry
    bending_offset_rad: float
    backlash: np.ndarray
    position_std_mm: np.ndarray
    rotation_std_deg: np.ndarray
    other_std: dict
    rms_px: float
    frame_rms_px: np.ndarray
    frames_used: int
    markers_used: int
    bending_length_fitted: bool = False
    bending_length_z: float = math.nan


def calibration_poses(limits: JointLimits, insertion_mm=(8.0, 11.0, 14.0),
                      roll_rad=(-1.4, -0.7, 0.7, 1.4), bending_rad=(-0.8, -0.4, 0.4, 0.8),
                      roll_sign: float = 1.0) -> np.ndarray:
    """The poses to take, (K, 3): every insertion with the instrument straight, then bent
    both ways at every roll (roll is seen only when bent, and bends in several directions
    separate the exit's orientation from the bending section's). Clipped to ``limits``.
    ``roll_sign`` -1 mirrors the rolls, so that two instruments posed together bend apart
    instead of hiding each other's markers."""
    poses = []
    for q1 in insertion_mm:
        poses.append((q1, 0.0, 0.0))
        for q2 in roll_rad:
            poses += [(q1, roll_sign * q2, q3) for q3 in bending_rad]
    return np.array([limits.clip(np.array(p)) for p in poses])


def calibrate_exits(camera: CameraModel, geometries: list[InstrumentGeometry],
                    markers: list[MarkerSet], images: list[np.ndarray],
                    readings: list[list[np.ndarray]], sides: np.ndarray | None = None,
                    options: ExitOptions = ExitOptions()) -> list[ExitCalibration]:
    """Calibrate every instrument's exit. ``readings[k][i]``: the joints (3,) of instrument i
    in image k as the motors report them; ``sides[k]`` +1 when image k's joints came from
    below, -1 from above (default all +1); ``geometries`` the nominal ones (the fit's
    start)."""
    if len(readings) != len(images):
        raise CalibrationError(f"{len(images)} images but joint readings for {len(readings)}")
    q = np.array([[np.asarray(r, float) for r in row] for row in readings])  # (K, I, 3)
    if q.ndim != 3 or q.shape[1:] != (len(geometries), 3) or not np.all(np.isfinite(q)):
        raise CalibrationError("joint readings must give 3 finite joints per instrument per "
                               "image")
    side = np.ones(len(images)) if sides is None else np.asarray(sides, float)
    if side.shape != (len(images),) or not np.all(np.isin(side, (-1.0, 1.0))):
        raise CalibrationError("approach sides must be +1 (from below) or -1 (from above), "
                               "one per image")
    for i, g in enumerate(geometries):
        _check_spread(g.name, q[:, i], options)
    auto = options.fit_bending_length == "auto"
    fixed = replace(options, fit_bending_length=False) if auto else options
    results = _rounds(camera, geometries, markers, images, q, side, [fixed] * len(geometries),
                      None, max(1, options.rounds), options.detector)
    if not auto:
        return results
    # does the configured bending length fit? Fit it on the last round's detections
    uv, sigma = _detect(camera, [r.geometry for r in results], markers, images,
                        q + _shifts(results, side).transpose(1, 0, 2), options.detector)
    free = replace(options, fit_bending_length=True)
    z, refit = [], []
    for i, r in enumerate(results):
        trial = fit_exit(camera, geometries[i], r.geometry, r, q[:, i], side, uv[:, i],
                         sigma[:, i], free, refuse=False)
        std = trial.other_std["bending_length_mm"]
        z.append(abs(trial.geometry.bending_length_mm - geometries[i].bending_length_mm)
                 / std if std > 0 else math.inf)
        refit.append(trial if z[i] > options.bending_length_z else None)
    if any(t is not None for t in refit):
        per = [free if t is not None else fixed for t in refit]
        previous = [t if t is not None else r for t, r in zip(refit, results, strict=True)]
        results = _rounds(camera, geometries, markers, images, q, side, per, previous,
                          max(1, options.rounds), options.detector)
    return [replace(r, bending_length_z=float(zi)) for r, zi in zip(results, z, strict=True)]


def _shifts(results: list[ExitCalibration], side: np.ndarray) -> np.ndarray:
    """Per instrument, the shift (K, 3) from each reading to the model's joints."""
    return np.stack([-side[:, None] * np.nan_to_num(0.5 * r.backlash)
                     + np.array([0.0, 0.0, r.bending_offset_rad]) for r in results])


def _rounds(camera, geometries, markers, images, q, side, options: list[ExitOptions],
            previous: list[ExitCalibration] | None, rounds: int,
            detector: DetectorSettings = ExitOptions().detector) -> list[ExitCalibration]:
    """Detect and fit ``rounds`` times, each detection predicting the markers from the last
    fit; the first from ``previous`` (None: the nominal ``geometries``, no shifts).
    ``options`` per instrument; one ``detector`` for all, which are detected together."""
    if previous is None:
        results: list = [None] * len(geometries)
        current = list(geometries)
        shifts = np.zeros((len(geometries), len(images), 3))
    else:
        results, current = previous, [r.geometry for r in previous]
        shifts = _shifts(previous, side)
    for _ in range(rounds):
        uv, sigma = _detect(camera, current, markers, images, q + shifts.transpose(1, 0, 2),
                            detector)
        results = [fit_exit(camera, geometries[i], current[i], results[i], q[:, i], side,
                            uv[:, i], sigma[:, i], options[i])
                   for i in range(len(geometries))]
        current = [r.geometry for r in results]
        shifts = _shifts(results, side)
    return results


def _check_spread(name: str, q: np.ndarray, o: ExitOptions) -> None:
    span = np.ptp(q, axis=0)
    bent = np.abs(q[:, 2]) > 0.2
    roll_span = float(np.ptp(q[bent, 1])) if bent.sum() > 1 else 0.0
    problems = []
    if span[0] < o.min_insertion_span_mm:
        problems.append(f"insertion spans {span[0]:.2f} mm (need {o.min_insertion_span_mm})")
    if span[2] < o.min_bending_span_rad:
        problems.append(f"bending spans {span[2]:.2f} rad (need {o.min_bending_span_rad})")
    if roll_span < o.min_roll_span_rad:
        problems.append(f"roll spans {roll_span:.2f} rad over the bent frames "
                        f"(need {o.min_roll_span_rad})")
    if problems:
        raise CalibrationError(f"degenerate poses for {name}: " + "; ".join(problems))


def _detect(camera, geometries, markers, images, q, settings: DetectorSettings):
    """Markers in every image, predicted from the current geometry at joints ``q``."""
    models = [InstrumentModel(g) for g in geometries]
    uv = np.full((len(images), len(geometries), 3, 2), np.nan)
    sigma = np.full((len(images), len(geometries), 3), np.nan)
    for k, image in enumerate(images):
        # a fresh detector per frame: the frames are not a sequence, each is searched whole
        detector = MarkerDetector(camera, models, list(markers), settings)
        for i, det in enumerate(detector.detect(image, list(q[k]))):
            uv[k, i], sigma[k, i] = det.pixels, det.sigma_px
    return uv, sigma


def fit_exit(camera: CameraModel, nominal: InstrumentGeometry, start: InstrumentGeometry,
             previous: ExitCalibration | None, q: np.ndarray, side: np.ndarray,
             uv: np.ndarray, sigma: np.ndarray, o: ExitOptions,
             refuse: bool = True) -> ExitCalibration:
    """One instrument's fit to given observations: readings ``q`` (K, 3), approach sides
    (K,), marker pixels ``uv`` (K, 3, 2) NaN where unseen, their ``sigma`` (K, 3); started
    from ``start`` (and ``previous``' backlash and offset), parametrised from ``nominal``.
    ``o.fit_bending_length`` "auto" is False here; ``refuse`` False returns a fit
    that would be refused as degenerate (for a trial)."""
    seen = np.isfinite(uv[..., 0]) & np.isfinite(sigma) & (sigma > 0)
    frames = int(np.sum(seen.any(axis=1)))
    if frames < o.min_frames:
        raise CalibrationError(f"{nominal.name}: markers found in {frames} images, need "
                               f"{o.min_frames}")
    names = ["wx", "wy", "wz", "vx", "vy", "vz"]
    both_sides = bool(np.any(side > 0) and np.any(side < 0))
    if both_sides:
        names += ["half_backlash_insertion_mm", "half_backlash_roll_rad",
                  "half_backlash_bending_rad"]
    if o.fit_bending_offset:
        names.append("bending_offset_rad")
    if o.fit_bending_length is True:
        names.append("bending_length_mm")
    if o.fit_marker_offsets:
        names += ["b_offset_mm", "tip_offset_mm"]
    T0 = nominal.T_cam_exit
    x0 = np.zeros(len(names))
    # start from the current geometry: its twist from the nominal, then the other values
    x0[:6] = _log_twist(np.linalg.solve(T0, start.T_cam_exit))
    half = (np.full(3, 0.0) if previous is None or not both_sides
            else np.nan_to_num(0.5 * previous.backlash))
    defaults = {"bending_offset_rad": previous.bending_offset_rad if previous else 0.0,
                "half_backlash_insertion_mm": half[0], "half_backlash_roll_rad": half[1],
                "half_backlash_bending_rad": half[2],
                "bending_length_mm": start.bending_length_mm,
                "b_offset_mm": start.b_offset_mm, "tip_offset_mm": start.tip_offset_mm}
    for j, n in enumerate(names[6:], start=6):
        x0[j] = defaults[n]
    k_idx, m_idx = np.nonzero(seen)
    target = uv[k_idx, m_idx]
    weight = 1.0 / sigma[k_idx, m_idx]

    def unpack(x) -> tuple[InstrumentGeometry, np.ndarray]:
        """The geometry, and the shift (K, 3) from each reading to the model's joints."""
        values = dict(zip(names[6:], x[6:], strict=True))
        h = np.array([values.get("half_backlash_insertion_mm", 0.0),
                      values.get("half_backlash_roll_rad", 0.0),
                      values.get("half_backlash_bending_rad", 0.0)])
        shift = -side[:, None] * h[None, :]
        shift[:, 2] += values.get("bending_offset_rad", 0.0)
        geometry = replace(
            nominal, T_cam_exit=T0 @ exp_twist(x[:6]),
            bending_length_mm=float(values.get("bending_length_mm",
                                               nominal.bending_length_mm)),
            b_offset_mm=float(np.clip(values.get("b_offset_mm", nominal.b_offset_mm), 0.0,
                                      None)),
            tip_offset_mm=float(values.get("tip_offset_mm", nominal.tip_offset_mm)))
        return geometry, shift

    def residuals(x) -> np.ndarray:
        try:
            geometry, shift = unpack(x)
            model = InstrumentModel(geometry)
        except ValueError:  # a trial step outside the geometry's own bounds
            return np.full(2 * len(k_idx), 1e3)
        p = np.array([model.points(qk) for qk in q + shift])  # (K, 3, 3)
        proj, valid = camera.project(p[k_idx, m_idx])
        r = (proj - target) * weight[:, None]
        r[~valid] = 1e3
        return r.ravel()

    scale = {"bending_offset_rad": 0.05, "bending_length_mm": 1.0, "b_offset_mm": 1.0,
             "tip_offset_mm": 1.0, "half_backlash_insertion_mm": 0.5,
             "half_backlash_roll_rad": 0.05, "half_backlash_bending_rad": 0.05}
    x_scale = np.array([0.02] * 3 + [1.0] * 3 + [scale[n] for n in names[6:]])
    solution = _robust_lm(residuals, x0, x_scale, o.loss_scale, np.repeat(k_idx, 2))
    geometry, _ = unpack(solution.x)
    fitted = dict(zip(names[6:], solution.x[6:], strict=True))
    d3 = float(fitted.get("bending_offset_rad", 0.0))
    backlash = (2.0 * np.array([fitted["half_backlash_insertion_mm"],
                                fitted["half_backlash_roll_rad"],
                                fitted["half_backlash_bending_rad"]])
                if both_sides else np.full(3, np.nan))
    r = residuals(solution.x).reshape(-1, 2) / weight[:, None]  # back to pixels
    err2 = np.sum(r ** 2, axis=1)
    frame_rms = np.full(len(q), np.nan)
    for k in range(len(q)):
        mine = k_idx == k
        if mine.any():
            frame_rms[k] = math.sqrt(float(np.mean(err2[mine])))
    std = solution.std
    R = geometry.T_cam_exit[:3, :3]
    # the twist's v is in the exit frame; its covariance moved to camera axes for the position
    position_std = np.sqrt(np.maximum(np.diag(R @ np.diag(std[3:6] ** 2) @ R.T), 0.0))
    rotation_std = np.degrees(std[:3])
    result = ExitCalibration(geometry, d3, backlash, position_std, rotation_std,
                             {n: float(s) for n, s in zip(names[6:], std[6:], strict=True)},
                             math.sqrt(float(np.mean(err2))), frame_rms, frames, len(k_idx),
                             "bending_length_mm" in names)
    worst_p, worst_r = float(position_std.max()), float(rotation_std.max())
    if refuse and not (worst_p <= o.max_position_std_mm and worst_r <= o.max_angle_std_deg):
        raise CalibrationError(
            f"{nominal.name}: the poses do not determine the exit (position std "
            f"{worst_p:.2f} mm, angle std {worst_r:.2f} deg; bounds {o.max_position_std_mm} "
            f"mm, {o.max_angle_std_deg} deg): add frames at other insertions, rolls and "
            "bending angles")
    return result


@dataclass(frozen=True, eq=False)
class _Solution:
    x: np.ndarray
    std: np.ndarray


def _robust_lm(residuals, x0: np.ndarray, x_scale: np.ndarray, k: float,
               clusters: np.ndarray | None = None, max_iterations: int = 100) -> _Solution:
    """Levenberg-Marquardt on the Huber cost (knee ``k``, residuals in sigma units) by
    iteratively reweighted least squares; central-difference Jacobian with steps of 1e-4 of
    each parameter's scale.

    Standard deviations: the larger of the weighted problem's (scaled by its residual
    variance) and the cluster-robust (sandwich) one with each residual row's ``clusters``
    (its frame). A frame's markers share its pose error and the model's misfit at that pose,
    so they are not independent, and the classical figure alone understates the error."""
    def weights(r: np.ndarray) -> np.ndarray:
        a = np.abs(r)
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))

    def cost(r: np.ndarray) -> float:
        a = np.abs(r)
        return float(np.sum(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)))

    def jacobian(x: np.ndarray) -> np.ndarray:
        cols = []
        for j in range(len(x)):
            h = 1e-4 * x_scale[j]
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            cols.append((residuals(xp) - residuals(xm)) / (2 * h))
        return np.stack(cols, axis=1)

    x, lam = np.array(x0, float), 1e-3
    r = residuals(x)
    for _ in range(max_iterations):
        J, w = jacobian(x), weights(r)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        improved = False
        for _ in range(20):
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            r_new = residuals(x + step)
            if cost(r_new) < cost(r):
                x, r, improved = x + step, r_new, True
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or np.max(np.abs(step) / x_scale) < 1e-7:
            break
    J, w = jacobian(x), weights(r)
    A = J.T @ (J * w[:, None])
    dof = max(len(r) - len(x), 1)
    sigma2 = float(np.sum(w * r * r)) / dof
    try:
        A_inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return _Solution(x, np.full(len(x), np.inf))
    var = np.diag(A_inv) * sigma2
    if clusters is not None:
        scores = J * (w * r)[:, None]
        ids = np.unique(clusters)
        S = np.stack([scores[clusters == c].sum(axis=0) for c in ids])
        n = len(ids)
        B = S.T @ S * (n / max(n - 1, 1))
        var = np.maximum(var, np.diag(A_inv @ B @ A_inv))
    return _Solution(x, np.sqrt(np.maximum(var, 0.0)))


def _log_twist(T: np.ndarray) -> np.ndarray:
    """Inverse of `exp_twist` for small motions (as the fit's restart uses): (omega, v)."""
    R, p = T[:3, :3], T[:3, 3]
    cos = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    theta = math.acos(cos)
    if theta < 1e-9:
        return np.concatenate([np.zeros(3), p])
    w = theta / (2 * math.sin(theta)) * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0],
                                                  R[1, 0] - R[0, 1]])
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    a = math.sin(theta) / theta
    b = (1 - math.cos(theta)) / theta ** 2
    V_inv = np.eye(3) - 0.5 * W + (1 - a / (2 * b)) / theta ** 2 * (W @ W)
    return np.concatenate([w, V_inv @ p])
