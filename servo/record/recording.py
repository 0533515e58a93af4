"""The recording of a run (``telemetry.mcap``; in simulation also ``can.log`` and
``annotated.mp4``), in a process of its own.

Encoding a cycle's telemetry (CDR, MCAP records, zstd) and a candump line for each of its
thirteen CAN frames costs more interpreter time than the cycle itself; on a writer thread it
would still hold the interpreter lock against the loop. So `RunRecording` only batches what
it is given, as plain values (one `records` type per kind; CAN frames packed, one run per
channel, joining the batch when it is sent; a camera frame as its JPEG), and sends each batch
to a spawned process (`writer`) that owns the files and writes them with `Recorder` and
`FrameLog` (python-can's candump -L writer, the frames made again from the packed ones).
Batches go at least every `BATCH_PERIOD_S` of wall time (`SHARED_BATCH_PERIOD_S` when the
run is watched as it goes: the live view, the ROS 2 peer); the process flushes the MCAP file
every 0.5 s, so a crash loses little, and a run that dies leaves the writer to finish the
files from what it received. `share` gives each pickled batch, as it is, to one more
taker (the ROS 2 peer's link), from the sender thread: one handing-over in the loop for
the files, the live view and ROS.

A lockstep simulation's files are read only when it is over, while the writer's work,
on the other core, still slows the loop: on a two-core machine, any busy process did (one
spinning beside a points run took it from 1.9 to 2.5 s), and the writer's 0.5 s of work
cost the run about 0.4 s. With ``hold`` the writer only keeps the batches it
receives, as they came, until `release` (the loop is done: a simulation's open-loop run
goes on meanwhile) or close, and then writes them all; past ``hold_max_bytes`` held it
starts writing as it goes. A run that dies while the writer holds still gets its files:
the writer writes what it holds when the pipe closes.

A failure on the writer's side (a full disk, a video that cannot be opened) is raised with
one of the run's next batches (they look every `CHECK_PERIOD_S`), or after `release` when
the writer holds; a writer that died is reported with its exit code.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import pickle
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from servo.errors import WorkerError

from .candump import FRAME, can_log_problem, frame_flags
from .records import (
    Annotated,
    CanFrames,
    Channel,
    Close,
    Cycle,
    Estimate,
    Event,
    Image,
    Record,
    State,
)
from .writer import RELEASE, serve

__all__ = ["RunRecording"]

BATCH_ITEMS = 256  # a batch is sent when it holds this many records ...
BATCH_FRAMES = 4096  # ... or this many CAN frames (128 kB) ...
BATCH_PERIOD_S = 0.1  # ... or is this old
SHARED_BATCH_PERIOD_S = 0.02  # (when the run is seen as it goes: --live, the ROS 2 peer)
CLOSE_TIMEOUT_S = 120.0  # to write out what is queued and finish the files
READY_TIMEOUT_S = 60.0  # for the writer's start-up
POLL_S = 0.5  # how often a waiting run checks that the writer is alive
CHECK_PERIOD_S = 0.25  # how often a run's batches look for a word from the writer
OUTBOX_BATCHES = 4096  # batches waiting for the writer (it starts up while the run goes on)
HOLD_MAX_BYTES = 256 << 20  # what a holding writer keeps before it writes as it goes
_LEVELS = ("info", "warn", "error")


def _floats(values) -> list:
    """``np.asarray(values, float).tolist()``, without the array when ``values`` is one of
    floats already (the rows a run logs) or a list of such (its instruments')."""
    if type(values) is np.ndarray and values.dtype == np.float64:
        return values.tolist()
    if type(values) is list and all(type(v) is np.ndarray and v.dtype == np.float64
                                    for v in values):
        return [v.tolist() for v in values]
    return np.asarray(values, float).tolist()


class _Telemetry:
    """The `Recorder` calls a run makes, turned into records of the batch."""

    def __init__(self, add, instruments: int) -> None:
        self._add = add
        self._last_state: list[str | None] = [None] * instruments

    def cycle(self, t_s: float, demand: np.ndarray, actual: np.ndarray,
              targets: list, true_tips: list | None = None) -> None:
        self._add(Cycle(t_s, _floats(demand), _floats(actual),
                        [None if p is None else tuple(_floats(p)) for p in targets],
                        None if true_tips is None else [tuple(_floats(p)) for p in true_tips]))

    def supervisors(self, t_s: float, supervisors) -> None:
        """Each supervisor's state when it changes (as `Recorder.supervisors`)."""
        for i, sup in enumerate(supervisors):
            state = sup.state.value
            if state != self._last_state[i]:
                self._last_state[i] = state
                why = sup.transitions[-1][3] if sup.transitions else ""
                self._add(State(t_s, i, state, why))

    def event(self, t_s: float, level: str, name: str, text: str) -> None:
        if level not in _LEVELS:
            raise ValueError(f"level {level!r}: expected one of {list(_LEVELS)}")
        self._add(Event(t_s, level, name, text))

    def image_jpeg(self, t_s: float, jpeg: bytes, annotated: bool = False) -> None:
        self._add(Image(t_s, bytes(jpeg), bool(annotated)))

    def estimate(self, t_s: float, i: int, e, q_prior: np.ndarray, pixels: np.ndarray,
                 sigma_px: np.ndarray, frame: int = -1) -> None:
        # plain values: an estimate with its arrays took 23 us to pickle, as floats 1 us
        self._add(Estimate(t_s, i, float(e.time_s), bool(e.valid), e.reason.value,
                           float(e.residual_px), e.q.tolist(), e.cov_q.ravel().tolist(),
                           e.p_cam_tip.tolist(), e.cov_tip.ravel().tolist(),
                           np.ravel(q_prior).tolist(), np.ravel(pixels).tolist(),
                           np.ravel(sigma_px).tolist(), int(frame),
                           None if e.model is None else e.model.flat()))


_pack = FRAME.pack


class _CanLog(can.Listener):
    """Every frame on the bus, stamped with the run's clock, packed into the batch."""

    def __init__(self, recording: RunRecording) -> None:
        self._recording = recording
        self._start_s = recording.start_ns / 1e9

    def on_message_received(self, msg: can.Message) -> None:
        self.frame(msg, None if msg.channel is None else str(msg.channel))

    def frame(self, msg: can.Message, channel: str | None) -> None:
        """A frame as sent on ``channel`` (the in-process bus's monitor calls this, in the
        sender's thread; a notifier calls `on_message_received` in its own)."""
        # thirteen of them a cycle: the data packed as it is, no lock (a deque's append and
        # popleft are each atomic: `_take_frames` drains it)
        r = self._recording
        r._frames.append((channel, _pack(self._start_s + r.time_s, msg.arbitration_id,
                                         frame_flags(msg), msg.dlc, msg.data)))


class RunRecording:
    """Everything a run writes as it goes, in ``out_dir``: ``telemetry.mcap`` and, when
    given CAN frames (``can``, the simulation's), ``can_log`` (python-can's writer for its
    extension, `CAN_LOG_FORMATS`), and with annotated frames, ``annotated.mp4`` (mp4v).
    ``mcap`` takes the telemetry calls, ``can`` is the bus listener, ``time_s`` the run's
    clock for the CAN stamps. ``hold``: the writer writes nothing until `release` (up to
    ``hold_max_bytes`` of batches), for a lockstep run (see the module's note).
    ``live_port``: the writer also serves what it writes to Foxglove (`live`). ``exits``:
    each instrument's ``T_cam_exit``, on ``/tf_static``."""

    def __init__(self, out_dir: Path, names: list[str], config_text: str, metadata: dict,
                 fps: float, start_ns: int | None = None, hold: bool = False,
                 hold_max_bytes: int = HOLD_MAX_BYTES, can_log: str = "can.log",
                 live_port: int | None = None, exits: dict[str, list] | None = None) -> None:
        if (problem := can_log_problem(can_log)) is not None:
            raise ValueError(f"can_log = {can_log!r}: {problem}")
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.start_ns = time.time_ns() if start_ns is None else start_ns
        ctx = mp.get_context("spawn")  # the run's process has threads: no fork under them
        data_in, self._data = ctx.Pipe(duplex=False)  # batches to the writer
        self._status, status_out = ctx.Pipe(duplex=False)  # its errors and its last word
        self._process = ctx.Process(
            target=serve, name="endoservo-recording", daemon=True,
            args=(data_in, status_out, str(self.out_dir), list(names), config_text,
                  dict(metadata), fps, self.start_ns, hold, int(hold_max_bytes), can_log,
                  live_port, exits))
        self._process.start()
        data_in.close()
        status_out.close()
        # a thread of ours pickles the batches and writes them to the pipe, so the run never
        # waits on it (the writer takes a second to start; the pipe holds 64 kB)
        # (a SimpleQueue: its put costs a run's cycle a few microseconds, a Queue's twenty
        # and more after the loop's sleep; `_send` keeps it to OUTBOX_BATCHES)
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._share: Callable[[bytes, int], None] | None = None
        self._period = SHARED_BATCH_PERIOD_S if live_port is not None else BATCH_PERIOD_S
        self._send_error: OSError | None = None
        self._sender = threading.Thread(target=self._send_loop, name="endoservo-recording",
                                        daemon=True)
        self._sender.start()
        self.time_s = 0.0
        self.video_frames = 0
        self.writer_cpu_s = float("nan")  # the writer's CPU time after its start-up, at close
        self.mcap = _Telemetry(self._add, len(names))
        self.can = _CanLog(self)
        self._batch: list[Record] = []
        # the CAN frames since the last batch, (channel, packed), from the sender's thread
        # or a notifier's; they go to their own file in their own order, so they join the
        # batch only when it is sent
        self._frames: collections.deque[tuple[str | None, bytes]] = collections.deque()
        self._count = 0  # records in the batch
        self._sent_at = self._checked_at = time.monotonic()
        self.holding = hold
        self.ready = False  # the writer has started (`wait_ready`)
        self.failure: str | None = None  # what the writer reported failing
        self.closed = False

    def annotated_jpeg(self, t_s: float, jpeg: bytes) -> None:
        """One annotated frame (JPEG): into the telemetry and the video."""
        self._add(Annotated(t_s, bytes(jpeg)))
        self.video_frames += 1

    def _add(self, item: Record) -> None:
        if self.closed:
            raise WorkerError(f"{self.out_dir}: the recording is closed")
        self._batch.append(item)
        self._count += 1
        if self._count >= BATCH_ITEMS or len(self._frames) >= BATCH_FRAMES or \
                time.monotonic() - self._sent_at >= self._period:
            self._send()

    def _send(self) -> None:
        now = time.monotonic()
        if now - self._checked_at >= CHECK_PERIOD_S:  # its two system calls, not each batch
            self._check()
            self._checked_at = now
        while self._outbox.qsize() >= OUTBOX_BATCHES:  # the writer is behind: wait for it
            self._check(wait_s=POLL_S / 50)
        self._take_frames()
        batch, self._batch, self._count = self._batch, [], 0
        self._sent_at = now
        self._outbox.put(batch)  # the records are the sender's from here

    def _take_frames(self) -> None:
        """The packed CAN frames so far into the batch: each run of one channel as the
        channel's record, then its frames."""
        frames = self._frames
        runs: list[tuple[str | None, bytearray]] = []
        for _ in range(len(frames)):  # those in it now; any sent meanwhile go with the next
            channel, packed = frames.popleft()
            if not runs or runs[-1][0] != channel:  # a new run of one channel
                runs.append((channel, bytearray()))
            runs[-1][1].extend(packed)
        for channel, data in runs:
            self._batch.append(Channel(channel))
            self._batch.append(CanFrames(bytes(data)))

    def release(self) -> None:
        """A holding writer writes what it holds, and from now on as it goes."""
        if self.closed:
            raise WorkerError(f"{self.out_dir}: the recording is closed")
        self._check()
        if self.holding:
            self._send()  # what is batched so far goes first
            self._outbox.put(RELEASE)
            self.holding = False

    def share(self, taker: Callable[[bytes, int], None]) -> None:
        """From now on, every batch also goes to ``taker`` (called from the sender thread
        with the pickled batch and its number of records, before the writer gets it; it
        must not block), and batches go every `SHARED_BATCH_PERIOD_S`."""
        self._share = taker
        self._period = SHARED_BATCH_PERIOD_S

    def _send_loop(self) -> None:
        while (batch := self._outbox.get()) is not None:
            try:
                if batch is RELEASE:
                    self._data.send_bytes(batch)
                    continue
                data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                if self._share is not None:
                    self._share(data, len(batch))
                self._data.send_bytes(data)
            except OSError as exc:
                self._send_error = exc
                return

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Wait until the writer has started (its interpreter, OpenCV, the MCAP file open,
        about a second of CPU), so that a lockstep run's clock does not start while the
        start-up still shares the machine with it."""
        end = time.monotonic() + timeout_s
        while not self.ready:
            self._check(wait_s=min(POLL_S, max(0.0, end - time.monotonic())))
            if not self.ready and time.monotonic() >= end:
                raise WorkerError(f"recording: the writer did not start within "
                                   f"{timeout_s:g} s")

    def _check(self, wait_s: float = 0.0) -> None:
        """Raise what the writer reported, or that it is gone (waiting up to ``wait_s`` for
        a word from it)."""
        try:
            waiting = self._status.poll(wait_s)
        except OSError:
            waiting = False
        while waiting:
            try:
                kind, text = self._status.recv()
            except (EOFError, OSError):
                break
            if kind == "error":
                self.failure = f"recording failed: {text}"
                raise WorkerError(self.failure)
            self.ready |= kind == "ready"
            try:
                waiting = self._status.poll()
            except OSError:
                waiting = False
        if self._send_error is not None or not self._process.is_alive():
            raise WorkerError(f"recording: the writer process is gone (exit code "
                               f"{self._process.exitcode})")

    def close(self) -> None:
        """Send what is batched, let the writer finish the files, and wait for it."""
        if self.closed:
            return
        self.closed = True
        if self.failure is not None:  # said already: the writer is gone, nothing to finish
            self._process.join(5.0)
            self._data.close()
            self._status.close()
            raise WorkerError(self.failure)
        self._take_frames()
        if self.holding:
            self._outbox.put(RELEASE)
        self._outbox.put([*self._batch, Close()])
        self._outbox.put(None)
        self._batch = []
        try:
            self._sender.join(CLOSE_TIMEOUT_S)
            kind = "ready"
            while kind == "ready":  # its start-up's word, if not taken yet
                if not self._status.poll(CLOSE_TIMEOUT_S):
                    raise WorkerError(f"recording: the writer did not finish within "
                                       f"{CLOSE_TIMEOUT_S:g} s")
                kind, value = self._status.recv()
        except (EOFError, OSError):
            raise WorkerError(f"recording: the writer process died (exit code "
                               f"{self._process.exitcode})") from None
        finally:
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.terminate()
            self._data.close()
            self._status.close()
        if kind == "error":
            raise WorkerError(f"recording failed: {value}")
        self.video_frames, self.writer_cpu_s = value

    def __enter__(self) -> RunRecording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
