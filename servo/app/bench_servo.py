"""``endoservo bench servo``: the servo cycle's cost for two instruments.

Per cycle: both controllers (tip IK, law, supervisor, ruckig) and the drive group's own work
on the CAN bus (encode, transmit, SYNC, decode, supervision: the wait for the drives'
answer excluded), following the default teleop script with estimates arriving at 30 fps.
The round trip, drives included, is printed beside it.

The budget's figure is taken on the simulation's direct bus, which says how long the
simulated drives took inside each send (`DirectBus.peer_s`), so the client's own share is
what is left. The same cycles on python-can's threaded ``virtual`` bus are printed beside
it, as this benchmark took them before: there the client's sends also pay for the mock
(a deep copy of every frame, about 9 us, seven a cycle) and wait on the interpreter lock
while the receiving threads run the simulated drives, costs a real interface (a packed
frame written to a socket, the drives on other devices) does not have.

The telemetry recording (`RunRecording`, as ``run`` and ``sim`` write it) is timed on
cycles paced by the wall clock, as the real loop runs them: what the cycle itself pays
(the per-cycle values as plain data into the batch: joint demand and actual, teleop targets,
the true tips every fourth cycle, supervisor states, the estimates; and each batch handed to
the sender thread), the writer process's CPU time per cycle, and how much later the cycles
start with the recording on than without it.

A fixed reference work (`reference_us`, none of this project's code) is timed before and
after the back-to-back cycles: on a shared machine whose speed drifts, the cycle's compute
over it is the figure to compare between runs.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.sim.rig import InProcessRig
from drivers.teleop.scripted import ScriptedTeleop, default_script
from estimator import InstrumentModel, Tracker, make_camera
from servo.controller import InstrumentController

from .config import Config
from .recording import RunRecording
from .reference import reference_us
from .sim import start_pose

TARGET_US = 250.0
RECORDING_SHARE = 0.10  # of the cycle budget


def _session(config: Config, cycles: int, record: bool, paced: bool,
             direct: bool = False) -> dict:
    """``cycles`` servo cycles; with ``record`` into a telemetry recorder, ``paced`` on the
    wall clock's deadlines (sleeping between them, as the real loop does) instead of back to
    back; ``direct``: on the direct bus instead of the threaded virtual one. Times in
    microseconds."""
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
    out = {k: [] for k in ("control", "can", "trip", "record", "late")}
    with tempfile.TemporaryDirectory() as tmp, InProcessRig(
            list(config.drives), config.can, config.sim, initial_q=q0, direct=direct) as rig:
        recording = RunRecording(Path(tmp), names, "", {}, 0.0) if record else None
        recorder = recording.mcap if recording is not None else None
        fb = rig.group.start()
        for c, o in zip(controllers, order, strict=True):
            c.hold_here(fb.positions[o])
            c.supervisor.enable(0.0)
            c.supervisor.drives_enabled(0.0)
        start = time.perf_counter()
        for k in range(cycles):
            if paced:
                deadline = start + k * period
                time.sleep(max(0.0, deadline - time.perf_counter()))
                out["late"].append(time.perf_counter() - deadline)
            t = k * period
            motor = [fb.positions[o] for o in order]
            recorded = 0.0
            if k % int(round(1 / (30 * period))) == 0:  # a camera frame (not timed here)
                for i, (c, tr, n, m) in enumerate(zip(controllers, trackers, names, models,
                                                      strict=True)):
                    q_true = rig.bank.true_q(n)
                    uv, _ = camera.project(m.points(q_true))
                    prior = motor[names.index(n)] + c.law.offset
                    e = tr.update(uv, 0.5, prior, t)
                    c.on_estimate(e, uv)
                    if recorder is not None:
                        r0 = time.perf_counter()
                        recorder.estimate(t, i, e, prior, uv, np.full(3, 0.5))
                        recorded += time.perf_counter() - r0
            samples = teleop.poll(t)
            t0 = time.perf_counter()
            setpoints = np.array(fb.positions)
            for i, (c, n) in enumerate(zip(controllers, names, strict=True)):
                s = samples[n]
                setpoints[order[i]] = c.step(t, s.tip_mm, s.time_s, s.enable, motor[i])
            t1 = time.perf_counter()
            if recorder is not None:
                demand = np.array([setpoints[o] for o in order])
                true_tips = ([m.tip(q) for m, q in zip(models, motor, strict=True)]
                             if k % 4 == 0 else None)
                r0 = time.perf_counter()
                recorder.cycle(t, demand, np.array(motor), [samples[n].tip_mm for n in names],
                               true_tips)
                recorder.supervisors(t, [c.supervisor for c in controllers])
                out["record"].append(recorded + time.perf_counter() - r0)
            t2 = time.perf_counter()
            fb = rig.group.cycle(setpoints)
            t3 = time.perf_counter()
            out["control"].append(t1 - t0)
            out["can"].append(rig.group.last_cost_s)
            out["trip"].append(t3 - t2)
        if recording is not None:
            recording.close()
            out["writer"] = [recording.writer_cpu_s / cycles]
    return {k: np.array(v) * 1e6 for k, v in out.items()}


def _stats(v: np.ndarray) -> dict:
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "mean": float(np.mean(v))}


def run(config: Config, cycles: int = 2500, paced_cycles: int = 1000) -> dict:
    """Back to back without recording: the cycle's compute. Then paced on the wall clock,
    without and with the telemetry recorder: what recording adds to the cycle, and to how
    late the cycle starts (the writer thread works between cycles, under the same
    interpreter lock)."""
    period = config.can.period_s
    before = reference_us()
    fast = _session(config, cycles, record=False, paced=False, direct=True)
    after = reference_us()  # the bracket around the budget's figure, as close as it can be
    virtual = _session(config, cycles, record=False, paced=False)
    plain = _session(config, paced_cycles, record=False, paced=True)
    recorded = _session(config, paced_cycles, record=True, paced=True)
    reference = 0.5 * (before + after)
    compute = fast["control"] + fast["can"]
    return {"instruments": len(config.instruments), "cycles": cycles, "rate_hz": 1.0 / period,
            "reference_us": {"before": before, "after": after},
            "cycle_over_reference": float(np.median(compute)) / reference,
            "cycle_compute_us": _stats(compute),
            "control_us": _stats(fast["control"]), "can_client_us": _stats(fast["can"]),
            "can_round_trip_us": _stats(fast["trip"]),
            "virtual_bus": {"cycle_compute_us": _stats(virtual["control"] + virtual["can"]),
                            "can_client_us": _stats(virtual["can"]),
                            "can_round_trip_us": _stats(virtual["trip"])},
            "paced_cycles": paced_cycles,
            "recording_in_cycle_us": _stats(recorded["record"]),
            "recording_writer_us_per_cycle": float(recorded["writer"][0]),
            "start_late_us": {"without_recording": _stats(plain["late"]),
                              "with_recording": _stats(recorded["late"])},
            "paced_cycle_compute_us": {
                "without_recording": _stats(plain["control"] + plain["can"]),
                "with_recording": _stats(recorded["control"] + recorded["can"]
                                         + recorded["record"])},
            "recording_overhead_us": float(
                np.median(recorded["control"] + recorded["can"] + recorded["record"])
                - np.median(plain["control"] + plain["can"])),
            "recording_share_of_budget": float(np.mean(recorded["record"])) / TARGET_US}


def main(config: Config, as_json: bool) -> int:
    r = run(config)
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"\nservo cycle, {r['instruments']} instruments, {r['cycles']} cycles at "
          f"{r['rate_hz']:.0f} Hz [us]{'median':>12}{'p99':>10}")
    v = r["virtual_bus"]
    for label, value in (("controllers (IK, law, ruckig)", r["control_us"]),
                         ("CAN, controller side", r["can_client_us"]),
                         ("cycle compute (the two)", r["cycle_compute_us"]),
                         ("CAN round trip, drives included", r["can_round_trip_us"]),
                         ("on the virtual bus: CAN, controller side", v["can_client_us"]),
                         ("  cycle compute", v["cycle_compute_us"]),
                         ("  CAN round trip, drives included", v["can_round_trip_us"])):
        print(f"{label:<46}{value['median']:10.1f}{value['p99']:10.1f}")
    print(f"\npaced on the wall clock, {r['paced_cycles']} cycles [us]{'median':>23}"
          f"{'p99':>10}{'mean':>10}")
    rows = (("recording, in the cycle (copy, enqueue)", r["recording_in_cycle_us"]),
            ("cycle compute, without recording", r["paced_cycle_compute_us"]
             ["without_recording"]),
            ("cycle compute, with recording", r["paced_cycle_compute_us"]["with_recording"]),
            ("cycle start late, without recording", r["start_late_us"]["without_recording"]),
            ("cycle start late, with recording", r["start_late_us"]["with_recording"]))
    for label, v in rows:
        print(f"{label:<46}{v['median']:10.1f}{v['p99']:10.1f}{v['mean']:10.1f}")
    print(f"{'writer process, CPU time per cycle':<46}"
          f"{r['recording_writer_us_per_cycle']:>30.1f}")
    ref = r["reference_us"]
    print(f"\nthis machine now: the reference work took {ref['before']:.1f} us before the cycles "
          f"and {ref['after']:.1f} us after;\nthe cycle's median compute is "
          f"{r['cycle_over_reference']:.2f} times it")
    med = r["cycle_compute_us"]["median"]
    print(f"\n{'target':<46}{'measured':>10}  status")
    print(f"{'cycle compute <= 250 us median':<46}{med:>8.1f}us  "
          f"{'ok' if med <= TARGET_US else 'MISSED'}")
    share = r["recording_share_of_budget"]
    print(f"{'recording in the cycle <= 10 % of 250 us (mean)':<46}{100 * share:>9.1f}%  "
          f"{'ok' if share <= RECORDING_SHARE else 'MISSED'}")
    print(f"  median paced cycle compute, with recording minus without: "
          f"{r['recording_overhead_us']:+.1f} us")
    return 0
