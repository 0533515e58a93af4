"""``endoservo bench estimator``: the tracker against the Cramer-Rao bound and against
``scipy.optimize.least_squares`` on the same synthetic frames.

Frames: seeded smooth joint trajectories of each configured instrument (ideal model, the
configured camera), A, B, C projected and disturbed by isotropic Gaussian pixel noise, points
outside the image dropped. The encoder prediction is the true q plus a slowly varying
backlash error (AR(1), correlation time 1 s) whose spread is exactly the tracker's configured
prior, so the Bayesian bound ``J_tip (F + P)^-1 J_tip^T`` is the fair reference. Both
solvers get identical inputs and warm starts (last solution moved by the encoders).

Timing: the tracker is timed in a pass of its own over the frames, as it runs, with a fixed
reference work (`reference.reference_us`) timed before and after each pass: the tracker's
median over it is the figure that stays put on a machine whose speed drifts. Each frame
then goes through a fresh tracker and scipy's solver one after the other, both timed there:
the speed-up compares them under those same conditions, and the tracker's figure there
(printed beside) shows what a heavy solver's work between its frames costs it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from drivers.sim.camera import FPS
from estimator import InstrumentModel, Tracker, make_camera
from estimator.bounds import tip_covariance_bound
from estimator.camera import CameraModel
from estimator.modelerror import ModelError
from servo.app.reference import reference_us
from servo.config import Config

FRAMES = 2000  # per instrument, by default
TARGET_CRLB_RATIO = 1.15
TARGET_SPEEDUP = 5.0
TARGET_MEDIAN_US = 200.0


@dataclass
class Sequence:
    q_true: np.ndarray  # (N, 3)
    q_encoder: np.ndarray  # (N, 3)
    pixels: np.ndarray  # (N, 3, 2), NaN where not visible
    tip_true: np.ndarray  # (N, 3)


def joint_trajectory(rng: np.random.Generator, model: InstrumentModel, frames: int,
                     fps: float = FPS, max_hz: float = 0.25, span: float = 0.8) -> np.ndarray:
    """Smooth random joint motion (N, 3): three sinusoids per joint, 0.02 Hz to ``max_hz``,
    over ``span`` of the joint range (the bend passes through straight both ways)."""
    t = np.arange(frames) / fps
    lo, hi = np.asarray(model.limits.lower), np.asarray(model.limits.upper)
    centre, half = 0.5 * (lo + hi), 0.5 * span * (hi - lo)
    q = np.empty((frames, 3))
    for j in range(3):
        f = rng.uniform(0.02, max_hz, 3)
        phase = rng.uniform(0, 2 * np.pi, 3)
        weights = rng.dirichlet(np.ones(3))
        q[:, j] = centre[j] + half[j] * (weights[None, :] * np.sin(
            2 * np.pi * f[None, :] * t[:, None] + phase[None, :])).sum(axis=1)
    return q


def make_sequence(rng: np.random.Generator, model: InstrumentModel, camera: CameraModel,
                  prior_std: np.ndarray, sigma_px: float, frames: int) -> Sequence:
    q = joint_trajectory(rng, model, frames)
    a = math.exp(-1.0 / FPS)  # AR(1), 1 s correlation, stationary std = prior_std
    err = np.empty_like(q)
    err[0] = rng.normal(0, prior_std)
    for k in range(1, frames):
        err[k] = a * err[k - 1] + math.sqrt(1 - a * a) * rng.normal(0, prior_std)
    pixels = np.empty((frames, 3, 2))
    tips = np.empty((frames, 3))
    for k in range(frames):
        P = model.points(q[k])
        uv, valid = camera.project(P)
        uv = uv + rng.normal(0.0, sigma_px, uv.shape)
        valid &= camera.in_image(uv)
        uv[~valid] = np.nan
        pixels[k] = uv
        tips[k] = P[2]
    return Sequence(q, q + err, pixels, tips)


class ScipyBaseline:
    """The same MAP problem solved by ``least_squares`` (trf, analytic Jacobian, bounds)."""

    def __init__(self, model: InstrumentModel, camera: CameraModel, prior_std) -> None:
        self.model, self.camera = model, camera
        self.prior_sqrt_info = np.diag(1.0 / np.asarray(prior_std))
        self.bounds = (np.asarray(model.limits.lower), np.asarray(model.limits.upper))
        self.last_q: np.ndarray | None = None
        self.last_enc: np.ndarray | None = None

    def update(self, pixels: np.ndarray, sigma_px: float, q_enc: np.ndarray) -> np.ndarray:
        seen = np.all(np.isfinite(pixels), axis=1)
        n, ok = self.camera.undistort(np.where(seen[:, None], pixels, 0.0))
        ok &= seen
        W = self.camera.distortion_jacobian(np.where(ok[:, None], n, 0.0))[ok] / sigma_px
        n = n[ok]
        idx = np.nonzero(ok)[0]
        model, L = self.model, self.prior_sqrt_info

        def fun(q):
            P = model.points(q)[idx]
            e = P[:, :2] / P[:, 2:3] - n
            return np.concatenate([np.einsum("mij,mj->mi", W, e).ravel(), L @ (q - q_enc)])

        def jac(q):
            P, J = model.points_and_jacobian(q)
            P = P[idx]
            z = P[:, 2]
            dpi = np.zeros((idx.size, 2, 3))
            dpi[:, 0, 0] = dpi[:, 1, 1] = 1.0 / z
            dpi[:, :, 2] = -P[:, :2] / (z * z)[:, None]
            H = W @ dpi @ J.reshape(3, 3, 3)[idx]
            return np.vstack([H.reshape(-1, 3), L])

        x0 = q_enc if self.last_q is None else self.last_q + (q_enc - self.last_enc)
        x0 = np.clip(x0, self.bounds[0], self.bounds[1])
        result = least_squares(fun, x0, jac=jac, bounds=self.bounds, method="trf")
        self.last_q, self.last_enc = result.x, q_enc
        return result.x


def _rms(errors: np.ndarray) -> np.ndarray:
    return np.sqrt(np.nanmean(errors**2, axis=0))


def run(config: Config, frames: int = FRAMES, seed: int = 0, sigma_px: float = 0.5,
        log=print) -> dict:
    camera = make_camera(config.camera)
    prior_std = np.asarray(config.tracker.prior_std)
    prior_info = np.diag(1.0 / prior_std**2)
    rng = np.random.default_rng(seed)
    err_t, err_s, bound, bound_px = [], [], [], []
    t_track, t_track_mixed, t_scipy = [], [], []
    reference = [reference_us()]
    for geometry in config.instruments:
        model = InstrumentModel(geometry)
        seq = make_sequence(rng, model, camera, prior_std, sigma_px, frames)
        log(f"  {geometry.name}: {frames} frames ...")
        # the tracker on its own, frame after frame, as it runs: the figure the budget is for
        tracker = Tracker(model, camera, config.tracker)
        for k in range(frames):
            t0 = time.perf_counter()
            est = tracker.update(seq.pixels[k], sigma_px, seq.q_encoder[k])
            t_track.append(time.perf_counter() - t0)
            err_t.append(est.p_cam_tip - seq.tip_true[k] if est.valid else np.full(3, np.nan))
        reference.append(reference_us())  # right after the pass the budget's figure is of
        # then a fresh one with scipy's solver between its frames, each timed there: the
        # speed-up compares the two under the same conditions (scipy's work between the
        # tracker's frames leaves it slower: what the interleaved figure shows)
        tracker = Tracker(model, camera, config.tracker)
        baseline = ScipyBaseline(model, camera, prior_std)
        for k in range(frames):
            t0 = time.perf_counter()
            tracker.update(seq.pixels[k], sigma_px, seq.q_encoder[k])
            t1 = time.perf_counter()
            q_s = baseline.update(seq.pixels[k], sigma_px, seq.q_encoder[k])
            t2 = time.perf_counter()
            t_track_mixed.append(t1 - t0)
            t_scipy.append(t2 - t1)
            err_s.append(model.tip(q_s) - seq.tip_true[k])
            visible = np.all(np.isfinite(seq.pixels[k]), axis=1)
            sig = np.full(3, sigma_px)
            bound.append(np.diag(tip_covariance_bound(model, camera, seq.q_true[k], sig,
                                                      visible, prior_info)))
            bound_px.append(np.diag(tip_covariance_bound(model, camera, seq.q_true[k], sig,
                                                         visible)))
    err_t, err_s = np.array(err_t), np.array(err_s)
    rms_t, rms_s = _rms(err_t), _rms(err_s)
    crlb = np.sqrt(np.mean(bound, axis=0))
    crlb_px = np.sqrt(np.mean(bound_px, axis=0))
    t_track, t_scipy = np.array(t_track) * 1e6, np.array(t_scipy) * 1e6
    t_track_mixed = np.array(t_track_mixed) * 1e6
    hidden = hidden_marker_check(config, camera, sigma_px, seed)
    axes = ("x", "y", "z")
    return {
        "frames": int(len(err_t)),
        "instruments": [g.name for g in config.instruments],
        "sigma_px": sigma_px,
        "valid_fraction": float(np.mean(np.all(np.isfinite(err_t), axis=1))),
        "rms_mm": dict(zip(axes, rms_t.tolist(), strict=True)),
        "crlb_mm": dict(zip(axes, crlb.tolist(), strict=True)),
        "crlb_pixels_only_mm": dict(zip(axes, crlb_px.tolist(), strict=True)),
        "crlb_ratio": dict(zip(axes, (rms_t / crlb).tolist(), strict=True)),
        "scipy": {"rms_mm": dict(zip(axes, rms_s.tolist(), strict=True)),
                  "update_us": {"median": float(np.median(t_scipy)),
                                "p99": float(np.percentile(t_scipy, 99))}},
        "update_us": {"median": float(np.median(t_track)),
                      "p99": float(np.percentile(t_track, 99))},
        "update_us_between_scipy": {"median": float(np.median(t_track_mixed)),
                                    "p99": float(np.percentile(t_track_mixed, 99))},
        "speedup_vs_scipy": float(np.median(t_scipy) / np.median(t_track_mixed)),
        "reference_us": {"median": float(np.median(reference)), "min": float(min(reference)),
                         "max": float(max(reference))},
        "update_over_reference": float(np.median(t_track) / np.median(reference)),
        "hidden_marker": hidden,
    }


def hidden_marker_check(config: Config, camera: CameraModel, sigma_px: float,
                        seed: int, frames: int = 300, hide: tuple[int, int] = (100, 130),
                        point: int = 0) -> dict:
    """One marker hidden for 30 frames: validity, covariance growth, branch, recovery. (The
    frames are the model's own, so the tracker is told its model is exact: the spread
    that grows is the fit's.)"""
    geometry = config.instruments[0]
    model = InstrumentModel(geometry)
    rng = np.random.default_rng(seed + 1)
    prior_std = np.asarray(config.tracker.prior_std)
    seq = make_sequence(rng, model, camera, prior_std, sigma_px, frames)
    tracker = Tracker(model, camera, dataclasses.replace(config.tracker,
                                                         model_error=ModelError()))
    std, err, valid, wrong_branch = [], [], [], 0
    for k in range(frames):
        pixels = seq.pixels[k].copy()
        if hide[0] <= k < hide[1]:
            pixels[point] = np.nan
        est = tracker.update(pixels, sigma_px, seq.q_encoder[k])
        std.append(math.sqrt(est.cov_tip.trace()))
        err.append(float(np.linalg.norm(est.p_cam_tip - seq.tip_true[k])))
        valid.append(est.valid)
        mirror = model.mirror(seq.q_true[k])
        if mirror is not None and abs(seq.q_true[k, 2]) > 0.05:
            d_true = abs(est.q[1] - seq.q_true[k, 1])
            d_mirror = abs(est.q[1] - mirror[1])
            wrong_branch += int(d_mirror < d_true)
    std, err, valid = np.array(std), np.array(err), np.array(valid)
    h = slice(*hide)
    before = slice(hide[0] - 30, hide[0])
    after = slice(hide[1], hide[1] + 30)
    return {
        "instrument": geometry.name,
        "hidden_point": "ABC"[point],
        "hidden_frames": hide[1] - hide[0],
        "valid_fraction_hidden": float(valid[h].mean()),
        "tip_std_mm_visible": float(np.median(std[before])),
        "tip_std_mm_hidden": float(np.median(std[h])),
        "error_mm_max_hidden": float(err[h].max()),
        "error_mm_median_before": float(np.median(err[before])),
        "error_mm_median_after": float(np.median(err[after])),
        "valid_fraction_after": float(valid[after].mean()),
        "branch_jumps": int(wrong_branch),
    }


def print_table(r: dict, out=sys.stdout) -> None:
    p = lambda *a: print(*a, file=out)  # noqa: E731
    ok = lambda c: "ok" if c else "MISSED"  # noqa: E731
    axes = ("x", "y", "z")
    p(f"\nestimator benchmark: {r['frames']} instrument-frames ({', '.join(r['instruments'])}),"
      f" sigma {r['sigma_px']} px, ideal model, valid {100 * r['valid_fraction']:.1f} %")
    p(f"\n{'tip RMS [mm]':<34}{'x':>9}{'y':>9}{'z':>9}")
    rows = [("tracker", r["rms_mm"]), ("Cramer-Rao bound (with prior)", r["crlb_mm"]),
            ("Cramer-Rao bound (pixels only)", r["crlb_pixels_only_mm"]),
            ("tracker / bound", r["crlb_ratio"]), ("scipy least_squares", r["scipy"]["rms_mm"])]
    for name, v in rows:
        p(f"{name:<34}" + "".join(f"{v[a]:9.4f}" for a in axes))
    worst = max(r["crlb_ratio"].values())
    p(f"\n{'target':<44}{'measured':>12}  status")
    p(f"{'tracker RMS <= 1.15 x bound, every axis':<44}{worst:>11.3f}x  {ok(worst <= 1.15)}")
    med, p99 = r["update_us"]["median"], r["update_us"]["p99"]
    p(f"{'tracker median <= 200 us / instrument-frame':<44}{med:>10.1f}us  {ok(med <= 200)}"
      f"   (p99 {p99:.1f} us)")
    mixed = r["update_us_between_scipy"]
    p(f"{'  with scipy solving between its frames':<44}{mixed['median']:>10.1f}us"
      f"   (p99 {mixed['p99']:.1f} us)")
    sp = r["speedup_vs_scipy"]
    p(f"{'tracker >= 5x faster than scipy':<44}{sp:>11.1f}x  {ok(sp >= 5)}"
      f"   (scipy median {r['scipy']['update_us']['median']:.1f} us, the tracker's between"
      f" its)")
    equal = all(abs(r["rms_mm"][a] / r["scipy"]["rms_mm"][a] - 1) < 0.05 for a in axes)
    p(f"{'... at equal accuracy (RMS within 5 %)':<44}{'':>12}  {ok(equal)}")
    ref = r["reference_us"]
    p(f"\nthis machine now: the reference work took {ref['median']:.1f} us (median of its"
      f" {len(r['instruments']) + 1} timings around the tracker's passes, {ref['min']:.1f}-"
      f"{ref['max']:.1f});\nthe tracker's median is {r['update_over_reference']:.2f} times it")
    h = r["hidden_marker"]
    held = (h["valid_fraction_hidden"] == 1.0 and h["tip_std_mm_hidden"] > h["tip_std_mm_visible"]
            and h["branch_jumps"] == 0 and h["valid_fraction_after"] == 1.0)
    p(f"{'marker ' + h['hidden_point'] + ' hidden 30 frames: valid, std grows,':<44}"
      f"{'':>12}  {ok(held)}")
    p(f"{'  no branch jump, recovers':<44}"
      f"   valid {100 * h['valid_fraction_hidden']:.0f} %, std {h['tip_std_mm_visible']:.3f} ->"
      f" {h['tip_std_mm_hidden']:.3f} mm, jumps {h['branch_jumps']}, error "
      f"{h['error_mm_median_before']:.3f} -> {h['error_mm_max_hidden']:.3f} (max) -> "
      f"{h['error_mm_median_after']:.3f} mm")


def main(config: Config, as_json: bool, frames: int, seed: int) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench estimator: config {config.source}, seed {seed}")
    result = run(config, frames=frames, seed=seed, log=log)
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0
