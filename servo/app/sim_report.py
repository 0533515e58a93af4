"""The simulation's figures: tracking against the targets (the open-loop run beside it),
steps' settling and overshoot, the loop, the camera, the CAN bus; the summary printed against
the targets, and the files of ``out/``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from drivers.sim.camera_error import CameraMismatch
from drivers.sim.shape import ShapeMismatch
from estimator.consistency import consistency
from servo.config import Config
from servo.report.page import write_report
from servo.supervisor import ServoState

from .sim_run import SimRun

__all__ = ["print_summary", "report", "write_logs", "write_outputs"]

SETTLE_MM = 0.5
# the closed loop's tracking error held to this share of the open loop's: in the exact world,
# and in a world that differs from the model as a platform does
OPEN_LOOP_SHARE = {"exact": 0.10, "realistic": 0.15}
EXCLUDE_AFTER_STEP_S = 1.0


def _rms(e: np.ndarray) -> dict:
    if e.size == 0:
        return {"x": math.nan, "y": math.nan, "z": math.nan, "3d": math.nan}
    r = np.sqrt(np.mean(e ** 2, axis=0))
    return {"x": float(r[0]), "y": float(r[1]), "z": float(r[2]),
            "3d": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))}


def steady_part(t: np.ndarray, script) -> np.ndarray:
    """Where tracking is scored: after the script's hold and a second more, and not in the
    `EXCLUDE_AFTER_STEP_S` after a step of the target."""
    mask = t >= script.hold_s + 1.0
    for ts, _ in script.step_events:
        mask &= ~((t >= ts) & (t < ts + EXCLUDE_AFTER_STEP_S))
    return mask


def _steps(t, true, target, script) -> tuple[list, list]:
    settling, overshoot = [], []
    events = script.step_events
    ends = [ts for ts, _ in events[1:]] + [t[-1] + 1e-9] if events else []
    for (ts, jump), te in zip(events, ends, strict=True):
        w = (t >= ts) & (t < te)
        size = float(np.linalg.norm(jump))
        if w.sum() < 2:
            continue
        err = np.linalg.norm(true[w] - target[w], axis=1)
        outside = np.nonzero(err >= SETTLE_MM)[0]
        settled_at = 0 if outside.size == 0 else outside[-1] + 1
        settling.append(float(t[w][settled_at] - ts) if settled_at < w.sum() else math.inf)
        if size == 0.0:
            continue
        before = target[max(np.searchsorted(t, ts) - 1, 0)]
        progress = (true[w] - before) @ (jump / size)
        overshoot.append(float(max(0.0, progress.max() - size) / size * 100.0))
    return settling, overshoot


def report(config: Config, closed: SimRun, open_loop: SimRun | None) -> dict:
    t = closed.log.t
    out: dict[str, Any] = {"sim_time_s": closed.sim_s, "wall_time_s": closed.wall_s,
           "realtime_factor": closed.sim_s / max(closed.wall_s, 1e-9),
           "camera": closed.camera, "script": closed.script,
           "realtime": closed.realtime, "teleop": closed.teleop,
           # the world's mismatch with the model ([sim.shape], [sim.camera]): the open-loop
           # share the closed loop is held to (`OPEN_LOOP_SHARE`)
           "world": "exact" if config.shape == ShapeMismatch()
           and config.camera_error == CameraMismatch() else "realistic",
           "instruments": []}
    for i, name in enumerate(closed.names):
        script = closed.scripts.get(name)  # None: never commanded (it held)
        true, target = closed.log.true[:, i], closed.log.target[:, i]
        mask = np.zeros(len(t), bool) if script is None else \
            steady_part(t, script) & np.all(np.isfinite(target), axis=1)
        err = true[mask] - target[mask]
        valid = [e for e in closed.estimates if e.instrument == i and e.valid]
        est = [e.tip - e.true_tip for e in valid]
        all_est = [e for e in closed.estimates if e.instrument == i]
        settling, overshoot = ([], []) if script is None else _steps(t, true, target, script)
        entry = {"name": name, "commanded": script is not None, "tracking_rms_mm": _rms(err),
                 "max_tracking_error_mm": float(np.max(np.linalg.norm(err, axis=1)))
                 if err.size else math.nan,
                 "estimation_rms_mm": _rms(np.array(est).reshape(-1, 3)),
                 # the reported covariance against the errors (estimator.consistency)
                 "estimate_consistency": consistency(np.array(est).reshape(-1, 3),
                                                     np.array([e.cov_tip for e in valid])),
                 "estimate_valid_fraction": float(np.mean([e.valid for e in all_est]))
                 if all_est else math.nan,
                 "settling_time_s": max(settling) if settling else math.nan,
                 "settling_times_s": settling,
                 "overshoot_percent": max(overshoot) if overshoot else math.nan,
                 "roll_scaled_cycles": closed.controllers[i].roll_scaled,
                 "model_carried_frames": closed.controllers[i].confirmed_only,
                 "smoothing_failures": closed.controllers[i].smoothing_failures,
                 "unreachable_targets": closed.controllers[i].law.unreachable,
                 # what the tracker learnt of its model by the end (None: not learnt)
                 "model_learnt": closed.models[i].as_dict() if i in closed.models else None}
        if open_loop is not None:
            ot = open_loop.log.true[:, i]
            otg = open_loop.log.target[:, i]
            entry["open_loop_rms_mm"] = _rms(ot[mask] - otg[mask])
        out["instruments"].append(entry)
    s = closed.stats
    out["loop"] = {"rate_hz": s.rate_hz, "cycles": s.cycles, "overruns": s.overruns,
                   "cycle_compute_us": s.compute_us, "jitter_us": s.jitter_us}
    lat = np.array(closed.estimator_latency_s) * 1e3
    out["estimator"] = {"frames": int(len(lat)),
                        "latency_ms": {"median": float(np.median(lat)) if lat.size else 0.0,
                                       "p99": float(np.percentile(lat, 99)) if lat.size else 0.0}}
    out["can"] = closed.can
    out["faults"] = [str(f) for f in closed.faults]
    return out


def write_outputs(out_dir: Path, rep: dict, closed: SimRun,
                  images: list[Path] | None = None) -> None:
    """``report.json``, the logs (unless `write_logs` wrote them before ``images`` were
    drawn from them) and the report."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2))
    if images is None:
        write_logs(out_dir, closed)
    write_report(out_dir, images)


def write_logs(out_dir: Path, closed: SimRun) -> None:
    """``telemetry.csv`` and ``estimates.csv``: the closed loop's, all the plots need."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log = closed.log
    states = list(ServoState)
    with open(out_dir / "telemetry.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "instrument", "state", "target_x_mm", "target_y_mm", "target_z_mm",
                    "tip_x_mm", "tip_y_mm", "tip_z_mm", "motor_q1_mm", "motor_q2_rad",
                    "motor_q3_rad", "setpoint_q1_mm", "setpoint_q2_rad", "setpoint_q3_rad",
                    "true_q1_mm", "true_q2_rad", "true_q3_rad"])
        for k in range(len(log.t)):
            for i, name in enumerate(closed.names):
                w.writerow([f"{log.t[k]:.4f}", name, states[log.state[k, i]].value,
                            *(f"{v:.4f}" for v in log.target[k, i]),
                            *(f"{v:.4f}" for v in log.true[k, i]),
                            *(f"{v:.5f}" for v in log.motor[k, i]),
                            *(f"{v:.5f}" for v in log.setpoint[k, i]),
                            *(f"{v:.5f}" for v in log.true_q[k, i])])
    with open(out_dir / "estimates.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["capture_time_s", "instrument", "valid", "est_x_mm", "est_y_mm", "est_z_mm",
                    "true_x_mm", "true_y_mm", "true_z_mm"])
        for e in closed.estimates:
            w.writerow([f"{e.capture_s:.4f}", closed.names[e.instrument], int(e.valid),
                        *(f"{v:.4f}" for v in e.tip), *(f"{v:.4f}" for v in e.true_tip)])


def _print_learnt(rep: dict) -> None:
    """What each tracker learnt of its model ([tracker] learn_model), when it learnt: the
    parameters it moved by more than their own spread, and any pinned at a bound."""
    learnt = [(e["name"], e.get("model_learnt")) for e in rep["instruments"]]
    if not any(m for _, m in learnt):
        return
    print("\nmodel learnt online (value +/- 1 sigma; moved by more than its sigma)")
    for name, m in learnt:
        if not m:
            continue
        params = {k: v for k, v in m.items() if isinstance(v, dict)}
        moved = ", ".join(f"{k} {v['value']:+.3g} +/- {v['std']:.2g}"
                          for k, v in params.items() if abs(v["value"]) > v["std"])
        pinned = [k for k, v in params.items() if v["pinned"]]
        state = "applied" if m["applied"] else "not trusted yet, not applied"
        print(f"{name:<14}{m['frames']} frames, {state}: {moved or 'nothing'}"
              + (f"; pinned at a bound: {', '.join(pinned)}" if pinned else ""))


def print_summary(rep: dict) -> None:
    print(f"\nclosed-loop simulation: {rep['sim_time_s']:.1f} s simulated in "
          f"{rep['wall_time_s']:.1f} s ({rep['realtime_factor']:.1f}x real time)")
    print(f"\n{'tip [mm]':<14}{'tracking RMS 3d':>16}{'open loop 3d':>14}{'estimation 3d':>15}"
          f"{'max err':>9}{'valid':>8}{'settle s':>10}{'overshoot':>11}")
    for e in rep["instruments"]:
        ol = e.get("open_loop_rms_mm", {}).get("3d", math.nan)
        print(f"{e['name']:<14}{e['tracking_rms_mm']['3d']:>16.3f}{ol:>14.3f}"
              f"{e['estimation_rms_mm']['3d']:>15.3f}{e['max_tracking_error_mm']:>9.2f}"
              f"{100 * e['estimate_valid_fraction']:>7.1f}%{e['settling_time_s']:>10.2f}"
              f"{e['overshoot_percent']:>10.1f}%")
    print(f"\n{'estimate vs its covariance':<28}{'NEES mean':>10}{'> 95 %':>8}"
          "   within 2 sigma x / y / z")
    for e in rep["instruments"]:
        c = e["estimate_consistency"]
        w = c["within_2_sigma"]
        print(f"{e['name']:<28}{c['nees_mean']:>10.2f}{100 * c['beyond_95_percent']:>7.1f}%   "
              + " / ".join(f"{100 * w[a]:.0f} %" for a in "xyz"))
    print(f"{'  consistent':<28}{3.0:>10.2f}{5.0:>7.1f}%   95 / 95 / 95 %")
    _print_learnt(rep)
    lp = rep["loop"]
    print(f"\nloop {lp['rate_hz']:.0f} Hz, {lp['cycles']} cycles, {lp['overruns']} overruns, "
          f"compute median {lp['cycle_compute_us']['median']:.0f} us (p99 "
          f"{lp['cycle_compute_us']['p99']:.0f}); estimator {rep['estimator']['frames']} frames, "
          f"{rep['estimator']['latency_ms']['median']:.2f} ms median; CAN "
          f"{rep['can']['bus_load_percent']:.1f} % load, {rep['can']['errors']} errors; faults: "
          f"{len(rep['faults'])}")
    ok = lambda c: "ok" if c else "MISSED"  # noqa: E731
    print(f"\n{'target':<50}{'measured':>10}  status")
    for e in rep["instruments"]:
        if not e.get("commanded", True):
            print(f"{e['name'] + ': never commanded':<50}{'held':>10}  -")
            continue
        r = e["tracking_rms_mm"]["3d"]
        ol = e.get("open_loop_rms_mm", {}).get("3d", math.nan)
        print(f"{e['name'] + ': tracking RMS <= 0.5 mm (3d)':<50}{r:>8.3f}mm  {ok(r <= 0.5)}")
        if math.isfinite(ol):
            share = OPEN_LOOP_SHARE[rep.get("world", "exact")]
            print(f"{e['name'] + f': <= {100 * share:.0f} % of open loop':<50}"
                  f"{100 * r / ol:>9.1f}%  {ok(r <= share * ol)}")
        if not e["settling_times_s"]:
            print(f"{e['name'] + ': steps':<50}{'none':>10}  -")
            continue
        st = e["settling_time_s"]
        shown = f"{st:>9.2f}s" if math.isfinite(st) else f"{'never':>10}"
        print(f"{e['name'] + ': step settles within 0.5 mm in <= 0.6 s':<50}"
              f"{shown}  {ok(st <= 0.6)}")
        print(f"{e['name'] + ': overshoot <= 10 %':<50}{e['overshoot_percent']:>9.1f}%  "
              f"{ok(e['overshoot_percent'] <= 10)}")
    if not rep["realtime"]:
        need = 2.0 if rep["camera"] == "render" else 10.0
        label = f"simulation >= {need:g}x real time ({rep['camera']} camera)"
        print(f"{label:<50}{rep['realtime_factor']:>9.1f}x  "
              f"{ok(rep['realtime_factor'] >= need)}")
        if "reference_us" in rep:
            ref = rep["reference_us"]
            print(f"  this machine now: a fixed reference work took {ref['before']:.0f} us "
                  f"before the run and {ref['after']:.0f} us after (as `bench servo` prints "
                  f"it)")
        if rep.get("recorded"):
            print("  recorded as it ran (telemetry.mcap, can.log, annotated.mp4), in the loop's "
                  "time: --no-record times the simulation alone")
