"""The camera seam: ``read(timeout_s)`` gives the next `Frame` or None.

A frame carries its capture time on the host's monotonic clock (``time.monotonic``, the
clock of `servo.clock.RealClock`), so the servo can compare an estimate with the motors at
the moment the image was taken. A source that cannot go on (the device gone, the stream
closed or malformed) raises `CameraError` with the reason; a frame that simply has not come
yet is None, and the supervisor holds once the estimates grow old.
"""

from __future__ import annotations

import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

__all__ = ["MAX_PIXELS", "CameraError", "CameraSource", "Frame", "image_size", "open_camera"]

MAX_PIXELS = 8192 * 8192  # an image past this is refused before it is decoded


class CameraError(RuntimeError):
    """A camera source that cannot deliver any more frames; the message says why."""


def image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the start of a PNG or a JPEG, without decoding it; None when the
    bytes do not say (another format, a broken header: the decoder judges). A decoder
    allocates what the header claims: 30000 x 30000 is 2.7 GB before a pixel is read."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        width, height = struct.unpack_from(">II", data, 16)
        return width, height
    if data[:2] != b"\xff\xd8":
        return None
    at = 2
    while at + 4 <= len(data):  # the JPEG's markers, up to the frame header (SOFn)
        if data[at] != 0xFF:
            return None
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        (length,) = struct.unpack_from(">H", data, at + 2)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if at + 9 > len(data):
                return None
            height, width = struct.unpack_from(">HH", data, at + 5)
            return width, height
        at += 2 + length
    return None


@dataclass(frozen=True, eq=False)
class Frame:
    """``image`` (H, W, 3) uint8 BGR; ``capture_s`` monotonic seconds; ``index`` as the
    source counts its frames."""

    image: np.ndarray
    capture_s: float
    index: int


class CameraSource(ABC):
    """``with open_camera(spec) as cam: frame = cam.read(0.5)``."""

    def __init__(self) -> None:
        self.frames = 0
        self.closed = False

    def read(self, timeout_s: float = 0.5) -> Frame | None:
        """The next frame, or None when none came within ``timeout_s``."""
        if self.closed:
            raise CameraError(f"{self.describe()}: read after close")
        frame = self._read(timeout_s)
        if frame is not None:
            self.frames += 1
        return frame

    @abstractmethod
    def _read(self, timeout_s: float) -> Frame | None: ...

    @abstractmethod
    def describe(self) -> str: ...

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> CameraSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_camera(spec: str, latency_s: float = 0.0, allow_non_loopback: bool = False
                ) -> CameraSource:
    """A source from its spec: ``stream://HOST:PORT`` (frames over TCP), ``device:N`` (an
    OpenCV capture device), or a path (a video file or an image folder). ``latency_s``: for
    devices and files, how long before the read the image was taken."""
    if spec.startswith("stream://"):
        from .stream import StreamCamera

        host, _, port = spec[len("stream://"):].rpartition(":")
        if not host or not port.isdigit():
            raise CameraError(f"camera {spec!r}: expected stream://HOST:PORT")
        return StreamCamera(host, int(port), allow_non_loopback=allow_non_loopback)
    from .opencv import OpenCvCamera

    if spec.startswith("device:"):
        index = spec[len("device:"):]
        if not index.isdigit():
            raise CameraError(f"camera {spec!r}: expected device:N (an OpenCV device index)")
        return OpenCvCamera(int(index), latency_s)
    return OpenCvCamera(spec, latency_s)
