"""The rendered endoscope camera of ``endoservo sim`` and the estimator behind it.

A rendered frame is about 16 ms of work on the machine it was measured on (rendering 6.7
ms, detection and tracking 5.3 ms, the annotated view and the two JPEGs of a recorded run
4.1 ms: medians of 60 frames), where the 8 servo cycles of a frame period take about 4 ms.
In lockstep nothing depends on that work until the frame is delivered, 1-2 frames after
its capture, so `CameraProcess` does it in processes of its own while the loop runs on: the
loop sends each capture (its index and time, the true joints the renderer draws, the
encoders' prediction the tracker is given, the teleop targets the annotated view shows) and
takes the frame's result when the frame is due, waiting only if the workers are behind.
Rendering goes to one process and estimating to another, so on two cores rendering the next
frame overlaps estimating this one and the loop's cycles: the default run went from 2.0x
to 2.8x real time with it (two runs each, identical figures otherwise, while the reference
work of `bench servo` took about 175 us). Frames are
processed in capture order by the same renderer, detector and tracker as `LocalCamera`
runs in the loop's process, so either gives the same estimates, bit for bit: a run stays
deterministic per seed.

The points camera (``--camera points``) goes the same way: the true projections of A, B
and C plus pixel noise (drawn by the worker, a stream of the run's seed of its own) and the
tracker on them. That is a tenth of a rendered frame's work, but a sixth of a lockstep
run's when the loop does it. On the two-core machine it was measured on, a lockstep run
takes about as long either way (eight interleaved runs each: 1.99 s against 2.04 s
median): the loop's ordinary cycles measured slower with the worker running. Any busy
process slows the loop there: one spinning beside it took a run from 1.9 to 2.5 s (median
of six), though the loop's own CPU time stayed the same. What the worker does
buy is the tracker out of the loop's cycles (p99 cycle 1.0 against 1.2 ms), which a run
paced by the wall clock needs, and one path for both cameras.
The captures go down a pipe, sent by the loop itself: a queue's feeder thread would wait
for the interpreter lock the loop holds, and the frame would reach the worker late.

When the run is recorded the frame and its annotated view come back JPEG-encoded (a pipe
moves 2.4 MB of raw pixels a frame slowly, and holds the sender while the receiver is busy).

A worker that fails sends its error back, raised by the loop at the next frame; a worker
that dies without a word is noticed within `POLL_S` and reported with its exit code.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import time
import traceback
from dataclasses import dataclass

import numpy as np

from servo.errors import WorkerError

__all__ = ["CameraProcess", "Capture", "FrameResult", "LocalCamera"]

KINDS = ("render", "points")
POINTS_STREAM = 1  # the points camera's noise: a stream of the run's seed of its own
POLL_S = 0.5  # how often a waiting loop checks that the worker is alive
MAX_IN_FLIGHT = 6  # frames captured and not taken; the latency keeps it at 3 or fewer
SLOTS = MAX_IN_FLIGHT + 1  # rendered images handed from one worker to the other at once
JPEG_QUALITY = 90
RESULT_TIMEOUT_S = 60.0  # no frame takes this long: the worker is stuck


@dataclass(frozen=True)
class Capture:
    """What a frame needs, as plain floats (with numpy arrays a capture took 13 us to
    pickle, with floats 2): each instrument's three values, or None."""

    frame: int
    time_s: float
    true_q: list  # (3,) per instrument: what the renderer draws
    prior: list  # (3,) per instrument: the encoders' prediction given to the tracker
    targets: list | None  # teleop targets in C0, drawn on the annotated view (or None)

    @classmethod
    def of(cls, frame: int, time_s: float, true_q, prior, targets) -> Capture:
        def plain(values):
            return None if values is None else [None if v is None else
                                                np.asarray(v, float).tolist() for v in values]
        return cls(int(frame), float(time_s), plain(true_q), plain(prior), plain(targets))

    def arrays(self) -> Capture:
        """The same capture with each instrument's values as an array."""
        def arr(values):
            return None if values is None else [None if v is None else np.array(v, float)
                                                for v in values]
        return Capture(self.frame, self.time_s, arr(self.true_q), arr(self.prior),
                       arr(self.targets))


@dataclass(frozen=True)
class FrameResult:
    frame: int
    time_s: float  # capture time
    estimates: list  # PoseEstimate per instrument
    pixels: list  # (3, 2) detected A, B, C per instrument (NaN: not detected)
    sigmas: list  # (3,) their pixel noise
    true_tips: list  # (3,) true tip in C0 per instrument
    latency_s: float  # detection and tracking, wall clock
    image_jpeg: bytes | None  # the frame, JPEG (when recording a rendered camera)
    view_jpeg: bytes | None  # the annotated view, JPEG (when recording a rendered camera)


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"sim camera: unknown kind {kind!r}, expected one of "
                         f"{', '.join(KINDS)}")


def _estimator(config, seed: int, record: bool, kind: str):
    _check_kind(kind)
    return _Rendered(config, seed, record) if kind == "render" else _Points(config, seed)


class _Points:
    """The true projections of A, B, C plus pixel noise, and the tracker on them."""

    def __init__(self, config, seed: int) -> None:
        from estimator import InstrumentModel, Tracker, make_camera

        from .images import true_camera, true_shapes

        self.camera = make_camera(config.camera)  # the estimator's: the calibrated one
        self.world_camera = make_camera(true_camera(config, seed))  # the renderer's
        self.shapes = true_shapes(config, seed)  # the renderer's too
        self.trackers = [Tracker(InstrumentModel(g), self.camera, config.tracker)
                         for g in config.instruments]
        self.sigma = config.pixel_sigma_px
        self.rng = np.random.default_rng([seed, POINTS_STREAM])

    def frame(self, c: Capture) -> FrameResult:
        c = c.arrays()
        camera, sigma = self.world_camera, self.sigma
        estimates, pixels, tips = [], [], []
        latency = 0.0
        for shape, tracker, q, prior in zip(self.shapes, self.trackers, c.true_q, c.prior,
                                            strict=True):
            P = shape.points(q)
            uv, ok = camera.project(P)
            uv = uv + self.rng.normal(0.0, sigma, uv.shape)
            ok &= camera.in_image(uv)
            uv[~ok] = np.nan
            t0 = time.perf_counter()
            estimates.append(tracker.update(uv, sigma, prior, c.time_s))
            latency += time.perf_counter() - t0
            pixels.append(uv)
            tips.append(P[2])
        return FrameResult(c.frame, c.time_s, estimates, pixels,
                           [np.full(3, sigma)] * len(pixels), tips, latency, None, None)


class _Renderer:
    """The rendering half of a rendered frame: the image, the true tips, the image's JPEG
    when recording."""

    def __init__(self, config, seed: int, record: bool) -> None:
        from .images import make_renderer

        self.renderer = make_renderer(config, seed)
        self.record = record

    def render(self, c: Capture):
        """``(image, true tips, image JPEG or None)`` of a capture with arrays."""
        import cv2

        image, truths = self.renderer.render(c.true_q, c.frame, visibility=False)
        raw = None
        if self.record:  # encoded here, where it costs the loop nothing
            raw = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY),
                                               JPEG_QUALITY])[1].tobytes()
        return image, [tr.p_cam_points[2] for tr in truths], raw


class _Estimation:
    """The estimating half: marker detector and tracker on the image, the annotated view's
    JPEG when recording."""

    def __init__(self, config, record: bool) -> None:
        from .images import ImagePipeline

        self.pipeline = ImagePipeline(config, "marker", acquire=False)
        self.record = record

    def estimate(self, c: Capture, image: np.ndarray, true_tips: list,
                 raw: bytes | None) -> FrameResult:
        import cv2

        from .annotate import annotate

        t0 = time.perf_counter()
        estimates = self.pipeline.step(image, c.prior, c.time_s)
        latency = time.perf_counter() - t0
        dets = self.pipeline.last_detections
        view = None
        if self.record:
            view = cv2.imencode(".jpg", annotate(image, self.pipeline, estimates, c.targets),
                                [int(cv2.IMWRITE_JPEG_QUALITY), JPEG_QUALITY])[1].tobytes()
        return FrameResult(c.frame, c.time_s, estimates, [d.pixels for d in dets],
                           [d.sigma_px for d in dets], true_tips, latency, raw, view)


class _Rendered:
    """Renderer, detector and tracker: the work of one frame in one process."""

    def __init__(self, config, seed: int, record: bool) -> None:
        self.renderer = _Renderer(config, seed, record)
        self.estimation = _Estimation(config, record)

    def frame(self, c: Capture) -> FrameResult:
        c = c.arrays()
        return self.estimation.estimate(c, *self.renderer.render(c))


class LocalCamera:
    """The frame's work in the loop's process, when it is captured. ``kind``: "render"
    (renderer, marker detector, tracker) or "points" (true projections, tracker)."""

    def __init__(self, config, seed: int, record: bool, kind: str = "render") -> None:
        self._estimator = _estimator(config, seed, record, kind)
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


def _work(config, seed: int, record: bool, kind: str, requests, results) -> None:
    """The worker process of the points camera: captures in, results out, until None."""
    try:
        estimator = _estimator(config, seed, record, kind)
        results.put(("ready",))
        while (c := requests.recv()) is not None:
            results.put(("frame", estimator.frame(c)))
    except BaseException:  # noqa: BLE001 - every failure goes back to the loop
        results.put(("error", traceback.format_exc(limit=6)))


def _slots(images, config) -> np.ndarray:
    """The shared image buffer as (SLOTS, H, W, 3) uint8."""
    return np.frombuffer(images, np.uint8).reshape(
        SLOTS, config.camera.height_px, config.camera.width_px, 3)


def _render_work(config, seed: int, record: bool, requests, to_estimation, images, free,
                 results) -> None:
    """The rendering process of the rendered camera: captures in; each image into a free
    slot of the shared buffer, and its capture, slot, true tips and JPEG on to the
    estimating process; None passed on at the end. Ends quietly when the estimating
    process is gone."""
    try:
        renderer = _Renderer(config, seed, record)
        slots = _slots(images, config)
        results.put(("ready",))
        k = 0
        while (c := requests.recv()) is not None:
            image, tips, raw = renderer.render(c.arrays())
            if not free.acquire(timeout=RESULT_TIMEOUT_S):  # never, with SLOTS slots
                raise WorkerError(f"no image slot freed in {RESULT_TIMEOUT_S:g} s: the "
                                   f"estimating process is stuck")
            slots[k % SLOTS] = image
            to_estimation.send((c, k % SLOTS, tips, raw))
            k += 1
        to_estimation.send(None)
    except (BrokenPipeError, ConnectionResetError):
        return  # the estimating process is gone: the loop sees it dead, with its exit code
    except BaseException:  # noqa: BLE001 - every failure goes back to the loop
        results.put(("error", traceback.format_exc(limit=6)))


def _estimate_work(config, record: bool, from_renderer, images, free, results) -> None:
    """The estimating process of the rendered camera: each rendered image out of its slot
    (freed at once), detector and tracker on it, the result out; ends with None, or
    quietly when the rendering process is gone (it has said why, or the loop sees it
    dead)."""
    try:
        estimation = _Estimation(config, record)
        slots = _slots(images, config)
        results.put(("ready",))
        while True:
            try:
                item = from_renderer.recv()
            except EOFError:
                return
            if item is None:
                return
            c, slot, tips, raw = item
            image = slots[slot].copy()
            free.release()
            results.put(("frame", estimation.estimate(c.arrays(), image, tips, raw)))
    except BaseException:  # noqa: BLE001 - every failure goes back to the loop
        results.put(("error", traceback.format_exc(limit=6)))


class CameraProcess:
    """The frame's work in spawned processes (the loop's process has threads: no fork
    under them). ``capture`` never waits; ``result`` waits for the oldest frame. ``kind`` as
    for `LocalCamera`.

    The points camera has one worker. The rendered camera has two, one after the other:
    one renders (and encodes the image when recording), the other detects, tracks (and
    annotates), each frame's image handed over in a slot of a shared buffer. Each takes
    the frames in capture order, so the estimates are `LocalCamera`'s, bit for bit; on two
    cores rendering the next frame overlaps estimating this one and the loop's cycles."""

    def __init__(self, config, seed: int, record: bool, kind: str = "render") -> None:
        _check_kind(kind)  # here, not first in the worker
        ctx = mp.get_context("spawn")
        requests, self._requests = ctx.Pipe(duplex=False)
        self._results = ctx.Queue()
        if kind == "points":
            self._processes = [ctx.Process(
                target=_work, name="endoservo-sim-camera", daemon=True,
                args=(config, seed, record, kind, requests, self._results))]
        else:
            images = ctx.RawArray("B", SLOTS * config.camera.height_px
                                  * config.camera.width_px * 3)
            free = ctx.Semaphore(SLOTS)
            from_renderer, to_estimation = ctx.Pipe(duplex=False)
            self._processes = [
                ctx.Process(target=_render_work, name="endoservo-sim-render", daemon=True,
                            args=(config, seed, record, requests, to_estimation, images,
                                  free, self._results)),
                ctx.Process(target=_estimate_work, name="endoservo-sim-estimate",
                            daemon=True,
                            args=(config, record, from_renderer, images, free,
                                  self._results))]
        for process in self._processes:
            process.start()
        # kept while the workers run: a spawned child takes them up after its start, and a
        # semaphore collected in the meantime is gone for it
        self._shared = None if kind == "points" else (images, free)
        requests.close()  # the workers' ends
        if kind != "points":
            from_renderer.close()
            to_estimation.close()
        self._process = self._processes[0]  # the one the captures go to
        self._pending = 0
        self._readies = 0  # workers that have said they are ready

    def wait_ready(self) -> None:
        """Wait until the workers have started (a second or so: the interpreter, numpy,
        OpenCV, the renderer), so a run's clock starts with a camera that keeps up."""
        if self._readies == len(self._processes):
            return
        if self._pending:
            raise WorkerError("sim camera: wait_ready comes before the first capture")
        while self._readies < len(self._processes):
            item = self._get()  # each worker's first word: "ready", or its error (raised)
            if item[0] != "ready":
                raise WorkerError(f"sim camera: {item[0]!r} from a worker before it was "
                                   f"ready")
            self._readies += 1

    def capture(self, c: Capture) -> None:
        if self._pending >= MAX_IN_FLIGHT:  # the loop has stopped taking them
            raise WorkerError(f"sim camera: {self._pending} frames in flight, more than "
                               f"the {MAX_IN_FLIGHT} a frame's latency allows")
        try:  # a capture is a few hundred bytes: six of them never fill the pipe
            self._requests.send(c)
        except OSError:
            self._process.join(POLL_S)
            raise WorkerError(f"sim camera: the worker process {self._process.name} died "
                               f"(exit code {self._process.exitcode})") from None
        self._pending += 1

    def result(self) -> FrameResult:
        if self._pending == 0:
            raise WorkerError("sim camera: no frame captured to take")
        while True:
            item = self._get()
            if item[0] == "ready":
                self._readies += 1
                continue
            self._pending -= 1
            return item[1]

    def _dead(self):
        """A worker that is gone, one that failed first (the estimating one ends quietly
        when the rendering one is gone), or None."""
        dead = [p for p in self._processes if not p.is_alive()]
        return min(dead, key=lambda p: p.exitcode == 0) if dead else None

    def _get(self) -> tuple:
        waited = 0.0
        while True:
            try:
                item = self._results.get(timeout=POLL_S)
            except queue.Empty:
                waited += POLL_S
                if (dead := self._dead()) is not None:
                    raise WorkerError(f"sim camera: the worker process {dead.name} died "
                                       f"(exit code {dead.exitcode})") from None
                if waited >= RESULT_TIMEOUT_S:
                    raise WorkerError(f"sim camera: no frame from the worker in "
                                       f"{RESULT_TIMEOUT_S:g} s") from None
                continue
            if item[0] == "error":
                raise WorkerError(f"sim camera: the worker failed:\n{item[1]}")
            return item

    def close(self, timeout_s: float = 5.0) -> None:
        if self._process.is_alive():
            with contextlib.suppress(OSError):  # a worker gone meanwhile
                self._requests.send(None)  # passed on by the rendering one
        deadline = time.monotonic() + timeout_s
        for process in self._processes:
            process.join(max(deadline - time.monotonic(), 0.0))
        for process in self._processes:
            if process.is_alive():
                process.terminate()
                process.join(1.0)
        self._requests.close()
        self._results.close()
        self._results.cancel_join_thread()

    def __enter__(self) -> CameraProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
