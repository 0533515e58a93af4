"""``endoservo drives-sim``: the simulated drives and plant in a process of their own.

They answer on the configured bus (remote on 127.0.0.1, or SocketCAN ``vcan0``) exactly as
in-process; SYNC from the controller is their clock, so they idle while it is silent. With
``--camera-port`` the simulated endoscope renders the plant's true shapes at 30 fps of wall
time and streams them (``stream://127.0.0.1:PORT``, see `drivers.camera.stream`) to the
controller's ``run --camera``. With
``--start-server`` (remote bus) the python-can-remote server is started here as well, bound
to the loopback address of the channel. Stops cleanly on SIGINT / SIGTERM (exit 0); a bus
that fails under it ends the process with exit code 3 and the reason.
"""

from __future__ import annotations

import logging
import signal
import threading
import time

from drivers.can.bus import CanLog, RemoteServer, connect_network, disconnect_network, open_bus
from drivers.can.errors import CanError
from drivers.sim.drives import DriveBank
from servo.config import Config
from servo.errors import EXIT_FAULT, EXIT_OK

from .realtime import freeze_heap, short_switch_interval

log = logging.getLogger("endoservo.drives_sim")


class SimCamera:
    """The simulated endoscope of the HIL plant: renders the true instrument shapes at
    ``fps`` on the wall clock, in a thread, and sends each frame as JPEG to the stream's
    receiver, stamped with the monotonic time at which the true joints were read. With
    ``truth`` (a CSV path) each frame's true tips are written too."""

    def __init__(self, config: Config, bank: DriveBank, port: int, fps: float = 30.0,
                 truth=None, seed: int = 0) -> None:
        import cv2

        from drivers.sim.camera_stream import FrameServer

        from .images import make_renderer

        self._cv2 = cv2
        self.bank, self.fps = bank, fps
        self.names = [g.name for g in config.instruments]
        self.renderer = make_renderer(config, seed)
        self.server = FrameServer("127.0.0.1", port)
        self.address = self.server.address
        self._truth = open(truth, "w", newline="") if truth else None  # noqa: SIM115
        if self._truth is not None:
            self._truth.write("frame,capture_s,instrument,tip_x_mm,tip_y_mm,tip_z_mm\n")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.fps
        next_t = time.monotonic()
        k = 0
        while not self._stop.is_set():
            next_t += period
            if not self.server.connected:  # nobody watching: nothing rendered or counted
                self._stop.wait(max(0.0, next_t - time.monotonic()))
                continue
            capture = time.monotonic()
            qs = [self.bank.true_q(n) for n in self.names]
            image, truths = self.renderer.render(qs, k, visibility=False)
            ok, jpeg = self._cv2.imencode(".jpg", image, [self._cv2.IMWRITE_JPEG_QUALITY, 90])
            if ok:
                self.server.send(k, capture, jpeg.tobytes())
            if self._truth is not None:
                for n, tr in zip(self.names, truths, strict=True):
                    x, y, z = tr.p_cam_points[2]
                    self._truth.write(f"{k},{capture:.6f},{n},{x:.5f},{y:.5f},{z:.5f}\n")
            k += 1
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.close()
        if self._truth is not None:
            self._truth.close()


def main(config: Config, start_server: bool, log_path=None, camera_port: int | None = None,
         truth_path=None) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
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
