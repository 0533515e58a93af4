"""Frames over TCP on loopback: the wire format and the receiving side.

Each frame is a 32-byte header, then the JPEG:

=======  =========  ===============================================================
offset   type       field
=======  =========  ===============================================================
0        4 bytes    magic ``ESCF``
4        uint32     version (1)
8        uint64     frame index
16       float64    capture time, the sender's ``time.monotonic()`` (same host)
24       uint32     JPEG length in bytes (at most 8 MiB)
28       uint32     reserved, 0
=======  =========  ===============================================================

little endian. The sender is ``drivers.sim.camera_stream.FrameServer``. A header that does
not parse, a length out of range or a JPEG that does not decode closes the stream with a
`CameraError` naming what was wrong: the receiver never guesses where the next frame begins.
Binding or connecting anywhere but loopback needs ``allow_non_loopback``: the capture time
is only meaningful on the same host's clock.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import struct

import cv2
import numpy as np

from .base import MAX_PIXELS, CameraError, CameraSource, Frame, image_size

__all__ = ["HEADER", "MAGIC", "MAX_JPEG", "StreamCamera", "encode_frame"]

MAGIC, VERSION = b"ESCF", 1
HEADER = struct.Struct("<4sIQdII")
MAX_JPEG = 8 << 20


def encode_frame(index: int, capture_s: float, jpeg: bytes) -> bytes:
    return HEADER.pack(MAGIC, VERSION, index, capture_s, len(jpeg), 0) + jpeg


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class StreamCamera(CameraSource):
    def __init__(self, host: str, port: int, connect_timeout_s: float = 5.0,
                 allow_non_loopback: bool = False) -> None:
        super().__init__()
        if not allow_non_loopback and not is_loopback(host):
            raise CameraError(f"stream://{host}:{port}: not a loopback address (capture "
                              "times are only comparable on one host)")
        self.host, self.port = host, port
        try:
            self._sock = socket.create_connection((host, port), timeout=connect_timeout_s)
        except OSError as exc:
            raise CameraError(f"{self.describe()}: cannot connect ({exc})") from None
        self._sock.setblocking(False)
        self._buf = bytearray()
        self.dropped = 0

    def describe(self) -> str:
        return f"stream://{self.host}:{self.port}"

    def _fill(self, n: int, timeout_s: float) -> bool:
        """At least ``n`` bytes buffered within ``timeout_s``."""
        while len(self._buf) < n:
            ready, _, _ = select.select([self._sock], [], [], timeout_s)
            if not ready:
                return False
            try:
                chunk = self._sock.recv(1 << 20)
            except BlockingIOError:
                continue
            except OSError as exc:
                raise CameraError(f"{self.describe()}: {exc}") from None
            if not chunk:
                raise CameraError(f"{self.describe()}: the sender closed the stream")
            self._buf += chunk
        return True

    def _read(self, timeout_s: float) -> Frame | None:
        if not self._fill(HEADER.size, timeout_s):
            return None
        magic, version, index, capture_s, length, _ = HEADER.unpack_from(self._buf)
        if magic != MAGIC or version != VERSION:
            raise CameraError(f"{self.describe()}: not an endoservo frame stream (header "
                              f"{bytes(self._buf[:8]).hex()})")
        if not 0 < length <= MAX_JPEG or not np.isfinite(capture_s):
            raise CameraError(f"{self.describe()}: frame {index}: length {length} or capture "
                              f"time {capture_s} out of range")
        # the rest of a frame whose header has come follows at once: wait for it
        try:
            complete = self._fill(HEADER.size + length, max(timeout_s, 1.0))
        except CameraError as exc:
            raise CameraError(f"{self.describe()}: frame {index} cut short ({exc})") from None
        if not complete:
            raise CameraError(f"{self.describe()}: frame {index} cut short")
        jpeg = bytes(self._buf[HEADER.size:HEADER.size + length])
        del self._buf[:HEADER.size + length]
        size = image_size(jpeg)
        if size is not None and not 0 < size[0] * size[1] <= MAX_PIXELS:
            raise CameraError(f"{self.describe()}: frame {index} claims {size[0]}x{size[1]} "
                              "pixels, past what is decoded")
        image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"{self.describe()}: frame {index} is not a readable JPEG")
        return Frame(image, float(capture_s), int(index))

    def latest(self, timeout_s: float = 0.5) -> Frame | None:
        """The newest frame buffered (older ones dropped and counted), waiting up to
        ``timeout_s`` for one: a slow consumer works on the present, not on a backlog."""
        frame = self.read(timeout_s)
        while frame is not None:
            newer = self.read(0.0)
            if newer is None:
                break
            self.dropped += 1
            frame = newer
        return frame

    def close(self) -> None:
        try:
            self._sock.close()
        finally:
            super().close()
