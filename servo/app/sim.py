"""``endoservo sim``: the whole loop in simulation, and its report.

Simulated CiA 402 drives and the transmission with backlash on the virtual CAN bus (SYNC is
the clock: lockstep, or paced by the wall clock with ``--realtime``); the endoscope camera at
30 fps, rendered and run through the marker detector (or, with ``--camera points``, the true
projections plus pixel noise), each frame's estimate arriving 1-2 frames late; the tracker;
one controller per instrument at the CAN cycle rate; the scripted teleop (figure-eight at
5 mm/s, then 5 mm steps; or ``--script``), or with ``--teleop udp --realtime`` a master
device streaming to 127.0.0.1. With the baseline (default) the same scenario runs a second
time with the camera feedback off, motors driven by the IK alone: the open-loop figure (for
a UDP run, the targets it received are replayed).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from drivers.sim.rig import InProcessRig
from drivers.teleop.base import TeleopSource
from drivers.teleop.scripted import CsvScript, ScriptedTeleop, make_scripts
from drivers.teleop.udp import UdpTeleop
from estimator import InstrumentModel, make_camera
from servo.clock import RealClock, SimulatedClock
from servo.controller import InstrumentController
from servo.law import LawKind
from servo.loop import FixedRateLoop
from servo.supervisor import ServoState

from .bench_can import bus_load_percent
from .config import Config, format_config
from .errors import InputError
from .images import true_shapes
from .recording import RunRecording
from .reference import reference_us
from .report import write_report
from .sim_camera import CameraProcess, Capture, LocalCamera

FPS = 30.0
NAN3 = (math.nan, math.nan, math.nan)
SETTLE_MM = 0.5
EXCLUDE_AFTER_STEP_S = 1.0


@dataclass(frozen=True)
class SimOptions:
    duration_s: float | None = None  # None: the script's length
    realtime: bool = False
    law: LawKind = LawKind.IBVS
    camera: str = "render"
    baseline: bool = True
    seed: int = 0
    script: str = "eight"  # a built-in (eight, circle, steps) or a CSV file
    teleop: str = "script"  # or "udp": a master device on 127.0.0.1 (needs realtime)
    udp_port: int = 0  # 0: any free port
    bus: str = "direct"  # the drives' bus: "direct" (synchronous) or python-can's "virtual"
    record: bool = True  # with an output folder: telemetry.mcap, can.log, annotated.mp4
    camera_process: bool = True  # render and estimate in a process of their own


def start_pose(model: InstrumentModel) -> np.ndarray:
    """Where each instrument starts: a little inserted, rolled and bent toward the optical
    axis, the bands in view (the working pose of the image sequences)."""
    side = -math.copysign(1.0, float(model.geometry.T_cam_exit[0, 3]) or 1.0)
    return np.array([14.0, 1.2 * side, 0.9 * side])


class _Counter(can.Listener):
    def __init__(self) -> None:
        self.frames = 0

    def on_message_received(self, msg) -> None:
        self.frames += 1

    def frame(self, msg, channel) -> None:  # on the direct bus: counted, no copy made
        self.frames += 1


class SimInputError(InputError):
    """A simulation that cannot be run as asked (a UDP run without real time, a UDP run
    that heard nothing)."""


UDP_DEFAULT_S = 20.0
UDP_WORKSPACE_MM = 25.0  # the box around each start tip a UDP target is clamped to


def start_homes(config: Config) -> dict[str, np.ndarray]:
    """Each instrument's start tip (camera frame, mm): what a script's offsets are from."""
    models = {g.name: InstrumentModel(g) for g in config.instruments}
    return {n: m.tip(start_pose(m)) for n, m in models.items()}


def udp_teleop(homes: dict[str, np.ndarray], port: int = 0) -> UdpTeleop:
    """A master device on 127.0.0.1, its targets clamped around each home tip."""
    return UdpTeleop.around(homes, UDP_WORKSPACE_MM, "127.0.0.1", port)


def recorded_scripts(closed: dict) -> dict[str, CsvScript]:
    """The targets a run received, as scripts: a UDP run's report and its open-loop replay."""
    t = closed["log"]["t"]
    out = {}
    for i, n in enumerate(closed["names"]):
        target = closed["log"]["target"][:, i]
        heard = np.all(np.isfinite(target), axis=1)
        if not heard.any():
            raise SimInputError(f"no teleop target was received for {n}")
        out[n] = CsvScript(t[heard], target[heard])
    return out


def run_once(config: Config, opts: SimOptions, feedback: bool, progress=None,
             events=None, teleop: TeleopSource | None = None,
             recording: RunRecording | None = None) -> dict:
    """One run. ``events(k, t, rig, controllers)``, when given, is called at the start of
    every cycle: scripted incidents (a drive fault, an occlusion) for tests and studies.
    ``teleop``: a source other than ``opts.script`` (a UDP stream, a recorded run). An
    instrument not heard from yet holds; its target is logged as NaN. ``recording``: the
    run's telemetry, CAN log and annotated video, written as it goes."""
    period = config.can.period_s
    names = [g.name for g in config.instruments]
    models = [InstrumentModel(g) for g in config.instruments]
    camera = make_camera(config.camera)
    q0 = {g.name: start_pose(m) for g, m in zip(config.instruments, models, strict=True)}
    rng = np.random.default_rng(opts.seed)  # the frames' latencies
    shapes = true_shapes(config, opts.seed)  # the camera's too
    # started first: the workers' start-up overlaps the drives'
    sim_camera = (CameraProcess if opts.camera_process else LocalCamera)(
        config, opts.seed, recording is not None, opts.camera) if feedback \
        else contextlib.nullcontext()
    if teleop is None:
        teleop = ScriptedTeleop(make_scripts(opts.script, start_homes(config)), period)
    duration = opts.duration_s or getattr(teleop, "duration_s", UDP_DEFAULT_S)
    cycles = int(round(duration / period))
    law = dataclasses.replace(config.servo.law, kind=opts.law, feedback=feedback)
    controllers = []
    for g, m in zip(config.instruments, models, strict=True):
        lim = dataclasses.replace(config.servo.motion, lower=g.limits.lower,
                                  upper=g.limits.upper)
        controllers.append(InstrumentController(m, camera, law, lim, config.servo.supervisor,
                                                period, q0[g.name]))
    index = {(d.instrument, d.joint.index): k for k, d in enumerate(config.drives)}
    order = [[index[(n, j)] for j in range(3)] for n in names]
    # the drives' setpoints from the instruments' (3,) each in one step: the config makes
    # one drive per joint of every instrument, so the joints are a permutation of the drives
    to_drives = np.argsort([k for o in order for k in o])
    frames_rx = _Counter()
    log = {"t": np.zeros(cycles), "target": np.zeros((cycles, len(names), 3)),
           "true": np.zeros((cycles, len(names), 3)), "setpoint": np.zeros((cycles, len(names), 3)),
           "motor": np.zeros((cycles, len(names), 3)), "state": np.zeros((cycles, len(names)), int),
           "true_q": np.zeros((cycles, len(names), 3)), "offset": np.zeros((cycles, len(names), 3))}
    estimates, est_latency = [], []
    queue: list[tuple[float, float, list]] = []  # (release, capture time, encoders)
    faults: list = []
    state_codes = {s: i for i, s in enumerate(ServoState)}
    # direct: the simulated drives answer each SYNC inside the send, no bus threads
    with sim_camera, InProcessRig(list(config.drives), config.can, config.sim, initial_q=q0,
                                  direct=opts.bus == "direct") as rig:
        rig.listen(frames_rx)
        if recording is not None:
            rig.record(recording.can)
        fb = rig.group.start()
        for c, n in zip(controllers, names, strict=True):
            q_m = fb.positions[order[names.index(n)]]
            c.hold_here(q_m)
            c.supervisor.enable(0.0)
            c.supervisor.drives_enabled(0.0)
        if feedback:  # its start-up, like the drives', is not the simulation's time
            sim_camera.wait_ready()
        if recording is not None:  # nor the writer's
            recording.wait_ready()
        next_frame = [0.0]
        frame_no = [0]
        wall0 = time.perf_counter()

        def camera_frame(t: float, motor_q: list[np.ndarray]) -> None:
            true_q = [rig.bank.true_q(n) for n in names]
            latency = rng.uniform(1.0, 2.0) / FPS
            sim_camera.capture(Capture.of(frame_no[0], t, true_q, motor_q, last_targets))
            queue.append((t + latency, t, motor_q))
            frame_no[0] += 1

        def process(capture: float, motor_q: list, now: float) -> None:
            frame = sim_camera.result()
            ests, pixels, sigmas = frame.estimates, frame.pixels, frame.sigmas
            true_tips, view = frame.true_tips, frame.view_jpeg
            est_latency.append(frame.latency_s)
            if recording is not None and frame.image_jpeg is not None:
                recording.mcap.image_jpeg(capture, frame.image_jpeg)
            for i, (c, e, px, sg) in enumerate(zip(controllers, ests, pixels, sigmas,
                                                   strict=True)):
                c.on_estimate(e, px, sg)
                estimates.append((capture, i, e.valid, e.p_cam_tip.copy(), true_tips[i]))
                if recording is not None:
                    recording.mcap.estimate(now, i, e, motor_q[i], px, sg)
            if recording is not None and view is not None:
                recording.annotated_jpeg(now, view)

        last_targets: list = [None] * len(names)

        def record_cycle(k: int, t: float) -> None:
            # the true tips (simulation only) at a quarter of the rate: for plots, and the
            # recording stays within its share of the cycle
            recording.mcap.cycle(t, log["setpoint"][k], log["motor"][k], last_targets,
                                 list(log["true"][k]) if k % 4 == 0 else None)
            recording.mcap.supervisors(t, [c.supervisor for c in controllers])

        def step(k: int, t: float) -> bool:
            nonlocal fb
            if events is not None:
                events(k, t, rig, controllers)
            motor = [fb.positions[o] for o in order]
            if feedback and t + 1e-9 >= next_frame[0]:
                # the encoders' prediction of the true joints: motors plus the known offset
                camera_frame(t, [m + c.law.offset for m, c in zip(motor, controllers,
                                                                   strict=True)])
                next_frame[0] += 1.0 / FPS
            if recording is not None:
                recording.time_s = t
            while queue and queue[0][0] <= t + 1e-9:
                _, capture, data = queue.pop(0)
                process(capture, data, t)
            samples = teleop.poll(t)
            demand, targets = [], []
            for i, (c, n) in enumerate(zip(controllers, names, strict=True)):
                s = samples.get(n)
                if s is None:  # nothing heard yet: the supervisor holds
                    demand.append(c.step(t, models[i].tip(motor[i]), -1.0, False, motor[i]))
                    targets.append(NAN3)
                else:
                    demand.append(c.step(t, s.tip_mm, s.time_s, s.enable, motor[i]))
                    targets.append(s.tip_mm)
                    last_targets[i] = s.tip_mm
            # a cycle's rows at once: one array write each, not one per instrument
            true_q = [rig.bank.true_q(n) for n in names]
            log["target"][k] = targets
            log["setpoint"][k] = demand
            log["motor"][k] = motor
            log["state"][k] = [state_codes[c.supervisor.state] for c in controllers]
            log["true_q"][k] = true_q
            log["offset"][k] = [c.law.offset for c in controllers]
            if recording is not None and k % 4 == 0:  # the recording's, now (all after)
                log["true"][k] = [shape.tip(q) for shape, q in zip(shapes, true_q, strict=True)]
            if recording is not None:
                record_cycle(k, t)
            fb = rig.group.cycle(np.concatenate(demand)[to_drives])
            for f in fb.faults:
                faults.append(f)
                if recording is not None:
                    recording.mcap.event(t, "error", "drives", str(f))
                for c in controllers:
                    c.supervisor.trip(t, str(f))
            log["t"][k] = t
            if progress and k % 50 == 0:
                progress(k, cycles)
            return True

        clock = RealClock() if opts.realtime else SimulatedClock()
        loop = FixedRateLoop(period, clock, capacity=cycles + 1)
        stats = loop.run(step, cycles)
        wall = time.perf_counter() - wall0
        # the true tips, from the true joints logged: nothing in the loop depends on them
        # (but the recording's quarter, taken there), so they are not its work
        for k in range(stats.cycles):
            log["true"][k] = [shape.tip(q) for shape, q in
                              zip(shapes, log["true_q"][k], strict=True)]
        if progress:
            progress(cycles, cycles)
        frames_tx = stats.cycles * (len(config.drives) + 1)
        load = bus_load_percent(rig.group, config.can.cycle_rate_hz,
                                config.can.heartbeat_period_ms, config.bus.bitrate)
        errors = rig.group.watcher.error_frames
    out = {"log": log, "estimates": estimates, "estimator_latency_s": est_latency,
            "stats": stats, "wall_s": wall, "sim_s": stats.cycles * period, "faults": faults,
            "names": names, "controllers": controllers, "realtime": opts.realtime,
            "teleop": dict(getattr(teleop, "counters", {})),
            "camera": opts.camera if feedback else "off", "script": opts.script,
            "can": {"frames_tx": frames_tx, "frames_rx": frames_rx.frames,
                    "bus_load_percent": load, "errors": errors}}
    out["scripts"] = getattr(teleop, "scripts", None) or recorded_scripts(out)
    return out


def _rms(e: np.ndarray) -> dict:
    if e.size == 0:
        return {"x": math.nan, "y": math.nan, "z": math.nan, "3d": math.nan}
    r = np.sqrt(np.mean(e ** 2, axis=0))
    return {"x": float(r[0]), "y": float(r[1]), "z": float(r[2]),
            "3d": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))}


def _continuous(t: np.ndarray, script) -> np.ndarray:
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


def report(config: Config, closed: dict, open_loop: dict | None) -> dict:
    t = closed["log"]["t"]
    out = {"sim_time_s": closed["sim_s"], "wall_time_s": closed["wall_s"],
           "realtime_factor": closed["sim_s"] / max(closed["wall_s"], 1e-9),
           "camera": closed["camera"], "script": closed["script"],
           "realtime": closed["realtime"], "teleop": closed["teleop"], "instruments": []}
    for i, name in enumerate(closed["names"]):
        script = closed["scripts"][name]
        true, target = closed["log"]["true"][:, i], closed["log"]["target"][:, i]
        mask = _continuous(t, script) & np.all(np.isfinite(target), axis=1)
        err = true[mask] - target[mask]
        est = [(e[3] - e[4]) for e in closed["estimates"] if e[1] == i and e[2]]
        all_est = [e for e in closed["estimates"] if e[1] == i]
        settling, overshoot = _steps(t, true, target, script)
        entry = {"name": name, "tracking_rms_mm": _rms(err),
                 "max_tracking_error_mm": float(np.max(np.linalg.norm(err, axis=1)))
                 if err.size else math.nan,
                 "estimation_rms_mm": _rms(np.array(est).reshape(-1, 3)),
                 "estimate_valid_fraction": float(np.mean([e[2] for e in all_est]))
                 if all_est else math.nan,
                 "settling_time_s": max(settling) if settling else math.nan,
                 "settling_times_s": settling,
                 "overshoot_percent": max(overshoot) if overshoot else math.nan,
                 "roll_scaled_cycles": closed["controllers"][i].roll_scaled,
                 "model_carried_frames": closed["controllers"][i].confirmed_only,
                 "unreachable_targets": closed["controllers"][i].law.unreachable}
        if open_loop is not None:
            ot = open_loop["log"]["true"][:, i]
            otg = open_loop["log"]["target"][:, i]
            entry["open_loop_rms_mm"] = _rms(ot[mask] - otg[mask])
        out["instruments"].append(entry)
    s = closed["stats"]
    out["loop"] = {"rate_hz": s.rate_hz, "cycles": s.cycles, "overruns": s.overruns,
                   "cycle_compute_us": s.compute_us, "jitter_us": s.jitter_us}
    lat = np.array(closed["estimator_latency_s"]) * 1e3
    out["estimator"] = {"frames": int(len(lat)),
                        "latency_ms": {"median": float(np.median(lat)) if lat.size else 0.0,
                                       "p99": float(np.percentile(lat, 99)) if lat.size else 0.0}}
    out["can"] = closed["can"]
    out["faults"] = [str(f) for f in closed["faults"]]
    return out


def write_outputs(out_dir: Path, rep: dict, closed: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2))
    log = closed["log"]
    states = list(ServoState)
    with open(out_dir / "telemetry.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "instrument", "state", "target_x_mm", "target_y_mm", "target_z_mm",
                    "tip_x_mm", "tip_y_mm", "tip_z_mm", "motor_q1_mm", "motor_q2_rad",
                    "motor_q3_rad", "setpoint_q1_mm", "setpoint_q2_rad", "setpoint_q3_rad",
                    "true_q1_mm", "true_q2_rad", "true_q3_rad"])
        for k in range(len(log["t"])):
            for i, name in enumerate(closed["names"]):
                w.writerow([f"{log['t'][k]:.4f}", name, states[log["state"][k, i]].value,
                            *(f"{v:.4f}" for v in log["target"][k, i]),
                            *(f"{v:.4f}" for v in log["true"][k, i]),
                            *(f"{v:.5f}" for v in log["motor"][k, i]),
                            *(f"{v:.5f}" for v in log["setpoint"][k, i]),
                            *(f"{v:.5f}" for v in log["true_q"][k, i])])
    with open(out_dir / "estimates.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["capture_time_s", "instrument", "valid", "est_x_mm", "est_y_mm", "est_z_mm",
                    "true_x_mm", "true_y_mm", "true_z_mm"])
        for capture, i, valid, est, true in closed["estimates"]:
            w.writerow([f"{capture:.4f}", closed["names"][i], int(valid),
                        *(f"{v:.4f}" for v in est), *(f"{v:.4f}" for v in true)])
    write_report(out_dir)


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
        r = e["tracking_rms_mm"]["3d"]
        ol = e.get("open_loop_rms_mm", {}).get("3d", math.nan)
        print(f"{e['name'] + ': tracking RMS <= 0.5 mm (3d)':<50}{r:>8.3f}mm  {ok(r <= 0.5)}")
        if math.isfinite(ol):
            print(f"{e['name'] + ': <= 10 % of open loop':<50}{100 * r / ol:>9.1f}%  "
                  f"{ok(r <= 0.1 * ol)}")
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


def main(config: Config, opts: SimOptions, out_dir: Path | None, progress=None) -> int:
    recording = None
    if out_dir is not None and opts.record:
        meta = {"command": "sim", "seed": opts.seed, "script": opts.script,
                "camera": opts.camera, "law": opts.law.value, "teleop": opts.teleop,
                "config": config.source}
        # lockstep: the writer holds the batches until the closed loop is done (its work
        # would slow the loop), and writes them while the open-loop run goes on
        recording = RunRecording(out_dir, [g.name for g in config.instruments],
                                 format_config(config), meta, FPS, hold=not opts.realtime)
    reference: list[float] = []  # the reference work's time before and after a lockstep run
    try:
        if opts.teleop == "udp":
            if not opts.realtime:
                raise SimInputError("--teleop udp needs --realtime: a master device streams "
                                    "in wall-clock time")
            source = udp_teleop(start_homes(config), opts.udp_port)
            print(f"sim: teleop on udp://{source.address[0]}:{source.address[1]}", flush=True)
            try:
                closed = run_once(config, opts, feedback=True, progress=progress,
                                  teleop=source, recording=recording)
            finally:
                source.close()
            replay = ScriptedTeleop(closed["scripts"], config.can.period_s)
            baseline = dataclasses.replace(opts, realtime=False, duration_s=closed["sim_s"])
            open_loop = run_once(config, baseline, feedback=False, teleop=replay) \
                if opts.baseline else None
        else:
            reference.append(reference_us())
            closed = run_once(config, opts, feedback=True, progress=progress,
                              recording=recording)
            reference.append(reference_us())
            if recording is not None:
                recording.release()
            open_loop = run_once(config, opts, feedback=False) if opts.baseline else None
    finally:
        if recording is not None:
            recording.close()
    rep = report(config, closed, open_loop)
    if reference and not opts.realtime:
        # how fast this machine was, around the timed run: its real-time factor read beside
        # the reference work (`reference.reference_us`, as the benchmarks print it)
        rep["reference_us"] = {"before": reference[0], "after": reference[1]}
    rep["recorded"] = recording is not None
    if out_dir is not None:
        write_outputs(out_dir, rep, closed)
    print_summary(rep)
    if out_dir is not None:
        recorded = ("telemetry.mcap (Foxglove, PlotJuggler), can.log (candump), "
                    + ("annotated.mp4, " if recording.video_frames else "")) \
            if recording is not None else ""
        print(f"\nin {out_dir}: report.html, report.json, {recorded}telemetry.csv, "
              "estimates.csv, plots *.png")
    return 3 if rep["faults"] else 0
