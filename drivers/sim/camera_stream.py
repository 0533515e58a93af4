"""The sending side of ``stream://``: frames to one receiver over TCP on loopback.

`FrameServer` listens, accepts a receiver (a new one replaces the old), and sends each
frame in the wire format of `drivers.camera.stream`. A receiver that cannot keep up loses
frames, counted, rather than making the sender wait: the camera runs at its own rate, as a
real one does.
"""

from __future__ import annotations

import select
import socket

from drivers.camera.stream import encode_frame, is_loopback

__all__ = ["FrameServer"]


class FrameServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0,
                 allow_non_loopback: bool = False) -> None:
        if not allow_non_loopback and not is_loopback(host):
            raise ValueError(f"{host}: the frame server binds to loopback only")
        self._listen = socket.create_server((host, port))
        self._listen.setblocking(False)
        self.address = self._listen.getsockname()[:2]
        self._client: socket.socket | None = None
        self.sent = self.dropped = 0

    def _accept(self) -> None:
        ready, _, _ = select.select([self._listen], [], [], 0)
        if ready:
            client, _ = self._listen.accept()
            if self._client is not None:
                self._client.close()
            client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            client.settimeout(0.25)
            self._client = client

    @property
    def connected(self) -> bool:
        self._accept()
        return self._client is not None

    def send(self, index: int, capture_s: float, jpeg: bytes) -> bool:
        """Send one frame; False (and counted) when there is no receiver or it is too slow."""
        if not self.connected:
            self.dropped += 1
            return False
        _, writable, _ = select.select([], [self._client], [], 0)
        if not writable:
            self.dropped += 1
            return False
        try:
            self._client.sendall(encode_frame(index, capture_s, jpeg))
        except OSError:
            self._client.close()
            self._client = None
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
        self._listen.close()
