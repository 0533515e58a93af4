"""``endoservo bench servo``: the servo cycle's cost for two instruments.

Per cycle: both controllers (tip IK, law, supervisor, ruckig) and the drive group's own work
on the CAN bus (encode, transmit, SYNC, decode, supervision: the wait for the drives'
answer excluded), on the in-process virtual bus, following the default teleop script with
estimates arriving at 30 fps. The round trip, drives included, is printed beside it.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np

from drivers.sim.rig import InProcessRig
from drivers.teleop.scripted import ScriptedTeleop, default_script
from estimator import InstrumentModel, Tracker, make_camera
from servo.controller import InstrumentController

from .config import Config
from .sim import start_pose

TARGET_US = 250.0


def run(config: Config, cycles: int = 2500) -> dict:
    period = config.can.period_s
    names = [g.name for g in config.instruments]
    models = [InstrumentModel(g) for g in config.instruments]
    camera = make_camera(config.camera)
    q0 = {g.name: start_pose(m) for g, m in zip(config.instruments, models, strict=True)}
    teleop = ScriptedTeleop(default_script({n: m.tip(q0[n]) for n, m in zip(
        names, models, strict=True)}), period)
    trackers = [Tracker(m, camera, config.tracker) for m in models]
    controllers = [InstrumentController(m, camera, config.servo.law, dataclasses.replace(
        config.servo.motion, lower=g.limits.lower, upper=g.limits.upper),
        config.servo.supervisor, period, q0[g.name])
        for g, m in zip(config.instruments, models, strict=True)]
    index = {(d.instrument, d.joint.index): k for k, d in enumerate(config.drives)}
    order = [[index[(n, j)] for j in range(3)] for n in names]
    control, can_cost, trip = [], [], []
    with InProcessRig(list(config.drives), config.can, config.sim, initial_q=q0) as rig:
        fb = rig.group.start()
        for c, o in zip(controllers, order, strict=True):
            c.hold_here(fb.positions[o])
            c.supervisor.enable(0.0)
            c.supervisor.drives_enabled(0.0)
        for k in range(cycles):
            t = k * period
            motor = [fb.positions[o] for o in order]
            if k % int(round(1 / (30 * period))) == 0:  # a camera frame (not timed here)
                for c, tr, n, m in zip(controllers, trackers, names, models, strict=True):
                    q_true = rig.bank.true_q(n)
                    uv, _ = camera.project(m.points(q_true))
                    c.on_estimate(tr.update(uv, 0.5, motor[names.index(n)] + c.law.offset, t),
                                  uv)
            samples = teleop.poll(t)
            t0 = time.perf_counter()
            setpoints = np.array(fb.positions)
            for i, (c, n) in enumerate(zip(controllers, names, strict=True)):
                s = samples[n]
                setpoints[order[i]] = c.step(t, s.tip_mm, s.time_s, s.enable, motor[i])
            t1 = time.perf_counter()
            fb = rig.group.cycle(setpoints)
            t2 = time.perf_counter()
            control.append(t1 - t0)
            can_cost.append(rig.group.last_cost_s)
            trip.append(t2 - t1)
    control, can_cost, trip = (np.array(x) * 1e6 for x in (control, can_cost, trip))
    total = control + can_cost

    def stats(v):
        return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99))}

    return {"instruments": len(names), "cycles": cycles, "rate_hz": 1.0 / period,
            "cycle_compute_us": stats(total), "control_us": stats(control),
            "can_client_us": stats(can_cost), "can_round_trip_us": stats(trip)}


def main(config: Config, as_json: bool) -> int:
    r = run(config)
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"\nservo cycle, {r['instruments']} instruments, {r['cycles']} cycles at "
          f"{r['rate_hz']:.0f} Hz [us]{'median':>12}{'p99':>10}")
    for key, label in (("control_us", "controllers (IK, law, ruckig)"),
                       ("can_client_us", "CAN, controller side"),
                       ("cycle_compute_us", "cycle compute (the two)"),
                       ("can_round_trip_us", "CAN round trip, drives included")):
        print(f"{label:<46}{r[key]['median']:10.1f}{r[key]['p99']:10.1f}")
    med = r["cycle_compute_us"]["median"]
    print(f"\n{'target':<46}{'measured':>10}  status")
    print(f"{'cycle compute <= 250 us median':<46}{med:>8.1f}us  "
          f"{'ok' if med <= TARGET_US else 'MISSED'}")
    return 0
