"""``endoservo bench images``: accuracy on rendered endoscope sequences against ground truth.

Three sequences of 300 frames, both instruments, at teleoperation speeds:

- ``ideal``: a pinhole camera, the true shape equal to the model, the estimator given the
  exact calibration and told its model is exact (no model spread in its covariance);
- ``realistic``: the configured fisheye, curvature varying +/-15 % along the bend, exit play
  up to 0.8 deg / 0.3 mm, the estimator given a calibration 1 % off in focal length and 2 px
  off in the principal point, with the renderer's glare, blur, motion blur and noise.

- ``hard``: the realistic scene with one of each hard event of `drivers.sim.events` (an
  instrument not in the config crossing the view, a tissue flap over a band, glare with the
  bands' hues, shake blur), each event's figures while it is under way.

Then the realistic scene again in ``looks`` looks of `drivers.sim.appearance` (tissue,
metal, light, sensor, JPEG, the instruments' diameter and distal length), each look's
figures and their spread over the family.

Per sequence and method: tip RMS per axis (x horizontal, y vertical, z depth) over the
frames the estimator calls valid, beside the reference paper's phantom results and the
Cramer-Rao bound at 0.5 px with the encoder prior over the frames with all three markers in
view (where fewer show, the detector still measures bands the truth calls hidden, less than
half in view, so a bound from the truth's visible set would not bound it there); the valid
fraction over frames where all three markers are visible; frames valid with an error above 5
mm; detection + tracking time per frame for both instruments, also over a fixed reference
work timed before and after the sequences (`reference.reference_us`: on a shared machine
whose speed drifts, that ratio is the figure to compare between runs). The estimator gets
the config a user would have and the encoder readings, never the truth or the renderer's
mismatch; with ``--no-encoders`` not the readings either (the images alone: each
instrument started from a frame, `servo.app.pipeline`), against the images-alone targets
(95 % valid marker-based, 90 % marker-less, in every scene).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from typing import Any

import numpy as np
from scipy.stats import mannwhitneyu

from drivers.sim.appearance import appearance
from drivers.sim.events import SCHEDULE, HardEvents
from estimator import InstrumentModel, make_camera
from estimator.bounds import tip_covariance_bound
from estimator.camera import CameraIntrinsics
from estimator.consistency import CHI2_3_99, WITHIN_2_SIGMA, consistency, normalised_error
from estimator.modelerror import ModelError
from servo.app.images import ImagePipeline, Sequence, make_renderer, make_sequence
from servo.app.images import ShapeMismatch as _ShapeMismatch
from servo.app.reference import reference_us
from servo.config import Config

FRAMES = 300
PAPER_MM = {"marker": {"x": 1.1, "y": 1.7, "z": 1.5}, "markerless": {"x": 1.5, "y": 1.6, "z": 1.8}}
TARGET_MM = {"marker": 0.5, "markerless": 1.0}
TARGET_VALID, TARGET_LATENCY_MS = 0.98, 4.0
TARGET_VALID_HARD = 0.95  # the hard events' scene
TARGET_VALID_ALONE = {"marker": 0.95, "markerless": 0.90}  # the images alone, every scene
LOOKS = 4  # the realistic scene in this many looks of the family (`family`)
AXES = ("x", "y", "z")


def _sequences(config: Config) -> dict:
    c = config.camera
    pinhole = CameraIntrinsics("pinhole", c.width_px, c.height_px, 400.0, 400.0,
                               (c.width_px - 1) / 2, (c.height_px - 1) / 2, (0.0,) * 5)
    off = dataclasses.replace(c, fx_px=c.fx_px * 1.01, fy_px=c.fy_px * 1.01,
                              cx_px=c.cx_px + 2.0, cy_px=c.cy_px - 2.0)
    # (ideal: the model is the world, and the estimator is told so, as configs/sim-ideal.toml
    # tells it; realistic: the config's own model spread)
    return {"ideal": dict(camera=pinhole, estimator_camera=pinhole,
                          mismatch=_ShapeMismatch(), model_error=ModelError()),
            "realistic": dict(camera=c, estimator_camera=off,
                              mismatch=_ShapeMismatch(0.15, 0.8, 0.3)),
            # the realistic scene with one of each hard event (`drivers.sim.events`)
            "hard": dict(camera=c, estimator_camera=off,
                         mismatch=_ShapeMismatch(0.15, 0.8, 0.3), events=True)}


def _render(config, spec, seed, frames, seq, markers: bool, events=None):
    renderer = make_renderer(config, seed, markers, spec["mismatch"], spec["camera"],
                             spec.get("settings"))
    rendered, render_ms = [], []
    for k in range(frames):
        t0 = time.perf_counter()
        image, truths = renderer.render([q[k] for q in seq.q_true], k)
        render_ms.append((time.perf_counter() - t0) * 1e3)
        if events is not None:
            image, truths = events.apply(image, truths, k)
        rendered.append((image, truths))
    return rendered, render_ms


@dataclasses.dataclass
class _EventTally:
    """One hard event's frames while under way (instrument-frames), for `_event_figures`."""

    valid_every_band: int = 0  # valid, where every band shows
    every_band: int = 0  # where every band shows
    worst_mm: float = 0.0  # the worst valid error
    wrong: int = 0  # valid and more than 5 mm off
    valid: int = 0
    frames: int = 0
    beyond: int = 0  # valid, NEES above chi-square's 99 % (3 dof): confidently wrong

    def add(self, every_band: bool, valid: bool, err: np.ndarray, cov: np.ndarray) -> None:
        self.frames += 1
        if every_band:
            self.every_band += 1
            self.valid_every_band += int(valid)
        if valid:
            size = float(np.linalg.norm(err))
            self.worst_mm = max(self.worst_mm, size)
            self.wrong += int(size > 5.0)
            self.valid += 1
            self.beyond += int(normalised_error(err, cov) > CHI2_3_99)


def _events(config: Config, spec: dict, seed: int, frames: int) -> HardEvents:
    """The hard events of ``spec``'s sequence (`drivers.sim.events`)."""
    c = spec["camera"]
    return HardEvents(frames, seed, [m.color_bgr for m in config.markers[0].markers],
                      (c.height_px, c.width_px))


def run_sequence(config: Config, spec: dict, seed: int, frames: int = FRAMES,
                 methods=("marker", "markerless"), estimator_config: Config | None = None,
                 encoders: bool = True) -> dict:
    """Both methods on the same trajectories: the marker-less one on frames rendered without
    bands (visibility taken from the marked rendering, where the bands say it). The world is
    rendered from ``config``; the estimator gets ``estimator_config`` (default the same:
    geometry, markers) and ``spec["estimator_camera"]``, and the encoder readings unless
    ``encoders`` is False (the images alone)."""
    seq = make_sequence(config, frames, seed)
    events = _events(config, spec, seed, frames) if spec.get("events") else None
    truth_camera = make_camera(spec["camera"])
    models = [InstrumentModel(g) for g in config.instruments]
    if events is not None:  # the tip taken out of the view (`HardEvents.steer`)
        seq = Sequence(*events.steer(seq.q_true, seq.q_encoder, models, truth_camera))
    rendered, render_ms = _render(config, spec, seed, frames, seq, True, events)
    plain = _render(config, spec, seed, frames, seq, False, events)[0] \
        if "markerless" in methods else []
    out: dict[str, Any] = {"render_ms": render_ms, "methods": {}}
    bound = []  # over the frames with all three markers in view (see the module's note)
    prior = np.diag(1.0 / np.square(config.tracker.prior_std))
    for _, truths in rendered:
        for model, tr in zip(models, truths, strict=True):
            if tr.visible.all():
                bound.append(np.diag(tip_covariance_bound(
                    model, truth_camera, tr.q, np.full(3, 0.5), tr.visible, prior)))
    out["crlb_mm"] = (dict(zip(AXES, np.sqrt(np.mean(bound, axis=0)).tolist(), strict=True))
                      if bound else dict.fromkeys(AXES, float("nan")))
    for method in methods:
        told = estimator_config or config
        if spec.get("model_error") is not None:
            told = dataclasses.replace(told, tracker=dataclasses.replace(
                told.tracker, model_error=spec["model_error"]))
        pipeline = ImagePipeline(told, method, spec["estimator_camera"])
        errors, latency, valid_all, wrong, covs = [], [], [], 0, []
        per_event = {name: _EventTally() for name, _, _ in SCHEDULE}  # the hard events
        unseen_end = 0  # marker-less: invalid where all markers show, the tip's end unseen
        by_frame = np.full((frames, len(models), 3), np.nan)
        frames_in = rendered if method == "marker" else [
            (p[0], r[1]) for p, r in zip(plain, rendered, strict=True)]
        for k, (image, truths) in enumerate(frames_in):
            t0 = time.perf_counter()
            estimates = pipeline.step(image, [q[k] if encoders else None
                                              for q in seq.q_encoder], k / 30.0)
            latency.append((time.perf_counter() - t0) * 1e3)
            for i, (e, tr) in enumerate(zip(estimates, truths, strict=True)):
                err = e.p_cam_tip - tr.p_cam_points[2]
                if tr.visible.all():
                    valid_all.append(e.valid)
                    if method == "markerless" and not e.valid and \
                            not pipeline.last_detections[i].tip_end:
                        unseen_end += 1
                if e.valid:
                    errors.append(err)
                    by_frame[k, i] = err
                    wrong += int(np.linalg.norm(err) > 5.0)
                    covs.append(e.cov_tip)
                for name in events.active(k) if events is not None else ():
                    per_event[name].add(bool(tr.visible.all()), e.valid, err, e.cov_tip)
        errors = np.array(errors).reshape(-1, 3)
        out["methods"][method] = {
            "rms_mm": dict(zip(AXES, np.sqrt(np.mean(errors ** 2, axis=0)).tolist(),
                               strict=True)),
            "errors_mm": np.linalg.norm(errors, axis=1),
            "errors_by_frame_mm": by_frame,  # (frames, instruments, 3), NaN where invalid
            "valid_fraction": float(np.mean(valid_all)) if valid_all else float("nan"),
            "all_visible_frames": len(valid_all),
            "invalid_all_visible": int(len(valid_all) - sum(valid_all)),
            "invalid_tip_end_unseen": unseen_end if method == "markerless" else None,
            "wrong_frames": wrong,
            "consistency": consistency(errors, np.array(covs)),
            "latency_ms": {"median": float(np.median(latency)),
                           "p99": float(np.percentile(latency, 99))},
        }
        out["methods"][method].update(_event_figures(per_event, events))
    return out


def _event_figures(per_event: dict, events: HardEvents | None) -> dict:
    """``{"events": {name: figures}}`` of the tallies (`_EventTally`), or {} without
    events."""
    if events is None:
        return {}
    return {"events": {name: {
        "valid_every_band": t.valid_every_band / t.every_band if t.every_band else None,
        "frames_every_band": t.every_band, "worst_error_mm": t.worst_mm,
        "wrong_frames": t.wrong, "valid": t.valid / t.frames if t.frames else None,
        "frames": t.frames, "beyond_covariance": t.beyond} for name, t in per_event.items()}}


def family(config: Config, looks: int) -> dict[str, tuple[Config, dict]]:
    """The realistic scene in ``looks`` looks of `drivers.sim.appearance` (look k for the
    sequence named ``look k``): each with its config (the instruments' diameter and distal
    length, the world's and the estimator's alike) and its spec."""
    realistic = _sequences(config)["realistic"]
    out = {}
    for k in range(looks):
        look = appearance(k, min(g.tip_offset_mm for g in config.instruments))
        inst = tuple(dataclasses.replace(g, diameter_mm=look.diameter_mm,
                                         distal_length_mm=max(look.distal_length_mm,
                                                              g.tip_offset_mm))
                     for g in config.instruments)
        out[f"look {k}"] = (dataclasses.replace(config, instruments=inst),
                            {**realistic, "settings": look.settings, "look": look.describe()})
    return out


def run(config: Config, seed: int = 0, log=print, frames: int = FRAMES,
        looks: int = LOOKS, encoders: bool = True) -> dict:
    result: dict[str, Any] = {"frames": frames, "instruments": [g.name for g in config.instruments],
              "encoders": encoders, "sequences": {}, "looks": {}}
    render_ms = []
    before = reference_us()
    scenes = {name: (config, spec) for name, spec in _sequences(config).items()}
    for name, (cfg, spec) in {**scenes, **family(config, looks)}.items():
        log(f"  {name}: rendering and estimating {frames} frames ...")
        r = run_sequence(cfg, spec, seed, frames, encoders=encoders)
        render_ms += r["render_ms"]
        seq = {"crlb_mm": r["crlb_mm"]}
        for method, m in r["methods"].items():
            seq[method] = {k: v for k, v in m.items()
                           if k not in ("errors_mm", "errors_by_frame_mm")}
        a, b = r["methods"]["marker"]["errors_mm"], r["methods"]["markerless"]["errors_mm"]
        test = mannwhitneyu(a, b, alternative="two-sided")
        seq["mann_whitney"] = {"u": float(test.statistic), "p_value": float(test.pvalue),
                               "significant_at_0.05": bool(test.pvalue < 0.05)}
        if name in scenes:
            result["sequences"][name] = seq
        else:
            seq["look"] = spec["look"]
            result["looks"][name] = seq
    result["render_ms"] = {"median": float(np.median(render_ms)),
                           "p99": float(np.percentile(render_ms, 99))}
    after = reference_us()
    reference_ms = 0.5e-3 * (before + after)
    result["reference_us"] = {"before": before, "after": after}
    for seq in (*result["sequences"].values(), *result["looks"].values()):
        for method in ("marker", "markerless"):
            m = seq[method]
            m["latency_over_reference"] = m["latency_ms"]["median"] / reference_ms
    return result


def _print_events(r: dict) -> None:
    """The hard scene's figures, event by event."""
    hard = r["sequences"].get("hard")
    if hard is None:
        return
    print("\n" + f"{'hard events, while under way':<36}{'valid':>8}{'of':>6}{'any':>8}{'of':>6}"
          f"{'worst':>9}{'beyond':>8}{'wrong':>7}")
    for name, _, _ in SCHEDULE:
        for method in ("marker", "markerless"):
            ev = hard[method]["events"][name]
            v, va = ev["valid_every_band"], ev["valid"]
            print(f"{name + ', ' + method:<36}"
                  + (f"{100 * v:7.1f}%" if v is not None else f"{'n/a':>8}")
                  + f"{ev['frames_every_band']:6d}"
                  + (f"{100 * va:7.1f}%" if va is not None else f"{'n/a':>8}")
                  + f"{ev['frames']:6d}{ev['worst_error_mm']:7.2f}mm"
                  f"{ev['beyond_covariance']:8d}{ev['wrong_frames']:7d}")
    print("(valid: where every band shows, and of every frame the event is under way; beyond:\n"
          " valid with an error beyond the reported covariance's 99 % bound; wrong: valid and\n"
          " more than 5 mm off)")


def _print_family(r: dict) -> None:
    """Each look's figures, and their spread over the family."""
    if not r["looks"]:
        return
    print("\n" + f"{'family of looks, realistic scene':<36}{'worst axis':>11}{'valid':>8}"
          f"{'wrong':>7}{'NEES':>7}")
    for name, seq in r["looks"].items():
        print(f"  {seq['look']}")
        for method in ("marker", "markerless"):
            m = seq[method]
            print(f"{name + ', ' + method:<36}{max(m['rms_mm'].values()):9.3f}mm"
                  f"{100 * m['valid_fraction']:7.1f}%{m['wrong_frames']:7d}"
                  f"{m['consistency']['nees_mean']:7.2f}")
    for method in ("marker", "markerless"):
        ms = [s[method] for s in r["looks"].values()]
        worst = [max(m["rms_mm"].values()) for m in ms]
        valid = [100 * m["valid_fraction"] for m in ms]
        wrong = sum(m["wrong_frames"] for m in ms)
        print(f"{'spread, ' + method:<36} worst axis {min(worst):.3f} / {np.median(worst):.3f} "
              f"/ {max(worst):.3f} mm, valid {min(valid):.1f} / {np.median(valid):.1f} / "
              f"{max(valid):.1f} % (min / median / max), wrong {wrong}")


def print_table(r: dict) -> None:
    ok = lambda c: "ok" if c else "MISSED"  # noqa: E731
    alone = not r.get("encoders", True)
    print(f"\nimage benchmark: {r['frames']} frames per sequence, instruments "
          f"{', '.join(r['instruments'])}; render {r['render_ms']['median']:.2f} ms median per "
          f"frame (p99 {r['render_ms']['p99']:.2f})"
          + ("; the images alone, no encoder readings" if alone else ""))
    print(f"\n{'tip RMS [mm]':<36}{'x':>8}{'y':>8}{'z':>8}   valid   wrong   det+track")
    for name, seq in r["sequences"].items():
        for method in ("marker", "markerless"):
            m = seq[method]
            v = m["rms_mm"]
            print(f"{name + ', ' + method:<36}" + "".join(f"{v[a]:8.3f}" for a in AXES)
                  + f"  {100 * m['valid_fraction']:5.1f}%  {m['wrong_frames']:5d}"
                  f"   {m['latency_ms']['median']:.2f} ms")
        c = seq["crlb_mm"]
        print(f"{'  Cramer-Rao bound, all in view':<36}" + "".join(f"{c[a]:8.3f}" for a in AXES))
    for method, v in PAPER_MM.items():
        print(f"{'paper (phantom), ' + method:<36}" + "".join(f"{v[a]:8.1f}" for a in AXES))
    _print_events(r)
    _print_family(r)
    print(f"\n{'reported tip covariance, valid estimates':<44}{'NEES mean':>10}{'median':>8}"
          f"{'> 95 %':>8}{'error/spread':>14}   within 2 sigma x / y / z")
    for name, seq in r["sequences"].items():
        for method in ("marker", "markerless"):
            c = seq[method]["consistency"]
            w = c["within_2_sigma"]
            print(f"{name + ', ' + method:<44}{c['nees_mean']:10.2f}{c['nees_median']:8.2f}"
                  f"{100 * c['beyond_95_percent']:7.1f}%{c['error_over_spread']:14.2f}   "
                  + " / ".join(f"{100 * w[a]:.0f} %" for a in AXES))
    print(f"{'  consistent':<44}{3.0:10.2f}{2.37:8.2f}{5.0:7.1f}%{1.0:14.2f}   "
          + " / ".join(f"{100 * WITHIN_2_SIGMA:.0f} %" for _ in AXES))
    for name, seq in r["sequences"].items():
        mw = seq["mann_whitney"]
        verdict = "differ" if mw["significant_at_0.05"] else "do not differ"
        print(f"{name}: marker vs marker-less 3D errors {verdict} significantly "
              f"(Mann-Whitney U = {mw['u']:.0f}, p = {mw['p_value']:.3g})")
    for name, seq in r["sequences"].items():
        m = seq["markerless"]
        invalid = m["invalid_all_visible"]
        if invalid:
            print(f"{name}, marker-less: {invalid} of {m['all_visible_frames']} estimates "
                  f"invalid where all markers show, {m['invalid_tip_end_unseen']} of them "
                  "with the tip's end not seen (behind the other instrument, out of the "
                  "image)")
    print(f"\n{'target':<52}{'measured':>10}  status")
    for method, label in (("marker", "marker-based"), ("markerless", "marker-less")):
        worst = max(r["sequences"]["realistic"][method]["rms_mm"].values())
        limit = TARGET_MM[method]
        print(f"{f'{label}, realistic: <= {limit} mm RMS every axis':<52}{worst:>8.3f}mm  "
              f"{ok(worst <= limit)}")
    for name, seq in r["sequences"].items():
        for method in ("marker", "markerless"):
            m = seq[method]
            target = TARGET_VALID_ALONE[method] if alone else \
                TARGET_VALID_HARD if name == "hard" else TARGET_VALID
            print(f"{f'{name}, {method}: >= {100 * target:.0f} % valid, all markers visible':<52}"
                  f"{100 * m['valid_fraction']:>9.1f}%  "
                  f"{ok(m['valid_fraction'] >= target)}")
            print(f"{f'{name}, {method}: no frame valid with error > 5 mm':<52}"
                  f"{m['wrong_frames']:>10d}  {ok(m['wrong_frames'] == 0)}")
    ref = r["reference_us"]
    ratios = [s[m]["latency_over_reference"] for s in r["sequences"].values()
              for m in ("marker", "markerless")]
    print(f"\nthis machine now: the reference work took {ref['before']:.1f} us before the "
          f"sequences and {ref['after']:.1f} us after;\ndetection + tracking took "
          f"{min(ratios):.1f}-{max(ratios):.1f} times it (median per sequence and method)")
    lat = max(s[m]["latency_ms"]["median"] for s in r["sequences"].values()
              for m in ("marker", "markerless"))
    print(f"{'detection + tracking <= 4 ms median, two instruments':<52}{lat:>8.2f}ms  "
          f"{ok(lat <= TARGET_LATENCY_MS)}")
    print(f"{'render <= 8 ms per frame, two instruments':<52}{r['render_ms']['median']:>8.2f}ms  "
          f"{ok(r['render_ms']['median'] <= 8.0)}")


def main(config: Config, as_json: bool, seed: int = 0, frames: int = FRAMES,
         looks: int = LOOKS, encoders: bool = True) -> int:
    log = (lambda *a: print(*a, file=sys.stderr)) if as_json else print
    log(f"endoservo bench images: config {config.source}, seed {seed}, {looks} looks"
        + ("" if encoders else ", the images alone"))
    result = run(config, seed, log, frames, looks, encoders)
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0
