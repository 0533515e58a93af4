"""The rendered endoscope camera of ``endoservo sim`` and the estimator behind it.

Rendering a frame and running the marker detector and tracker on it take about 9 ms, as long
as the 8 servo cycles of a frame period together. In lockstep nothing depends on them until
the frame is delivered, 1-2 frames after its capture, so `CameraProcess` does them in a
process of its own while the loop runs on: the loop sends each capture (its index and time,
the true joints the renderer draws, the encoders' prediction the tracker is given, the
teleop targets the annotated view shows) and takes the frame's result when the frame is
due, waiting only if the worker is behind. Frames are processed in capture order by the
same renderer, detector and tracker as `LocalCamera` runs in the loop's process, so either
gives the same estimates, bit for bit: a run stays deterministic per seed.

When the run is recorded the frame and its annotated view come back JPEG-encoded (a pipe
moves 2.4 MB of raw pixels a frame slowly, and holds the sender while the receiver is busy).

A worker that fails sends its error back, raised by the loop at the next frame; a worker
that dies without a word is noticed within `POLL_S` and reported with its exit code.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import time
import traceback
from dataclasses import dataclass

__all__ = ["CameraProcess", "Capture", "FrameResult", "LocalCamera"]

POLL_S = 0.5  # how often a waiting loop checks that the worker is alive
MAX_IN_FLIGHT = 6  # frames captured and not taken; the latency keeps it at 3 or fewer
JPEG_QUALITY = 90
RESULT_TIMEOUT_S = 60.0  # no frame takes this long: the worker is stuck


@dataclass(frozen=True)
class Capture:
    frame: int
    time_s: float
    true_q: list  # (3,) per instrument: what the renderer draws
    prior: list  # (3,) per instrument: the encoders' prediction given to the tracker
    targets: list | None  # teleop targets in C0, drawn on the annotated view (or None)


@dataclass(frozen=True)
class FrameResult:
    frame: int
    time_s: float  # capture time
    estimates: list  # PoseEstimate per instrument
    pixels: list  # (3, 2) detected A, B, C per instrument (NaN: not detected)
    sigmas: list  # (3,) their pixel noise
    true_tips: list  # (3,) true tip in C0 per instrument
    latency_s: float  # detection and tracking, wall clock
    image_jpeg: bytes | None  # the frame, JPEG (when recording)
    view_jpeg: bytes | None  # the annotated view, JPEG (when recording)


class _Estimator:
    """Renderer, detector and tracker: the work of one frame, wherever it runs."""

    def __init__(self, config, seed: int, record: bool) -> None:
        from .images import ImagePipeline, make_renderer

        self.renderer = make_renderer(config, seed)
        self.pipeline = ImagePipeline(config, "marker")
        self.record = record

    def frame(self, c: Capture) -> FrameResult:
        import cv2

        from .images import annotate

        image, truths = self.renderer.render(c.true_q, c.frame, visibility=False)
        t0 = time.perf_counter()
        estimates = self.pipeline.step(image, c.prior, c.time_s)
        latency = time.perf_counter() - t0
        dets = self.pipeline.last_detections
        raw = view = None
        if self.record:  # encoded here, where it costs the loop nothing
            quality = [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY]
            raw = cv2.imencode(".jpg", image, quality)[1].tobytes()
            view = cv2.imencode(".jpg", annotate(image, self.pipeline, estimates, c.targets),
                                quality)[1].tobytes()
        return FrameResult(c.frame, c.time_s, estimates, [d.pixels for d in dets],
                           [d.sigma_px for d in dets], [tr.p_cam_points[2] for tr in truths],
                           latency, raw, view)


class LocalCamera:
    """The frame's work in the loop's process, when it is captured."""

    def __init__(self, config, seed: int, record: bool) -> None:
        self._estimator = _Estimator(config, seed, record)
        self._done: list[FrameResult] = []

    def capture(self, c: Capture) -> None:
        self._done.append(self._estimator.frame(c))

    def result(self) -> FrameResult:
        """The oldest frame captured and not yet taken."""
        return self._done.pop(0)

    def wait_ready(self) -> None:
        """Ready at once (see `CameraProcess.wait_ready`)."""

    def close(self) -> None:
        self._done.clear()

    def __enter__(self) -> LocalCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _work(config, seed: int, record: bool, requests, results) -> None:
    """The worker process: captures in, results out, until None."""
    try:
        estimator = _Estimator(config, seed, record)
        results.put(("ready",))
        while (c := requests.get()) is not None:
            results.put(("frame", estimator.frame(c)))
    except BaseException:  # noqa: BLE001 - every failure goes back to the loop
        results.put(("error", traceback.format_exc(limit=6)))


class CameraProcess:
    """The frame's work in a spawned process (the loop's process has threads: no fork
    under them). ``capture`` never waits; ``result`` waits for the oldest frame."""

    def __init__(self, config, seed: int, record: bool) -> None:
        ctx = mp.get_context("spawn")
        self._requests = ctx.Queue()
        self._results = ctx.Queue()
        self._process = ctx.Process(
            target=_work, name="endoservo-sim-camera", daemon=True,
            args=(config, seed, record, self._requests, self._results))
        self._process.start()
        self._pending = 0
        self._ready = False

    def wait_ready(self) -> None:
        """Wait until the worker has started (a second or so: the interpreter, numpy,
        OpenCV, the renderer), so a run's clock starts with a camera that keeps up."""
        if self._ready:
            return
        if self._pending:
            raise RuntimeError("sim camera: wait_ready comes before the first capture")
        item = self._get()  # the worker's first word: "ready", or its error (raised)
        if item[0] != "ready":
            raise RuntimeError(f"sim camera: {item[0]!r} from the worker before it was ready")
        self._ready = True

    def capture(self, c: Capture) -> None:
        if self._pending >= MAX_IN_FLIGHT:  # the loop has stopped taking them
            raise RuntimeError(f"sim camera: {self._pending} frames in flight, more than "
                               f"the {MAX_IN_FLIGHT} a frame's latency allows")
        self._requests.put(c)
        self._pending += 1

    def result(self) -> FrameResult:
        if self._pending == 0:
            raise RuntimeError("sim camera: no frame captured to take")
        while True:
            item = self._get()
            if item[0] == "ready":
                self._ready = True
                continue
            self._pending -= 1
            return item[1]

    def _get(self) -> tuple:
        waited = 0.0
        while True:
            try:
                item = self._results.get(timeout=POLL_S)
            except queue.Empty:
                waited += POLL_S
                if not self._process.is_alive():
                    raise RuntimeError(f"sim camera: the worker process died (exit code "
                                       f"{self._process.exitcode})") from None
                if waited >= RESULT_TIMEOUT_S:
                    raise RuntimeError(f"sim camera: no frame from the worker in "
                                       f"{RESULT_TIMEOUT_S:g} s") from None
                continue
            if item[0] == "error":
                raise RuntimeError(f"sim camera: the worker failed:\n{item[1]}")
            return item

    def close(self, timeout_s: float = 5.0) -> None:
        if self._process.is_alive():
            self._requests.put(None)
            self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(1.0)
        for q in (self._requests, self._results):
            q.close()
            q.cancel_join_thread()

    def __enter__(self) -> CameraProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
