"""The recording's writer process: the run's batches in, ``telemetry.mcap``, ``can.log``
and ``annotated.mp4`` out (see `recording` for why it is a process of its own)."""

from __future__ import annotations

import contextlib
import pickle
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .candump import FrameLog
from .records import Annotated, CanFrames, Channel, Close, Cycle, Estimate, Event, Image, State

__all__ = ["RELEASE", "serve"]

RELEASE = b"release"  # on the pipe: write what is held (a batch is a pickle: b"\x80...")


def serve(conn, status, out_dir: str, names: list[str], config_text: str, metadata: dict,
          fps: float, start_ns: int, hold: bool, hold_max_bytes: int,
          can_log: str = "can.log", live_port: int | None = None,
          exits: dict[str, list] | None = None) -> None:
    """The writer process: batches in, files out, until `Close` (or the run is gone). When
    ``hold``, the batches are kept as they came until the release (or the pipe's end, or
    ``hold_max_bytes``), then written in order."""
    from servo.realtime import behind_the_loop

    behind_the_loop()
    writer = None
    try:
        writer = _Writer(Path(out_dir), names, config_text, metadata, fps, start_ns, can_log,
                         live_port, exits)
        cpu0 = time.process_time()  # the writing's own, after the start-up
        status.send(("ready", None))
        for data in _batches(conn, hold, hold_max_bytes):
            for item in pickle.loads(data):
                handle = writer.handlers.get(type(item))
                if handle is None:
                    raise ValueError(f"unknown record {type(item).__name__}")
                handle(item)
                if writer.closed:
                    status.send(("closed", (writer.frames, time.process_time() - cpu0)))
                    return
    except BaseException:  # noqa: BLE001 - every failure goes back to the run
        with contextlib.suppress(OSError):
            status.send(("error", traceback.format_exc(limit=4).strip().splitlines()[-1]))
    finally:
        if writer is not None:
            writer.close(strict=False)


def _batches(conn, hold: bool, hold_max_bytes: int):
    """The pickled batches from the run as they come; while ``hold``, kept until the
    release, the pipe's end or ``hold_max_bytes`` of them, then given in order."""
    held: list[bytes] = []
    held_bytes = 0
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:  # the run's process went away: the files from what came
            yield from held
            return
        if data == RELEASE or (hold and held_bytes + len(data) > hold_max_bytes):
            hold = False
            yield from held
            held, held_bytes = [], 0
            if data == RELEASE:
                continue
        if hold:
            held.append(data)
            held_bytes += len(data)
        else:
            yield data


class _Writer:
    """The files of a recording, one handler per kind of record."""

    def __init__(self, out: Path, names: list[str], config_text: str, metadata: dict,
                 fps: float, start_ns: int, can_log: str = "can.log",
                 live_port: int | None = None, exits: dict[str, list] | None = None) -> None:
        from servo.record.telemetry import Recorder

        self.out, self.fps, self.can_log = out, fps, can_log
        live = None
        if live_port is not None:
            from servo.record.live import LiveView

            live = LiveView(live_port)
            print(f"live: Foxglove on {live.url}", flush=True)
        self.mcap: Recorder | None = Recorder(out / "telemetry.mcap", names, config_text,
                                              metadata, start_ns=start_ns, live=live,
                                              exits=exits)
        self.log: FrameLog | None = None
        self.video: Any = None  # cv2.VideoWriter, at the first annotated frame
        self.channel: str | None = None
        self.frames = 0  # of the video
        self.closed = False
        self.handlers: dict[type, Callable[[Any], None]] = {
            Cycle: self.cycle, State: self.state, Event: self.event, Image: self.image,
            Estimate: self.estimate, Annotated: self.annotated, Channel: self.on_channel,
            CanFrames: self.can_frames, Close: self.close}

    @property
    def _mcap(self):
        if self.mcap is None:
            raise ValueError("a record after the recording was closed")
        return self.mcap

    def cycle(self, r: Cycle) -> None:
        self._mcap.cycle(r.t_s, np.array(r.demand), np.array(r.actual), r.targets,
                         r.true_tips)

    def state(self, r: State) -> None:
        self._mcap.state(r.t_s, r.i, r.state, r.why)

    def event(self, r: Event) -> None:
        self._mcap.event(r.t_s, r.level, r.name, r.text)

    def image(self, r: Image) -> None:
        self._mcap.image_jpeg(r.t_s, r.jpeg, r.annotated)

    def estimate(self, r: Estimate) -> None:
        self._mcap.estimate_fields(*r)

    def on_channel(self, r: Channel) -> None:
        self.channel = r.name

    def can_frames(self, r: CanFrames) -> None:
        if self.log is None:  # a run that records no frames writes no log
            self.log = FrameLog(self.out / self.can_log)
        self.log.write(r.data, self.channel)

    def annotated(self, r: Annotated) -> None:
        import cv2

        self._mcap.image_jpeg(r.t_s, r.jpeg, annotated=True)
        view = cv2.imdecode(np.frombuffer(r.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if view is None:
            raise ValueError(f"annotated frame {self.frames} at {r.t_s:.3f} s is not a JPEG")
        if self.video is None:
            h, w = view.shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*"mp4v")
            self.video = cv2.VideoWriter(str(self.out / "annotated.mp4"), fourcc, self.fps,
                                         (w, h))
            if not self.video.isOpened():
                raise OSError(f"cannot write {self.out / 'annotated.mp4'} (mp4v)")
        self.video.write(view)
        self.frames += 1

    def close(self, _: Close | None = None, strict: bool = True) -> None:
        """Finish every file: at `Close` a failure is the run's to hear (``strict``); after
        a failure, or when the run is gone, what can be finished is."""
        closers = [f for f in (self.mcap and self.mcap.close, self.log and self.log.close,
                               self.video and self.video.release) if f]
        self.mcap = self.log = self.video = None
        for closer in closers:
            if strict:
                closer()
            else:
                with contextlib.suppress(Exception):
                    closer()
        self.closed = True
