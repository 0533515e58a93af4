"""``endoservo drives-sim``: the simulated drives and plant in a process of their own.

They answer on the configured bus (remote on 127.0.0.1, or SocketCAN ``vcan0``) exactly as
in-process; SYNC from the controller is their clock, so they idle while it is silent. With
``--camera-port`` the simulated endoscope renders the plant's true shapes at 30 fps of wall
time and streams them (``stream://127.0.0.1:PORT``, see `drivers.camera.stream`) to the
controller's ``run --camera``, from a process of its own (`SimCamera`). With
``--start-server`` (remote bus) the python-can-remote server is started here as well, bound
to the loopback address of the channel. Stops cleanly on SIGINT / SIGTERM (exit 0); a bus
that fails under it ends the process with exit code 3 and the reason.
"""

from __future__ import annotations

import logging
import signal
import threading

from drivers.can.bus import CanLog, RemoteServer, connect_network, disconnect_network, open_bus
from drivers.can.errors import CanError
from drivers.sim.drives import DriveBank
from servo.config import Config
from servo.errors import EXIT_FAULT, EXIT_OK
from servo.realtime import freeze_heap, realtime_priority, short_switch_interval

from .plant_camera import SimCamera

log = logging.getLogger("endoservo.drives_sim")


def main(config: Config, start_server: bool, log_path=None, camera_port: int | None = None,
         truth_path=None) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # before any thread is made (they inherit it); the server's process starts at the
    # ordinary one
    with realtime_priority(config.servo.realtime_priority, "drives-sim"):
        return _serve(config, stop, start_server, log_path, camera_port, truth_path)


def _serve(config: Config, stop: threading.Event, start_server: bool, log_path,
           camera_port: int | None, truth_path) -> int:
    server = None
    if start_server:
        if config.bus.interface != "remote":
            raise CanError("--start-server needs can.interface = \"remote\"")
        server = RemoteServer(config.bus).start()
    can_log = network = camera = bank = None
    try:
        network = connect_network(open_bus(config.bus))
        # the instruments start where `sim` starts them: bent toward the optical axis, the
        # bands in view of the simulated endoscope
        from estimator import InstrumentModel

        from .sim import start_pose

        starts = {g.name: start_pose(InstrumentModel(g)) for g in config.instruments}
        bank = DriveBank(network, list(config.drives), config.can.eds_path, config.sim,
                         config.period_s, starts)
        bank.beat_on_the_wall_clock()  # as real drives: late SYNCs are the loop's fault
        can_log = CanLog(config.bus, log_path) if log_path else None
        nodes = ", ".join(str(d.node_id) for d in config.drives)
        if camera_port is not None:
            camera = SimCamera(config, bank, camera_port, truth=truth_path)
            host, port = camera.address
            cam = f"; camera on stream://{host}:{port}"
        else:
            cam = ""
        # the simulated drives answer each SYNC on the bus's receive thread: set up as
        # `run` sets up its loop
        freeze_heap()
        print(f"drives-sim: {len(bank.drives)} drives (nodes {nodes}) on "
              f"{config.bus.interface} {config.bus.channel}; SYNC is the clock{cam}; "
              "SIGINT/SIGTERM stops", flush=True)
        with short_switch_interval():
            while not stop.wait(0.1):
                if network.notifier.exception is not None:
                    log.error("drives-sim: CAN bus failed: %s", network.notifier.exception)
                    return EXIT_FAULT
                if camera is not None and not camera.alive:
                    log.error("drives-sim: the simulated camera's process ended")
                    return EXIT_FAULT
        print(f"drives-sim: stopped after {bank.sync_count} SYNCs", flush=True)
        return EXIT_OK
    finally:
        if bank is not None:
            bank.stop_beating()
        if camera is not None:
            camera.close()
        if can_log is not None:
            can_log.close()
        if network is not None:
            disconnect_network(network)
        if server is not None:
            server.stop()
