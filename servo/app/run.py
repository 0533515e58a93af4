"""``endoservo run``: the controller in real time against drives on the configured bus.

The path real hardware takes: the CAN bus of the config (python-can-remote to
``endoservo drives-sim`` on 127.0.0.1, SocketCAN ``vcan0``/``can0``), the drive group
started and enabled, the loop paced by the wall clock on absolute deadlines, the
controllers of ``endoservo sim``. No camera is attached on this path yet, so the law runs
with the camera feedback off (feed-forward through the tip IK; the supervisor then does not
wait for estimates). Teleop: a script (``--script``, as in ``sim``), or UDP datagrams on 127.0.0.1
(``--teleop udp``). SIGINT stops it cleanly: quick stop, disable, report. Exit code 3 when
a fault occurred, 2 when the drives cannot be brought up.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import threading
from pathlib import Path

import numpy as np

from drivers.can.bus import CanLog, connect_network, open_bus
from drivers.can.drive import DriveGroup
from drivers.teleop.scripted import ScriptedTeleop, make_scripts
from drivers.teleop.udp import UdpTeleop
from estimator import InstrumentModel, make_camera
from servo.clock import RealClock
from servo.controller import InstrumentController
from servo.loop import FixedRateLoop

from .config import Config, format_config
from .telemetry import Recorder

EXIT_OK, EXIT_FAULT = 0, 3


def main(config: Config, duration_s: float, out_dir: Path | None, teleop_kind: str = "script",
         udp_port: int = 0, script: str = "eight") -> int:
    if teleop_kind == "script":  # a broken script is refused before any drive is enabled
        make_scripts(script, {g.name: np.zeros(3) for g in config.instruments})
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    clock = RealClock()
    period = config.can.period_s
    names = [g.name for g in config.instruments]
    models = [InstrumentModel(g) for g in config.instruments]
    camera = make_camera(config.camera)
    index = {(d.instrument, d.joint.index): k for k, d in enumerate(config.drives)}
    order = [[index[(n, j)] for j in range(3)] for n in names]
    network = connect_network(open_bus(config.bus))
    group = DriveGroup(network, list(config.drives), config.can, clock=clock.now)
    teleop = recorder = can_log = None
    try:
        if out_dir is not None:
            recorder = Recorder(out_dir / "telemetry.mcap", names, format_config(config),
                                {"command": "run", "config": config.source,
                                 "teleop": teleop_kind, "script": script})
            can_log = CanLog(config.bus, config.can.log_path or out_dir / "can.log")
        with group:
            fb = group.start()
            law = dataclasses.replace(config.servo.law, feedback=False)
            controllers = []
            for g, m, o in zip(config.instruments, models, order, strict=True):
                lim = dataclasses.replace(config.servo.motion, lower=g.limits.lower,
                                          upper=g.limits.upper)
                c = InstrumentController(m, camera, law, lim, config.servo.supervisor, period,
                                         fb.positions[o])
                c.hold_here(fb.positions[o])
                c.supervisor.enable(0.0)
                c.supervisor.drives_enabled(0.0)
                controllers.append(c)
            homes = {n: m.tip(fb.positions[o]) for n, m, o in zip(names, models, order,
                                                                    strict=True)}
            if teleop_kind == "udp":
                teleop = UdpTeleop.around(homes, 25.0, "127.0.0.1", udp_port)
                print(f"run: teleop on udp://{teleop.address[0]}:{teleop.address[1]}",
                      flush=True)
            else:
                teleop = ScriptedTeleop(make_scripts(script, homes), period)
            faults, tip_error = [], []
            print(f"run: {len(group.drives)} drives enabled on {config.bus.interface} "
                  f"{config.bus.channel}; {config.can.cycle_rate_hz:g} Hz; SIGINT stops",
                  flush=True)

            targets: list = [None] * len(names)

            def step(k: int, t: float) -> bool:
                nonlocal fb
                samples = teleop.poll(t)
                setpoints = np.array(fb.positions)
                for i, (c, n, m) in enumerate(zip(controllers, names, models, strict=True)):
                    s = samples.get(n)
                    motor = fb.positions[order[i]]
                    if s is None:  # nothing heard yet: the supervisor holds
                        setpoints[order[i]] = c.step(t, m.tip(motor), -1.0, False, motor)
                        continue
                    setpoints[order[i]] = c.step(t, s.tip_mm, s.time_s, s.enable, motor)
                    tip_error.append(float(np.linalg.norm(m.tip(motor) - s.tip_mm)))
                    targets[i] = s.tip_mm
                if recorder is not None:
                    recorder.cycle(t, np.array([setpoints[o] for o in order]),
                                   np.array([fb.positions[o] for o in order]), targets)
                    for i, c in enumerate(controllers):
                        sup = c.supervisor
                        recorder.state(t, i, sup.state.value,
                                       sup.transitions[-1][3] if sup.transitions else "")
                fb = group.cycle(setpoints)
                for f in fb.faults:
                    faults.append(str(f))
                    logging.getLogger("endoservo.run").error("run: FAULT %s", f)
                    if recorder is not None:
                        recorder.event(t, "error", "drives", str(f))
                    for c in controllers:
                        c.supervisor.trip(t, str(f))
                return not stop.is_set()

            cycles = int(round(duration_s / period))
            stats = FixedRateLoop(period, clock, capacity=cycles + 1).run(step, cycles)
        report = {
            "bus": f"{config.bus.interface}:{config.bus.channel}",
            "camera_feedback": False,
            "loop": {"rate_hz": stats.rate_hz, "cycles": stats.cycles,
                     "overruns": stats.overruns, "cycle_compute_us": stats.compute_us,
                     "jitter_us": stats.jitter_us},
            "model_tip_vs_target_mm": {
                "median": float(np.median(tip_error)) if tip_error else None},
            "missed_feedback": group.missed_feedback,
            "teleop": dict(getattr(teleop, "counters", {})),
            "states": {n: c.supervisor.state.value for n, c in zip(names, controllers,
                                                                    strict=True)},
            "faults": faults}
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "report.json").write_text(json.dumps(report, indent=2))
        lp = report["loop"]
        print(f"run: {lp['cycles']} cycles at {lp['rate_hz']:g} Hz, {lp['overruns']} overruns,"
              f" jitter median {lp['jitter_us']['median']:.0f} us (p99 "
              f"{lp['jitter_us']['p99']:.0f}); compute median "
              f"{lp['cycle_compute_us']['median']:.0f} us; faults: {len(faults)}")
        return EXIT_FAULT if faults else EXIT_OK
    finally:
        if teleop is not None and hasattr(teleop, "close"):
            teleop.close()
        if recorder is not None:
            recorder.close()
        if can_log is not None:
            can_log.close()
        network.disconnect()
        signal.signal(signal.SIGINT, previous)
