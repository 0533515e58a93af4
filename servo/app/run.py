"""``endoservo run``: the controller in real time against drives on the configured bus.

The path real hardware takes: the CAN bus of the config (python-can-remote to
``endoservo drives-sim`` on 127.0.0.1, SocketCAN ``vcan0``/``can0``), the drive group
started and enabled, the loop paced by the wall clock on absolute deadlines, the
controllers of ``endoservo sim``. The camera (``--camera``): off by default, the law then
runs on the encoders alone (feed-forward through the tip IK; the supervisor does not wait
for estimates); or a source (``stream://`` from ``drives-sim --camera-port``, a device, a
file), whose frames a thread of their own turns into estimates (`CameraFeed`). Teleop: a
script (``--script``, as in ``sim``), or UDP datagrams on 127.0.0.1 (``--teleop udp``).
SIGINT stops it cleanly: quick stop, disable, report. Exit code 3 when a fault occurred, 2
when the drives cannot be brought up.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import threading
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from drivers.camera import open_camera
from drivers.can.bus import CanLog, connect_network, disconnect_network, open_bus
from drivers.can.drive import DriveGroup
from drivers.teleop.base import WORKSPACE_HALF_MM, workspace_around
from drivers.teleop.scripted import ScriptedTeleop, make_scripts
from drivers.teleop.udp import UdpTeleop
from servo.clock import RealClock
from servo.config import Config, format_config
from servo.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, InputError
from servo.loop import FixedRateLoop
from servo.realtime import freeze_heap, realtime_priority, short_switch_interval
from servo.record.recording import RunRecording
from servo.record.telemetry import JOINTS
from servo.ros2.link import Ros2Link, Ros2Teleop
from servo.ros2.peer import exits_of
from servo.station import Station
from servo.supervisor import ServoState

from .camera_worker import CameraWorker, WorkerDropped, WorkerFailure, WorkerFrame

SILENT_S = 1.0  # a camera that has given no frame this long is said to be silent
FAULT_STOP_S = 0.1  # cycles after the first fault, the quick stop on the bus, before the end
# a cycle's parts, as the report times them: the last SYNC's feedback collected and
# supervised, the camera's results taken and the prediction given, the teleop polled, the
# station's step, the setpoints and the SYNC sent
PHASES = ("feedback", "camera", "teleop", "station", "send")
TIP_EVERY = 10  # cycles between the samples of the model's tip against the target


class CameraFeed:
    """The camera side of ``run``, over `CameraWorker` (a process of its own): the loop
    writes its encoder prediction every cycle, and takes whatever estimates have come,
    never waiting; recorded into the telemetry when there is one."""

    def __init__(self, config: Config, spec: str, names: list[str], recorder=None,
                 latency_s: float = 0.0) -> None:
        self.spec, self.names, self.recorder = spec, names, recorder
        self.worker = CameraWorker(config, spec, recorder is not None, latency_s)
        self.origin: float | None = None  # monotonic time of the loop's t = 0
        self.frames = self.estimates = self.valid = 0
        self.dropped = 0  # frames whose capture stamps or size the loop could not use
        self.silences = 0  # times the camera fell silent for SILENT_S
        self._last_frame_t, self._silent = 0.0, False
        self.latency_s: list[float] = []
        self.error: str | None = None

    def exchange(self, station: Station, fb, t: float, now_s) -> None:
        """One cycle's share: the loop's clock tied to the worker's at the first (``now_s``:
        the loop's clock), the encoders' prediction and the targets written, the frames
        done since the last cycle given to the station. A camera silent for `SILENT_S`
        is said once per silence (the instruments hold on their stale estimates)."""
        if self.origin is None:
            self.set_origin(now_s() - t)
        self.remember(t, station.predicted(station.motors(fb)), station.last_targets)
        frames = self.drain()
        for estimates, pixels, sigmas in frames:
            station.on_frame(estimates, pixels, sigmas)
        if frames:
            if self._silent:
                logging.getLogger("endoservo.run").warning("camera: frames again at %.2f s",
                                                           t)
            self._last_frame_t, self._silent = t, False
        elif not self._silent and t - self._last_frame_t > SILENT_S:
            self._silent = True
            self.silences += 1
            logging.getLogger("endoservo.run").warning(
                "camera: no frame estimated for %.1f s (at %.2f s): the instruments hold",
                t - self._last_frame_t, t)

    def set_origin(self, monotonic_s: float) -> None:
        self.origin = monotonic_s
        self.worker.set_origin(monotonic_s)

    def remember(self, t: float, predicted: list[np.ndarray], targets: list) -> None:
        """The loop's encoder prediction of the true joints at its time ``t``, and the teleop
        targets (drawn on the annotated view)."""
        self.worker.remember(t, predicted, targets)

    def drain(self) -> list[tuple]:
        """(estimates, pixels, sigmas) of every frame done since the last call."""
        out = []
        for item in self.worker.poll():
            if isinstance(item, WorkerFailure):
                if self.error is None:
                    self.error = item.text
                    logging.getLogger("endoservo.run").error("camera: %s; the loop holds "
                                                             "without it", item.text)
                continue
            if isinstance(item, WorkerDropped):
                self.dropped += 1
                if self.dropped == 1:
                    logging.getLogger("endoservo.run").warning(
                        "camera: frame %d dropped: %s (the next are counted)", item.frame,
                        item.why)
                continue
            self.frames += 1
            self.latency_s.append(item.done_s - item.capture_s)
            self.estimates += len(item.estimates)
            self.valid += sum(bool(e.valid) for e in item.estimates)
            out.append((item.estimates, item.pixels, item.sigmas))
            if self.recorder is not None:
                self._record(item)
        return out

    def _record(self, f: WorkerFrame) -> None:
        assert self.recorder is not None
        if f.raw_jpeg is not None:
            self.recorder.image_jpeg(f.capture_s, f.raw_jpeg)
        for i, e in enumerate(f.estimates):
            self.recorder.estimate(f.done_s, i, e, f.prior[i], f.pixels[i], f.sigmas[i],
                                   f.frame)
        if f.view_jpeg is not None:
            self.recorder.image_jpeg(f.done_s, f.view_jpeg, annotated=True)

    def close(self) -> None:
        self.worker.close()

    def report(self) -> dict:
        lat = np.array(self.latency_s) * 1e3
        return {"source": self.spec, "frames": self.frames,
                "frames_dropped": self.dropped, "silences": self.silences,
                "estimates_valid_fraction": self.valid / self.estimates if self.estimates
                else None,
                "latency_ms": {"median": float(np.median(lat)) if lat.size else None,
                               "p99": float(np.percentile(lat, 99)) if lat.size else None},
                "error": self.error}


def main(config: Config, duration_s: float, out_dir: Path | None, teleop_kind: str = "script",
         udp_port: int = 0, script: str = "eight", camera_spec: str = "off",
         camera_latency_s: float = 0.0, ros2: bool = False,
         live_port: int | None = None) -> int:
    if teleop_kind == "script":  # a broken script is refused before any drive is enabled
        make_scripts(script, {g.name: np.zeros(3) for g in config.instruments})
    stop = threading.Event()
    handler = _interrupt_handler(stop)
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    clock = RealClock()
    period = config.period_s
    names = [g.name for g in config.instruments]
    # the camera is tried before anything is enabled: a wrong spec is bad input, not a fault;
    # its worker process then opens it again and starts while the drives come up
    if camera_spec != "off":
        open_camera(camera_spec).close()
    realtime = contextlib.ExitStack()
    # before any thread is made: they inherit it
    scheduling = realtime.enter_context(realtime_priority(config.servo.realtime_priority,
                                                          "run"))
    realtime.enter_context(short_switch_interval())  # the CAN and telemetry threads
    network = connect_network(open_bus(config.bus))
    group = DriveGroup(network, list(config.drives), config.can, clock=clock.now)
    teleop = recording = can_log = feed = link = None
    try:
        if ros2 or teleop_kind == "ros2":  # before the drives come up: its start takes 1 s
            link = _ros2_link(config, names, out_dir)
        if config.can.log_path is not None:
            # a listening bus of its own: on the remote bus it doubles this process's receive
            # work, so it is on only when the config asks (drives-sim --log is the other way)
            can_log = CanLog(config.bus, config.can.log_path)
        if camera_spec != "off":
            feed = CameraFeed(config, camera_spec, names, None, camera_latency_s)
        station = Station(config, feedback=feed is not None)
        with group:
            fb = group.start()
            station.start(fb)
            homes = {n: m.tip(q) for n, m, q in zip(names, station.models, station.motors(fb),
                                                    strict=True)}
            teleop = _teleop(teleop_kind, homes, udp_port, script, period, duration_s, link)
            print(f"run: {len(group.drives)} drives enabled on {config.bus.interface} "
                  f"{config.bus.channel}; {config.servo.rate_hz:g} Hz; SIGINT stops",
                  flush=True)
            if out_dir is not None:
                # written by a process of its own: its encoding never holds the interpreter
                # against the loop. Made now (10 ms) so that its clock starts with the loop's:
                # a cycle's stamp in the file is the wall time it ran at
                recording = RunRecording(out_dir, names, format_config(config),
                                         {"command": "run", "config": config.source,
                                          "teleop": teleop_kind, "script": script,
                                          "camera": camera_spec}, fps=0.0,
                                         live_port=live_port,
                                         exits=exits_of(config.instruments))
            if link is not None and recording is not None:  # (`main` saw to the second)
                link.attach(recording)  # stamped on the recording's clock
            station.recorder = recording.mcap if recording is not None else None
            if feed is not None:
                feed.recorder = station.recorder
            step = _Step(station, group, fb, teleop, feed, clock, stop)
            cycles = int(round(duration_s / period))
            freeze_heap()  # everything built so far lives for the whole run
            loop = FixedRateLoop(period, clock, capacity=cycles + 1)
            stats = loop.run(step, cycles)
            step.finish()
        report = _report(config, station, group, stats, feed, teleop, step)
        report["interrupted"] = stop.is_set()
        if link is not None:
            report["ros2"] = _ros2_report(config, link, recording)
        report["loop"]["scheduling"] = scheduling
        # the monotonic time of t = 0: a camera's capture stamps in the run's time
        report["loop"]["origin_monotonic_s"] = loop.start
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "report.json").write_text(json.dumps(report, indent=2))
        _print_summary(report)
        if report["faults"]:
            return EXIT_FAULT
        return EXIT_INTERRUPTED if report["interrupted"] else EXIT_OK
    finally:
        realtime.close()
        for closer in (feed, teleop, recording, link, can_log):  # each one's own, if made
            if closer is not None and hasattr(closer, "close"):
                closer.close()
        disconnect_network(network)
        for sig, before in previous.items():
            signal.signal(sig, before)


def _ros2_link(config: Config, names: list[str], out_dir: Path | None) -> Ros2Link:
    if out_dir is None:
        raise InputError("--ros2 publishes the recording's telemetry: give --out")
    link = Ros2Link(names, JOINTS, config.ros2, exits=exits_of(config.instruments))
    print(f"run: a ROS 2 peer on DDS domain {config.ros2.domain_id} "
          f"({'any interface' if config.ros2.allow_network else 'loopback only'})", flush=True)
    return link


def _ros2_report(config: Config, link: Ros2Link, recording: RunRecording | None) -> dict:
    if recording is not None:
        recording.close()  # its last batches are the peer's too
    return {"domain_id": config.ros2.domain_id, **dict(link.counters), "error": link.check()}


class _Step:
    """One cycle of ``run``: the feedback of the last cycle's SYNC collected (it came during
    the sleep) and supervised, the camera's frames in, the teleop polled, the station's step,
    the setpoints and the next SYNC sent, not waited on. It ends the loop on SIGINT, and
    `FAULT_STOP_S` after the first fault (the drives get the quick stop meanwhile; the
    group's close confirms it, or finds the drives gone); `finish` collects the last SYNC's
    feedback after the loop."""

    def __init__(self, station: Station, group: DriveGroup, fb, teleop, feed, clock,
                 stop: threading.Event) -> None:
        self.station, self.group, self.fb = station, group, fb
        self.teleop, self.feed, self.clock, self.stop = teleop, feed, clock, stop
        # each instrument's motors and target, every `TIP_EVERY` cycles while commanded
        self.tip_pairs = tuple(array("d") for _ in station.names)
        self.round_trip_s = array("d")  # SYNC to the last TPDO, each cycle (NaN: missed)
        # each cycle's time in its parts, `PHASES`
        self.phases_s = tuple(array("d") for _ in PHASES)
        self.faulted_at: float | None = None  # the first fault, on the loop's clock
        self._sent_t = 0.0  # the run's time of the cycle whose SYNC is pending
        self._log = logging.getLogger("endoservo.run")

    def __call__(self, k: int, t: float) -> bool:
        station, clock = self.station, time.perf_counter
        t0 = clock()
        if self.group.pending:
            self._collect()
        t1 = clock()
        if self.feed is not None:
            self.feed.exchange(station, self.fb, t, self.clock.now)
        t2 = clock()
        samples = self.teleop.poll(t)
        t3 = clock()
        cycle = station.step(t, samples, self.fb)
        if k % TIP_EVERY == 0:  # the report's model tip against the target, from these
            for i, (n, motor, target) in enumerate(zip(station.names, cycle.motor,
                                                       cycle.targets, strict=True)):
                if n in samples:
                    self.tip_pairs[i].extend(motor)
                    self.tip_pairs[i].extend(target)
        t4 = clock()
        self.group.send(cycle.setpoints)
        self._sent_t = t
        t5 = clock()
        phases = self.phases_s
        phases[0].append(t1 - t0)
        phases[1].append(t2 - t1)
        phases[2].append(t3 - t2)
        phases[3].append(t4 - t3)
        phases[4].append(t5 - t4)
        if station.faults:
            now = self.clock.now()
            if self.faulted_at is None:
                self.faulted_at = now
            if now - self.faulted_at >= FAULT_STOP_S:
                return False
        return not self.stop.is_set()

    def finish(self) -> None:
        """The last cycle's feedback, supervised like every other."""
        if self.group.pending:
            self._collect()

    def _collect(self) -> None:
        self.fb = self.group.collect()
        self.round_trip_s.append(self.group.round_trip_s)
        self.station.on_feedback(self._sent_t, self.fb)  # (the group has logged each)


def _interrupt_handler(stop: threading.Event):
    """SIGINT or SIGTERM: the first ends the loop (the drives are stopped as at its end; the
    run exits 130 with its report), a second interrupts whatever the program does."""
    def interrupted(*_) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
    return interrupted


def _teleop(kind: str, homes: dict, udp_port: int, script: str, period: float,
            duration_s: float, link: Ros2Link | None = None):
    """The master's commands: a UDP stream on the loopback, the ROS 2 topics, or a
    script."""
    if kind == "ros2":
        assert link is not None
        print("run: teleop on /NAME/tip_command, /NAME/tip_velocity, /NAME/enable",
              flush=True)
        return Ros2Teleop(link, workspace_around(homes))
    if kind == "udp":
        teleop = UdpTeleop.around(homes, WORKSPACE_HALF_MM, "127.0.0.1", udp_port)
        print(f"run: teleop on udp://{teleop.address[0]}:{teleop.address[1]}", flush=True)
        return teleop
    return ScriptedTeleop(make_scripts(script, homes), period, until_s=duration_s,
                          workspace=workspace_around(homes))


def _report(config: Config, station: Station, group: DriveGroup, stats, feed, teleop,
            step: _Step) -> dict[str, Any]:
    """``report.json`` of a run."""
    tip_error = [float(np.linalg.norm(m.tip(pair[:3]) - pair[3:]))
                 for m, pairs in zip(station.models, step.tip_pairs, strict=True)
                 for pair in np.frombuffer(pairs, dtype=float).reshape(-1, 6)]
    return {
        "bus": f"{config.bus.interface}:{config.bus.channel}",
        "camera_feedback": feed is not None,
        "camera": feed.report() if feed is not None else None,
        "loop": {"rate_hz": stats.rate_hz, "cycles": stats.cycles,
                 "overruns": stats.overruns, "cycle_compute_us": stats.compute_us,
                 "jitter_us": stats.jitter_us,
                 # SYNC sent to the last TPDO in: it runs while the loop sleeps, outside the
                 # cycle's compute
                 "feedback_round_trip_us": _summary(step.round_trip_s),
                 # the cycle's compute in its parts (`PHASES`)
                 "phases_us": {name: _summary(values) for name, values in
                               zip(PHASES, step.phases_s, strict=True)}},
        # sampled every TIP_EVERY cycles, after the run
        "model_tip_vs_target_mm": {
            "median": float(np.median(tip_error)) if tip_error else None},
        "missed_feedback": group.missed_feedback,
        "teleop": dict(getattr(teleop, "counters", {})),
        "states": {n: state.value for n, state in station.states.items()},
        # why each one that holds holds (the supervisor's last word)
        "hold_reasons": {n: c.supervisor.reason.value for n, c in
                         zip(station.names, station.controllers, strict=True)
                         if c.supervisor.state is ServoState.HOLD},
        "estimates_rejected_for_their_stamps": {
            n: c.rejected_stamps for n, c in zip(station.names, station.controllers,
                                                 strict=True)},
        # cycles ruckig could not plan, braked instead
        "smoothing_failures": {n: c.smoothing_failures for n, c in
                               zip(station.names, station.controllers, strict=True)},
        "faults": [str(f) for f in station.faults]}


def _print_summary(report: dict[str, Any]) -> None:
    lp = report["loop"]
    print(f"run: {lp['cycles']} cycles at {lp['rate_hz']:g} Hz, {lp['overruns']} overruns,"
          f" jitter median {lp['jitter_us']['median']:.0f} us (p99 "
          f"{lp['jitter_us']['p99']:.0f}); compute median "
          f"{lp['cycle_compute_us']['median']:.0f} us; feedback round trip median "
          f"{_us(lp['feedback_round_trip_us']['median'])}; faults: {len(report['faults'])}")


def _summary(values_s: array) -> dict[str, float | None]:
    """Median, p99 and max in microseconds of the finite values (None where there are
    none: a missed TPDO's round trip is NaN)."""
    v = np.frombuffer(values_s, dtype=float) * 1e6
    v = v[np.isfinite(v)]
    if not v.size:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def _us(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f} us"
