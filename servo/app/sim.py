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
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from drivers.can.load import bus_load_percent
from drivers.sim.camera import FPS
from drivers.sim.rig import InProcessRig
from drivers.teleop.base import WORKSPACE_HALF_MM, TeleopSource, workspace_around
from drivers.teleop.scripted import CsvScript, ScriptedTeleop, make_scripts
from drivers.teleop.udp import UdpTeleop
from estimator import InstrumentModel
from servo.clock import RealClock, SimulatedClock
from servo.config import Config, format_config
from servo.errors import EXIT_FAULT, EXIT_OK, InputError
from servo.law import LawKind
from servo.loop import MAX_DURATION_S, FixedRateLoop
from servo.record.recording import RunRecording
from servo.record.telemetry import JOINTS
from servo.report.page import draw_logs
from servo.ros2.link import Ros2Link, Ros2Teleop
from servo.ros2.peer import exits_of
from servo.station import Station
from servo.supervisor import ServoState

from .images import true_shapes
from .reference import reference_us
from .sim_camera import CameraProcess, Capture, LocalCamera
from .sim_report import print_summary, report, write_logs, write_outputs
from .sim_run import EstimateRow, SimLog, SimRun


@dataclass(frozen=True)
class SimOptions:
    duration_s: float | None = None  # None: the script's length
    realtime: bool = False
    law: LawKind | None = None  # None: the config's ([servo] law)
    camera: str = "render"
    baseline: bool = True
    seed: int = 0
    script: str = "eight"  # a built-in (eight, circle, steps) or a CSV file
    teleop: str = "script"  # or "udp": a master device on 127.0.0.1 (needs realtime)
    udp_port: int = 0  # 0: any free port
    bus: str = "direct"  # the drives' bus: "direct" (synchronous) or python-can's "virtual"
    record: bool = True  # with an output folder: telemetry.mcap, can.log, annotated.mp4
    can_log: str = "can.log"  # its extension picks python-can's writer (CAN_LOG_FORMATS)
    ros2: bool = False  # a ROS 2 peer over DDS (needs realtime)
    live: int | None = None  # a Foxglove WebSocket server on this port (needs realtime)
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


def start_homes(config: Config) -> dict[str, np.ndarray]:
    """Each instrument's start tip (camera frame, mm): what a script's offsets are from."""
    models = {g.name: InstrumentModel(g) for g in config.instruments}
    return {n: m.tip(start_pose(m)) for n, m in models.items()}


def udp_teleop(homes: dict[str, np.ndarray], port: int = 0) -> UdpTeleop:
    """A master device on 127.0.0.1, its targets clamped around each home tip."""
    return UdpTeleop.around(homes, WORKSPACE_HALF_MM, "127.0.0.1", port)


def recorded_scripts(closed: SimRun) -> dict[str, CsvScript]:
    """The targets a run received, as scripts: a UDP run's report and its open-loop replay.
    An instrument never commanded has none: it held, and its open-loop run holds too."""
    t = closed.log.t
    out = {}
    for i, n in enumerate(closed.names):
        target = closed.log.target[:, i]
        heard = np.all(np.isfinite(target), axis=1)
        if heard.any():
            out[n] = CsvScript(t[heard], target[heard])
    return out


class _Frames:
    """The simulated camera's frames in a run: each captured on the camera's schedule with
    the joints the encoders predict, its estimates given to the station once its latency
    (1-2 frame periods, drawn from ``rng``) is over, kept beside the truth and recorded."""

    def __init__(self, camera, station: Station, rig: InProcessRig, rng: np.random.Generator,
                 recording: RunRecording | None, telemetry=None) -> None:
        self.camera, self.station, self.rig = camera, station, rig
        self.rng, self.recording, self.telemetry = rng, recording, telemetry
        self.rows: list[EstimateRow] = []
        self.latency_s: list[float] = []
        self.models: dict = {}  # per instrument, the last `LearntModel` its tracker gave
        self._queue: list[tuple[float, float, list]] = []  # (release, capture time, encoders)
        self._next_s = 0.0
        self._number = 0

    def capture_due(self, t: float, fb) -> None:
        if t + 1e-9 < self._next_s:
            return
        self._next_s += 1.0 / FPS
        motor_q = self.station.predicted(self.station.motors(fb))
        true_q = [self.rig.bank.true_q(n) for n in self.station.names]
        latency = self.rng.uniform(1.0, 2.0) / FPS
        self.camera.capture(Capture.of(self._number, t, true_q, motor_q,
                                       self.station.last_targets))
        self._queue.append((t + latency, t, motor_q))
        self._number += 1

    def deliver_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now + 1e-9:
            _, capture, motor_q = self._queue.pop(0)
            self._deliver(capture, motor_q, now)

    def _deliver(self, capture: float, motor_q: list, now: float) -> None:
        frame = self.camera.result()
        recording, telemetry = self.recording, self.telemetry
        self.latency_s.append(frame.latency_s)
        if telemetry is not None and frame.image_jpeg is not None:
            telemetry.image_jpeg(capture, frame.image_jpeg)
        self.station.on_frame(frame.estimates, frame.pixels, frame.sigmas)
        for i, e in enumerate(frame.estimates):
            self.rows.append(EstimateRow(capture, i, e.valid, e.p_cam_tip.copy(),
                                         frame.true_tips[i], e.cov_tip.copy()))
            if e.model is not None:
                self.models[i] = e.model
            if telemetry is not None:
                telemetry.estimate(now, i, e, motor_q[i], frame.pixels[i], frame.sigmas[i])
        if recording is not None and frame.view_jpeg is not None:
            recording.annotated_jpeg(now, frame.view_jpeg)


def run_once(config: Config, opts: SimOptions, feedback: bool, progress=None,
             events=None, teleop: TeleopSource | None = None,
             recording: RunRecording | None = None) -> SimRun:
    """One run. ``events(k, t, rig, controllers)``, when given, is called at the start of
    every cycle: scripted incidents (a drive fault, an occlusion) for tests and studies.
    ``teleop``: a source other than ``opts.script`` (a UDP stream, a recorded run). An
    instrument not heard from yet holds; its target is logged as NaN. ``recording``: the
    run's telemetry, CAN log and annotated video, written as it goes (and, shared with it,
    the ROS 2 peer's: `Ros2Link.attach`)."""
    period = config.period_s
    telemetry = recording.mcap if recording is not None else None
    station = Station(config, feedback, law=opts.law, recorder=telemetry)
    names = station.names
    q0 = {n: start_pose(m) for n, m in zip(names, station.models, strict=True)}
    rng = np.random.default_rng(opts.seed)  # the frames' latencies
    shapes = true_shapes(config, opts.seed)  # the camera's too
    if teleop is None:
        homes = start_homes(config)
        scripts = make_scripts(opts.script, homes)
        length = max(s.duration_s for s in scripts.values())
        if opts.duration_s is None and not length <= MAX_DURATION_S:
            raise SimInputError(f"the script lasts {length:g} s, past the longest run "
                                f"({MAX_DURATION_S:g} s): give --duration-s")
        teleop = ScriptedTeleop(scripts, period, until_s=opts.duration_s,
                                workspace=workspace_around(homes))
    duration = opts.duration_s or getattr(teleop, "duration_s", UDP_DEFAULT_S)
    # started first: the workers' start-up overlaps the drives'
    sim_camera = (CameraProcess if opts.camera_process else LocalCamera)(
        config, opts.seed, recording is not None, opts.camera) \
        if feedback \
        else contextlib.nullcontext()
    cycles = int(round(duration / period))
    frames_rx = _Counter()
    log = SimLog.zeros(cycles, len(names))
    state_codes = {s: i for i, s in enumerate(ServoState)}
    # direct: the simulated drives answer each SYNC inside the send, no bus threads
    with sim_camera, InProcessRig(list(config.drives), config.can, config.sim, initial_q=q0,
                                  direct=opts.bus == "direct") as rig:
        rig.listen(frames_rx)
        if recording is not None:
            rig.record(recording.can)
        fb = rig.group.start()
        station.start(fb)
        controllers = station.controllers
        if not isinstance(sim_camera, contextlib.nullcontext):
            sim_camera.wait_ready()  # its start-up, like the drives', is not the sim's time
        if recording is not None:  # nor the writer's
            recording.wait_ready()
        frames = _Frames(sim_camera, station, rig, rng, recording, telemetry)
        wall0 = time.perf_counter()

        def step(k: int, t: float) -> bool:
            nonlocal fb
            if events is not None:
                events(k, t, rig, controllers)
            if feedback:
                frames.capture_due(t, fb)
            if recording is not None:
                recording.time_s = t
            frames.deliver_due(t)
            true_q = [rig.bank.true_q(n) for n in names]
            # the true tips (simulation only) at a quarter of the rate, into the recording:
            # for plots, and the recording stays within its share of the cycle
            true_tips = None
            if telemetry is not None and k % 4 == 0:
                true_tips = [shape.tip(q) for shape, q in zip(shapes, true_q, strict=True)]
                log.true[k] = true_tips
            cycle = station.step(t, teleop.poll(t), fb, true_tips)
            # a cycle's rows at once: one array write each, not one per instrument
            log.target[k] = cycle.targets
            log.setpoint[k] = cycle.demand
            log.motor[k] = cycle.motor
            log.state[k] = [state_codes[c.supervisor.state] for c in controllers]
            log.true_q[k] = true_q
            log.prior[k] = station.predicted(cycle.motor)
            fb = rig.group.cycle(cycle.setpoints)
            station.on_feedback(t, fb)
            log.t[k] = t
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
            log.true[k] = [shape.tip(q) for shape, q in zip(shapes, log.true_q[k], strict=True)]
        if progress:
            progress(cycles, cycles)
        frames_tx = stats.cycles * (len(config.drives) + 1)
        load = bus_load_percent(rig.group, config.servo.rate_hz,
                                config.can.heartbeat_period_ms, config.bus.bitrate)
        errors = rig.group.watcher.error_frames
    out = SimRun(log=log, estimates=frames.rows, estimator_latency_s=frames.latency_s,
                 models=frames.models,
                 stats=stats,
                 wall_s=wall, sim_s=stats.cycles * period, faults=list(station.faults),
                 names=names, controllers=controllers, realtime=opts.realtime,
                 teleop=dict(getattr(teleop, "counters", {})),
                 camera=opts.camera if feedback else "off", script=opts.script,
                 can={"frames_tx": frames_tx, "frames_rx": frames_rx.frames,
                      "bus_load_percent": load, "errors": errors})
    out.scripts = getattr(teleop, "scripts", None) or recorded_scripts(out)
    return out


def _check_options(opts: SimOptions, out_dir: Path | None) -> None:
    """What the options ask for together, refused before anything starts."""
    for needs, what in ((opts.teleop == "udp", "--teleop udp"), (opts.ros2, "--ros2"),
                        (opts.live is not None, "--live")):
        if needs and not opts.realtime:
            raise SimInputError(f"{what} needs --realtime: a master device, ROS 2 peers and "
                                "a live view work in wall-clock time")
    for needs, what in ((opts.live is not None, "--live serves"),
                        (opts.ros2, "--ros2 publishes")):
        if needs and (out_dir is None or not opts.record):
            raise SimInputError(f"{what} the recording's telemetry: not with --no-record")


def main(config: Config, opts: SimOptions, out_dir: Path | None, progress=None) -> int:
    _check_options(opts, out_dir)
    recording = None
    if out_dir is not None and opts.record:
        law = opts.law or config.servo.law.kind
        meta = {"command": "sim", "seed": opts.seed, "script": opts.script,
                "camera": opts.camera, "law": law.value, "teleop": opts.teleop,
                "config": config.source}
        # lockstep: the writer holds the batches until the closed loop is done (its work
        # would slow the loop), and writes them while the open-loop run goes on
        recording = RunRecording(out_dir, [g.name for g in config.instruments],
                                 format_config(config), meta, FPS, hold=not opts.realtime,
                                 can_log=opts.can_log, live_port=opts.live,
                                 exits=exits_of(config.instruments))
    reference: list[float] = []  # the reference work's time before and after a lockstep run
    images = None
    link = None
    try:
        if opts.ros2:
            assert recording is not None  # (`_check_options`)
            link = Ros2Link([g.name for g in config.instruments], JOINTS, config.ros2,
                            sim=True, exits=exits_of(config.instruments))
            link.attach(recording)  # stamped on the recording's clock
            print(f"sim: a ROS 2 peer on DDS domain {config.ros2.domain_id} "
                  f"({'any interface' if config.ros2.allow_network else 'loopback only'})",
                  flush=True)
        if opts.teleop in ("udp", "ros2"):
            if opts.teleop == "udp":
                udp = udp_teleop(start_homes(config), opts.udp_port)
                print(f"sim: teleop on udp://{udp.address[0]}:{udp.address[1]}", flush=True)
                source: UdpTeleop | Ros2Teleop = udp
            else:
                assert link is not None
                source = Ros2Teleop(link, workspace_around(start_homes(config)))
                print("sim: teleop on /NAME/tip_command, /NAME/tip_velocity, /NAME/enable",
                      flush=True)
            try:
                closed = run_once(config, opts, feedback=True, progress=progress,
                                  teleop=source, recording=recording)
            finally:
                source.close()
            replay = ScriptedTeleop(closed.scripts, config.period_s)
            baseline = dataclasses.replace(opts, realtime=False, duration_s=closed.sim_s)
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
        if out_dir is not None and recording is not None:
            # the plots need the closed loop only: drawn here while the recording's writer,
            # in its own process, finishes what it held (the longer of the two)
            write_logs(out_dir, closed)
            images = draw_logs(out_dir)
    finally:
        if recording is not None:
            recording.close()  # (first: its last batches are the peer's too)
        if link is not None:
            link.close()
    rep = report(config, closed, open_loop)
    if link is not None:
        rep["ros2"] = {"domain_id": config.ros2.domain_id, **dict(link.counters),
                       "error": link.error}
    if reference and not opts.realtime:
        # how fast this machine was, around the timed run: its real-time factor read beside
        # the reference work (`reference.reference_us`, as the benchmarks print it)
        rep["reference_us"] = {"before": reference[0], "after": reference[1]}
    rep["recorded"] = recording is not None
    if out_dir is not None:
        write_outputs(out_dir, rep, closed, images)
    print_summary(rep)
    if out_dir is not None:
        recorded = (f"telemetry.mcap (Foxglove, PlotJuggler), {opts.can_log} (CAN), "
                    + ("annotated.mp4, " if recording.video_frames else "")) \
            if recording is not None else ""
        print(f"\nin {out_dir}: report.html, report.json, {recorded}telemetry.csv, "
              "estimates.csv, plots *.png")
    return EXIT_FAULT if rep["faults"] else EXIT_OK
