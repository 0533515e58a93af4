"""Master-device input over UDP: JSON datagrams on a loopback socket.

One datagram per command::

    {"seq": 812, "time": 12.504, "instrument": "left", "tip_mm": [1.0, 5.5, 34.0],
     "enable": true}

or ``"tip_velocity_mm_s": [vx, vy, vz]`` instead of ``tip_mm`` (integrated from the last
target). Nothing a sender does can crash the loop: a datagram that is not JSON (nested past
the parser's depth too), lacks a field, carries NaN or infinity (or a number too large for a
float), names an unknown instrument or arrives out of order (``seq`` not above the last one)
is dropped; so is one that fails in a way no check foresaw (``rejected_by_error``, the first
logged); a target outside the workspace box is clamped into it; more datagrams than
``max_per_poll`` in one poll are dropped as a flood. Each case is counted in
``counters``. Samples are stamped with the controller's clock at reception, so their age is
the controller's to judge. The socket binds a loopback address unless ``allow_non_loopback``.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import socket
from collections import Counter

import numpy as np

from ..net import is_loopback
from .base import TeleopError, TeleopSample, TeleopSource, workspace_around
from .gate import CommandGate

__all__ = ["UdpTeleop"]

log = logging.getLogger(__name__)


class UdpTeleop(TeleopSource):
    def __init__(self, instruments: dict[str, tuple[np.ndarray, np.ndarray]],
                 host: str = "127.0.0.1", port: int = 0, allow_non_loopback: bool = False,
                 max_per_poll: int = 64) -> None:
        """``instruments``: name -> (workspace lower corner, upper corner) in C0, mm."""
        if not allow_non_loopback and not is_loopback(host):
            raise TeleopError(f"teleop host {host!r} is not a loopback address; binding it "
                              "needs allow_non_loopback")
        if not 0 <= port <= 65535:
            raise TeleopError(f"teleop port {port}: expected 0 (any free one) to 65535")
        self._gate = CommandGate(instruments)
        self.workspace = self._gate.workspace
        self.max_per_poll = max_per_poll
        self.counters: Counter = self._gate.counters
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        try:
            self._sock.bind((host, port))
        except OSError as exc:
            self._sock.close()
            why = f"port {port} is in use" if exc.errno == errno.EADDRINUSE else \
                (exc.strerror or str(exc))
            raise TeleopError(f"teleop udp://{host}:{port}: {why}") from None
        self.address = self._sock.getsockname()

    @classmethod
    def around(cls, homes: dict[str, np.ndarray], half_width_mm: float, host: str = "127.0.0.1",
               port: int = 0) -> UdpTeleop:
        """Targets clamped to a cube of ``half_width_mm`` around each instrument's home tip."""
        return cls(workspace_around(homes, half_width_mm), host, port)

    def close(self) -> None:
        self._sock.close()

    def poll(self, t: float) -> dict[str, TeleopSample]:
        for k in range(self.max_per_poll + 1):
            try:
                data = self._sock.recv(2048)
            except BlockingIOError:
                break
            if k == self.max_per_poll:  # more than one poll's worth: a flood
                self.counters["flood"] += 1 + self._drain()
                break
            try:
                self._accept(data, t)
            except Exception:  # noqa: BLE001 - a datagram no check foresaw: dropped, counted
                self.counters["rejected_by_error"] += 1
                if self.counters["rejected_by_error"] == 1:
                    log.exception("teleop: a datagram failed its checks (dropped; the next "
                                  "ones are counted, not logged)")
        return dict(self._gate.last)

    def _drain(self) -> int:
        n = 0
        while True:
            try:
                self._sock.recv(2048)
                n += 1
            except BlockingIOError:
                return n

    def _accept(self, data: bytes, t: float) -> None:
        try:
            msg = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
            # RecursionError: nesting deeper than the parser goes ("[[[[...")
            self.counters["malformed"] += 1
            return
        if not isinstance(msg, dict):
            self.counters["malformed"] += 1
            return
        name = msg.get("instrument")
        seq = msg.get("seq")
        enable = msg.get("enable", False)
        tip = msg.get("tip_mm")
        velocity = msg.get("tip_velocity_mm_s")
        if not (isinstance(name, str) and isinstance(seq, int) and not isinstance(seq, bool)
                and isinstance(enable, bool) and (tip is None) != (velocity is None)):
            self.counters["malformed"] += 1
            return
        if name not in self.workspace:  # said before a malformed vector, as it always was
            self.counters["unknown_instrument"] += 1
            return
        vector = _vector(tip if tip is not None else velocity)
        if vector is None:
            self.counters["malformed"] += 1
            return
        self._gate.offer(t, name, seq, enable, vector, velocity=tip is None)


def _vector(value) -> np.ndarray | None:
    """Three numbers as floats (NaN for a non-finite one); None for anything else,
    an integer too large for a float among them."""
    if not (isinstance(value, list) and len(value) == 3 and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        return None
    try:
        floats = [float(v) for v in value]
    except OverflowError:  # an integer literal of hundreds of digits
        return None
    return np.array([v if math.isfinite(v) else math.nan for v in floats])
