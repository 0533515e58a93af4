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
start with the recording on than without it. Then the same with the run watched as it goes
(``--ros2 --live``: the ROS 2 peer given the recording's batches, a Foxglove server in the
writer's process, the batches every `SHARED_BATCH_PERIOD_S`): what that adds to the cycle,
the two kinds of session taken in turn, twice, so that a drift of the machine's speed falls
on both.

A fixed reference work (`reference_us`, none of this project's code) is timed before and
after the back-to-back cycles: on a shared machine whose speed drifts, the cycle's compute
over it is the figure to compare between runs.
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.sim.camera import FPS
from drivers.sim.rig import InProcessRig
from drivers.teleop.scripted import ScriptedTeleop, default_script
from estimator import Tracker
from servo.app.reference import reference_us
from servo.app.sim import start_pose
from servo.bench.can import BenchFault
from servo.config import Config
from servo.record.recording import RunRecording
from servo.record.telemetry import JOINTS
from servo.ros2.link import Ros2Link
from servo.station import Station

TARGET_US = 250.0
RECORDING_SHARE = 0.10  # of the cycle budget
WATCHED_TARGET_US = 20.0  # what --ros2 --live add to the cycle, median


class _Timed:
    """The recorder the station writes to, with the time its calls take (``s``, seconds)."""

    def __init__(self, inner) -> None:
        self.inner, self.s = inner, 0.0

    def _timed(self, method, *args) -> None:
        t0 = time.perf_counter()
        method(*args)
        self.s += time.perf_counter() - t0

    def cycle(self, *args) -> None:
        self._timed(self.inner.cycle, *args)

    def supervisors(self, *args) -> None:
        self._timed(self.inner.supervisors, *args)

    def event(self, *args) -> None:
        self._timed(self.inner.event, *args)


def _session(config: Config, cycles: int, record: bool, paced: bool,
             direct: bool = False, watched: bool = False) -> dict:
    """``cycles`` servo cycles; with ``record`` into a telemetry recorder, ``paced`` on the
    wall clock's deadlines (sleeping between them, as the real loop does) instead of back to
    back; ``direct``: on the direct bus instead of the threaded virtual one; ``watched``:
    the recording shared with a ROS 2 peer (`Ros2Link`) and served live (``--ros2 --live
    0``). Times in microseconds."""
    period = config.period_s
    station = Station(config, feedback=True)
    names, models, camera = station.names, station.models, station.camera
    q0 = {n: start_pose(m) for n, m in zip(names, models, strict=True)}
    teleop = ScriptedTeleop(default_script({n: m.tip(q0[n]) for n, m in zip(
        names, models, strict=True)}), period)
    trackers = [Tracker(m, camera, config.tracker) for m in models]
    out: dict[str, list[float]] = {k: [] for k in ("control", "can", "trip", "record", "late")}
    with tempfile.TemporaryDirectory() as tmp, InProcessRig(
            list(config.drives), config.can, config.sim, initial_q=q0, direct=direct) as rig:
        recording = RunRecording(Path(tmp), names, "", {}, 0.0,
                                 live_port=0 if watched else None) if record else None
        link = Ros2Link(names, JOINTS, config.ros2, sim=True) if watched else None
        if link is not None and recording is not None:
            link.attach(recording)
        if recording is not None:
            recording.wait_ready()  # (the writer's start-up, a second's CPU, not in them)
        recorder = _Timed(recording.mcap) if recording is not None else None
        station.recorder = recorder  # the station's own recording path, timed
        fb = rig.group.start()
        station.start(fb)
        frame_every = int(round(1 / (FPS * period)))
        start = time.perf_counter()
        for k in range(cycles):
            if paced:
                deadline = start + k * period
                time.sleep(max(0.0, deadline - time.perf_counter()))
                out["late"].append(time.perf_counter() - deadline)
            t = k * period
            recorded = 0.0
            if k % frame_every == 0:  # a camera frame (not timed here)
                prior = station.predicted(station.motors(fb))
                frame = []
                for n, m, tr, p in zip(names, models, trackers, prior, strict=True):
                    uv, _ = camera.project(m.points(rig.bank.true_q(n)))
                    frame.append((tr.update(uv, 0.5, p, t), uv))
                station.on_frame([e for e, _ in frame], [uv for _, uv in frame])
                if recorder is not None:
                    r0 = time.perf_counter()
                    for i, ((e, uv), p) in enumerate(zip(frame, prior, strict=True)):
                        recorder.inner.estimate(t, i, e, p, uv, np.full(3, 0.5))
                    recorded += time.perf_counter() - r0
            samples = teleop.poll(t)
            true_tips = ([m.tip(q) for m, q in zip(models, station.motors(fb), strict=True)]
                         if recorder is not None and k % 4 == 0 else None)
            t0 = time.perf_counter()
            cycle = station.step(t, samples, fb, true_tips)
            t1 = time.perf_counter()
            in_step = 0.0
            if recorder is not None:
                in_step, recorder.s = recorder.s, 0.0
                out["record"].append(recorded + in_step)
            t2 = time.perf_counter()
            fb = rig.group.cycle(cycle.setpoints)
            station.on_feedback(t, fb)
            t3 = time.perf_counter()
            out["control"].append(t1 - t0 - in_step)
            out["can"].append(rig.group.last_cost_s)
            out["trip"].append(t3 - t2)
        if station.faults:
            raise BenchFault("; ".join(str(f) for f in station.faults))
        if recording is not None:
            recording.close()
            out["writer"] = [recording.writer_cpu_s / cycles]
        if link is not None:
            link.close()
            out["ros2_dropped"] = [link.counters["dropped"] / 1e6]  # (times 1e6 below)
            out["ros2_sent"] = [link.counters["sent"] / 1e6]
            if link.check() is not None:
                raise BenchFault(f"the ROS 2 peer: {link.error}")
    return {k: np.array(v) * 1e6 for k, v in out.items()}


def _pool(sessions: list[dict]) -> dict:
    """The samples of several sessions of one kind, together."""
    return {k: np.concatenate([s[k] for s in sessions]) for k in sessions[0]}


def _stats(v: np.ndarray) -> dict:
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "mean": float(np.mean(v))}


def run(config: Config, cycles: int = 2500, paced_cycles: int = 1000) -> dict:
    """Back to back without recording: the cycle's compute. Then paced on the wall clock,
    without and with the telemetry recorder: what recording adds to the cycle, and to how
    late the cycle starts (the writer thread works between cycles, under the same
    interpreter lock)."""
    period = config.period_s
    before = reference_us()
    fast = _session(config, cycles, record=False, paced=False, direct=True)
    after = reference_us()  # the bracket around the budget's figure, as close as it can be
    virtual = _session(config, cycles, record=False, paced=False)
    plain = _session(config, paced_cycles, record=False, paced=True)
    recorded, watched = [], []
    for _ in range(2):  # in turn: the machine's drift on both
        recorded.append(_session(config, paced_cycles // 2, record=True, paced=True))
        watched.append(_session(config, paced_cycles // 2, record=True, paced=True,
                                watched=True))
    recorded, peer = _pool(recorded), _pool(watched)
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
            "recording_writer_us_per_cycle": float(np.mean(recorded["writer"])),
            "watched_in_cycle_us": _stats(peer["record"]),
            "watched_added_us": float(np.median(peer["record"])
                                      - np.median(recorded["record"])),
            "ros2_records": {"sent": int(np.sum(peer["ros2_sent"])),
                             "dropped": int(np.sum(peer["ros2_dropped"]))},
            "start_late_watched_us": _stats(peer["late"]),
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
    for label, v in (("recording, watched (--ros2 --live), in the cycle",
                      r["watched_in_cycle_us"]),
                     ("cycle start late, watched", r["start_late_watched_us"])):
        print(f"{label:<46}{v['median']:10.1f}{v['p99']:10.1f}{v['mean']:10.1f}")
    m = r["ros2_records"]
    print(f"  the ROS 2 peer was given {m['sent']} records, {m['dropped']} dropped (its buffer "
          "full); the live view serves from the recording's writer process")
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
    added = r["watched_added_us"]
    print(f"{'--ros2 --live add to the cycle <= 20 us median':<46}{added:>+8.1f}us  "
          f"{'ok' if added <= WATCHED_TARGET_US else 'MISSED'}")
    return 0
