"""The camera's estimator in a process of its own, for ``run``.

Detection and tracking are Python-heavy (a few milliseconds a frame). In the loop's process
they would hold the interpreter lock against the loop and the CAN receive thread, and the
drives' heartbeats would be read late (measured: every drive "lost" within 5 s over the
remote bus). So the camera source, the marker detector and the tracker run in a spawned
process, and the loop process only reads what they give back:

- `PriorRing`: the loop's encoder prediction of the true joints (motors plus each
  controller's offset) every cycle, in shared memory, so the worker takes the prior at each
  frame's capture time without a message per cycle;
- the estimates come back on a queue (`WorkerFrame`) with the frame's index, capture time
  (on the loop's clock), the detections, the prior used, and, when recording, the frame and
  the annotated view already JPEG-encoded; a camera that fails says why (`WorkerFailure`).

The loop never waits for the worker: an old estimate makes the supervisor hold.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
from multiprocessing import shared_memory
from typing import NamedTuple

import numpy as np

__all__ = ["CameraWorker", "PriorRing", "WorkerDropped", "WorkerFailure", "WorkerFrame"]


class WorkerFrame(NamedTuple):
    """One frame the worker estimated: its times on the loop's clock (captured, done), each
    instrument's estimate, detected pixels and their sigmas, the prior it used, and when
    recording the frame and its annotated view as JPEG."""

    frame: int  # its index in the source
    capture_s: float
    done_s: float
    estimates: list
    pixels: list[np.ndarray]
    sigmas: list[np.ndarray]
    prior: list[np.ndarray]
    raw_jpeg: bytes | None
    view_jpeg: bytes | None


class WorkerDropped(NamedTuple):
    """A frame not estimated: its capture stamp lies ahead of the loop's clock, or before the
    run (a source whose clock is not the machine's monotonic one, a negative latency), or
    its size is not the configured camera's."""

    frame: int
    why: str


class WorkerFailure(NamedTuple):
    """The camera failed (it could not be opened, or stopped giving frames): why."""

    text: str

RING_ROWS = 2048
STAMP_TOLERANCE_S = 0.02  # how far a capture stamp may lie ahead of the loop's clock


class PriorRing:
    """Rows of (t, q of every instrument, teleop target of every instrument) in shared
    memory, written by the loop, read by the worker (the targets only to draw them). The
    write index comes last, so a reader never sees a row half-written; the oldest rows are
    overwritten, which the reader does not need (frames are a few cycles old, the ring
    holds 8 s at 250 Hz)."""

    def __init__(self, instruments: int, name: str | None = None) -> None:
        self.instruments = instruments
        self.width = 1 + 6 * instruments
        size = 8 * (1 + RING_ROWS * self.width)
        self._owner = name is None
        self._shm = shared_memory.SharedMemory(name=name, create=self._owner, size=size)
        self.name = self._shm.name
        self._count = np.ndarray((1,), np.int64, self._shm.buf, 0)
        self._rows = np.ndarray((RING_ROWS, self.width), np.float64, self._shm.buf, 8)
        if self._owner:
            self._count[0] = 0

    def write(self, t: float, priors: list[np.ndarray], targets: list | None = None) -> None:
        """Cycle ``t``'s priors (3,) and teleop targets (3,) or None, per instrument."""
        k = int(self._count[0])
        row = self._rows[k % RING_ROWS]
        row[0] = t
        n = self.instruments
        row[1:1 + 3 * n] = np.concatenate(priors)
        for i in range(n):
            target = None if targets is None else targets[i]
            row[1 + 3 * n + 3 * i:4 + 3 * n + 3 * i] = np.nan if target is None else target
        self._count[0] = k + 1

    def targets_at(self, t: float) -> list[np.ndarray | None]:
        row = self._row_at(t)
        if row is None:
            return [None] * self.instruments
        n = self.instruments
        out = []
        for i in range(n):
            v = row[1 + 3 * n + 3 * i:4 + 3 * n + 3 * i].copy()
            out.append(v if np.all(np.isfinite(v)) else None)
        return out

    def at(self, t: float) -> list[np.ndarray] | None:
        """The latest prior at or before ``t`` (the oldest kept if all are later)."""
        row = self._row_at(t)
        if row is None:
            return None
        q = row[1:1 + 3 * self.instruments].copy()
        return [q[3 * i:3 * i + 3] for i in range(self.instruments)]

    def _row_at(self, t: float) -> np.ndarray | None:
        n = int(self._count[0])
        if n == 0:
            return None
        last = min(n, RING_ROWS)
        idx = (np.arange(n - last, n)) % RING_ROWS
        rows = self._rows[idx]
        before = np.flatnonzero(rows[:, 0] <= t)
        return rows[before[-1]] if before.size else rows[0]

    def close(self) -> None:
        del self._count, self._rows  # the views of the block go before the block
        self._shm.close()
        if self._owner:
            self._shm.unlink()


def _worker(config, spec: str, latency_s: float, ring_name: str, origin, out, stop,
            record: bool) -> None:
    """The worker process: frames in, estimates out, until ``stop`` or a camera error."""
    import cv2

    from servo.realtime import behind_the_loop

    behind_the_loop()

    from drivers.camera import CameraError, open_camera

    from .annotate import annotate
    from .images import ImagePipeline

    names = [g.name for g in config.instruments]
    ring = PriorRing(len(names), ring_name)
    try:
        source = open_camera(spec, latency_s)
    except CameraError as exc:
        out.put(WorkerFailure(str(exc)))
        ring.close()
        return
    pipeline = ImagePipeline(config, "marker", acquire=False)
    jpeg = [int(cv2.IMWRITE_JPEG_QUALITY), 90]
    size = (config.camera.width_px, config.camera.height_px)
    try:
        while not stop.is_set():
            try:
                frame = source.read(0.2)
            except CameraError as exc:
                out.put(WorkerFailure(str(exc)))
                return
            if frame is None or origin.value < 0:
                continue
            height, width = frame.image.shape[:2]
            if (width, height) != size:  # another camera's frames: no model of ours fits
                out.put(WorkerDropped(frame.index, f"{width}x{height}, the camera is "
                                                   f"{size[0]}x{size[1]}"))
                continue
            capture = frame.capture_s - origin.value
            now = time.monotonic() - origin.value
            if not -STAMP_TOLERANCE_S <= capture <= now + STAMP_TOLERANCE_S:  # NaN too
                out.put(WorkerDropped(frame.index, f"capture stamp {capture - now:+.3f} s "
                                      "from now" if capture > 0 else
                                      f"capture stamp {capture:+.3f} s, before the run"))
                continue
            prior = ring.at(capture)
            if prior is None:
                continue
            estimates = pipeline.step(frame.image, prior, capture)
            dets = pipeline.last_detections
            raw = view = None
            if record:
                raw = cv2.imencode(".jpg", frame.image, jpeg)[1].tobytes()
                targets = ring.targets_at(time.monotonic() - origin.value)
                view = cv2.imencode(".jpg", annotate(frame.image, pipeline, estimates,
                                                     targets), jpeg)[1].tobytes()
            out.put(WorkerFrame(frame.index, capture, time.monotonic() - origin.value,
                                estimates, [d.pixels for d in dets],
                                [d.sigma_px for d in dets], prior, raw, view))
    finally:
        source.close()
        ring.close()


class CameraWorker:
    """Starts the worker for ``spec``; ``remember`` each cycle, ``poll`` for results."""

    def __init__(self, config, spec: str, record: bool, latency_s: float = 0.0) -> None:
        ctx = mp.get_context("spawn")  # the loop process has threads: no fork under them
        self.ring = PriorRing(len(config.instruments))
        self.origin = ctx.Value("d", -1.0, lock=False)
        self.out = ctx.Queue()
        self.stop = ctx.Event()
        self.process = ctx.Process(target=_worker, name="endoservo-camera", daemon=True,
                                   args=(config, spec, latency_s, self.ring.name, self.origin,
                                         self.out, self.stop, record))
        self.process.start()

    def set_origin(self, monotonic_s: float) -> None:
        self.origin.value = monotonic_s

    def remember(self, t: float, priors: list[np.ndarray], targets: list | None = None) -> None:
        self.ring.write(t, priors, targets)

    def poll(self) -> list[WorkerFrame | WorkerDropped | WorkerFailure]:
        items = []
        while True:
            try:
                items.append(self.out.get_nowait())
            except queue.Empty:
                return items

    def close(self, timeout_s: float = 5.0) -> None:
        self.stop.set()
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(1.0)
        self.out.close()
        self.out.cancel_join_thread()
        self.ring.close()
