"""The simulated endoscope of ``drives-sim``: a process of its own that renders the plant's
true shapes at ``fps`` of wall time and streams them (``stream://127.0.0.1:PORT``).

The drives answer each SYNC on the bus's receive thread of ``drives-sim``; a render in that
process held the interpreter for milliseconds, and every SYNC that came meanwhile was
answered that much later. So the renderer runs in a process of its own, behind the drives
(`servo.realtime.behind_the_loop`), and takes from them only the true joints of each
frame: it asks (``want``), a thread of ``drives-sim`` copies the joints into a shared block
with the monotonic time it read them (the frame's capture stamp) and says so (``ready``).
With ``truth`` (a CSV path) each frame's true tips are written too.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
import time

from servo.config import Config

__all__ = ["SimCamera"]

log = logging.getLogger("endoservo.drives_sim")

ANSWER_S = 0.5  # the drives' side answers a request for the joints within this, or the
# frame is skipped (drives-sim is stopping)
START_S = 30.0  # the renderer's start-up (its imports, the scene): its address within this


class SimCamera:
    """``SimCamera(config, bank, port)``: the renderer started (its address in ``address``),
    the joints served from ``bank`` until `close`."""

    def __init__(self, config: Config, bank, port: int, fps: float = 30.0,
                 truth=None, seed: int = 0) -> None:
        self.bank, self.names = bank, [g.name for g in config.instruments]
        ctx = mp.get_context("spawn")  # drives-sim has threads: no fork under them
        # [capture_s, q of each instrument...]
        self._joints = ctx.Array("d", 1 + 3 * len(self.names), lock=False)
        self._want, self._ready, self._stop = ctx.Event(), ctx.Event(), ctx.Event()
        here, there = ctx.Pipe(duplex=False)
        self._process = ctx.Process(
            target=_render, name="endoservo-sim-camera", daemon=True,
            args=(config, port, fps, None if truth is None else str(truth), seed,
                  self._joints, self._want, self._ready, self._stop, there))
        self._process.start()
        there.close()
        if not here.poll(START_S):
            self._process.terminate()
            raise RuntimeError("the simulated camera did not start")
        started = here.recv()
        here.close()
        if isinstance(started, str):  # its error
            raise RuntimeError(f"the simulated camera: {started}")
        self.address = started
        self._server = threading.Thread(target=self._serve, name="sim-camera-joints",
                                        daemon=True)
        self._server.start()

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def _serve(self) -> None:
        joints = self._joints
        while not self._stop.is_set():
            if not self._want.wait(0.2):
                continue
            self._want.clear()
            capture = time.monotonic()
            for i, n in enumerate(self.names):
                joints[1 + 3 * i:4 + 3 * i] = self.bank.true_q(n).tolist()
            joints[0] = capture
            self._ready.set()

    def close(self) -> None:
        self._stop.set()
        self._process.join(timeout=3.0)
        if self._process.is_alive():
            self._process.terminate()
        self._server.join(timeout=1.0)


def _render(config: Config, port: int, fps: float, truth: str | None, seed: int, joints,
            want, ready, stop, conn) -> None:
    """The renderer's process: frames at ``fps`` while a receiver is connected."""
    import cv2
    import numpy as np

    from drivers.sim.camera_stream import FrameServer
    from servo.realtime import behind_the_loop

    from .images import make_renderer

    behind_the_loop()
    try:
        renderer = make_renderer(config, seed)
        server = FrameServer("127.0.0.1", port)
    except Exception as exc:  # said to drives-sim, which exits with it
        conn.send(f"{type(exc).__name__}: {exc}")
        return
    conn.send(server.address)
    conn.close()
    n = len(config.instruments)
    names = [g.name for g in config.instruments]
    out = open(truth, "w", newline="") if truth else None  # noqa: SIM115
    if out is not None:
        out.write("frame,capture_s,instrument,tip_x_mm,tip_y_mm,tip_z_mm\n")
    period, next_t, k = 1.0 / fps, time.monotonic(), 0
    try:
        while not stop.is_set():
            next_t += period
            if server.connected:  # nobody watching: nothing rendered or counted
                ready.clear()
                want.set()
                if ready.wait(ANSWER_S):
                    capture = joints[0]
                    qs = [np.array(joints[1 + 3 * i:4 + 3 * i]) for i in range(n)]
                    image, truths = renderer.render(qs, k, visibility=False)
                    ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    if ok:
                        server.send(k, capture, jpeg.tobytes())
                    if out is not None:
                        for name, tr in zip(names, truths, strict=True):
                            x, y, z = tr.p_cam_points[2]
                            out.write(f"{k},{capture:.6f},{name},{x:.5f},{y:.5f},{z:.5f}\n")
                    k += 1
            stop.wait(max(0.0, next_t - time.monotonic()))
    finally:
        server.close()
        if out is not None:
            out.close()
