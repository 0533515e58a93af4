"""Tip tracking over hardware in the loop, against the lockstep simulation's on the same
script: does the tip go where the master says when the bus, the camera and the clock are
real?

Over HIL the truth is drives-sim's (``--truth``): the true tips of each streamed frame, with
the monotonic time its joints were read. The target at that time is the loop's, from the
run's telemetry (``/NAME/teleop_target``, stamped ``start_ns`` + run time) and the run's
origin (``loop.origin_monotonic_s`` in its report). The error is taken where the lockstep
simulation takes it (`servo.app.sim_report.steady_part`: after the hold, not just after a
step), so both figures are of the same part of the same script, one at 30 frames a second,
the other at every cycle.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from drivers.teleop.scripted import make_scripts
from servo.config import Config

__all__ = ["hil_tracking", "lockstep_tracking"]


def _truth(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """drives-sim's truth CSV: each instrument's (capture times (n,), true tips (n, 3))."""
    rows: dict[str, tuple[list, list]] = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            t, p = rows.setdefault(r["instrument"], ([], []))
            t.append(float(r["capture_s"]))
            p.append([float(r["tip_x_mm"]), float(r["tip_y_mm"]), float(r["tip_z_mm"])])
    return {n: (np.array(t), np.array(p)) for n, (t, p) in rows.items()}


def hil_tracking(run_dir: Path, truth_csv: Path, config: Config, script: str = "eight"
                 ) -> dict[str, float]:
    """Each instrument's tip tracking RMS, 3d [mm], over a ``run --out run_dir`` against
    drives-sim's ``--truth truth_csv``: at each frame, the true tip against the target the
    loop held at the frame's capture (the last one it had: targets are held a cycle). The
    run's targets are read as the report reads them (`servo.report.page.load_run`)."""
    from servo.app.sim_report import steady_part
    from servo.report.page import load_run

    data, report = load_run(run_dir)
    origin = float(report["loop"]["origin_monotonic_s"])
    scripts = make_scripts(script, {g.name: np.zeros(3) for g in config.instruments})
    truth = _truth(truth_csv)
    out = {}
    for i, n in enumerate(data.names):
        heard = np.all(np.isfinite(data.target[:, i]), axis=1)
        tt, target = data.t[heard], data.target[heard, i]
        tc, true = truth.get(n, (np.zeros(0), np.zeros((0, 3))))
        t = tc - origin  # the frames' capture times, in the run's time
        keep = steady_part(t, scripts[n]) & (t <= tt[-1] if tt.size else
                                             np.zeros(t.size, bool))
        j = np.searchsorted(tt, t[keep], side="right") - 1
        ok = j >= 0
        if not ok.any():
            out[n] = float("nan")
            continue
        err = true[keep][ok] - target[j[ok]]
        out[n] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    return out


def lockstep_tracking(config: Config, duration_s: float, script: str = "eight"
                      ) -> dict[str, float]:
    """The same figure from the lockstep simulation (rendered camera, the direct bus) of
    ``config`` on ``script`` for ``duration_s``."""
    from servo.app.sim import SimOptions, run_once
    from servo.app.sim_report import report

    opts = SimOptions(duration_s=duration_s, script=script, baseline=False, record=False)
    closed = run_once(config, opts, feedback=True)
    rep = report(config, closed, None)
    return {e["name"]: float(e["tracking_rms_mm"]["3d"]) for e in rep["instruments"]}
