"""The hardware-in-the-loop pair the cross-process benchmarks start: a bus on 127.0.0.1
over one of the cross-process transports, and ``drives-sim`` on it in another process."""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from drivers.can.bus import BusConfig, RemoteServer
from servo.config import Config, format_config

__all__ = ["MULTICAST_GROUP", "TRANSPORTS", "Pair", "drives_sim", "free_port",
           "loopback_bus"]

MULTICAST_GROUP = "239.74.163.2"
TRANSPORTS = ("remote", "udp_multicast")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_bus(transport: str, bitrate: int) -> BusConfig:
    """A fresh bus on 127.0.0.1: python-can-remote on a free port, or udp_multicast on a
    free port of `MULTICAST_GROUP`."""
    if transport == "remote":
        return BusConfig("remote", f"ws://127.0.0.1:{free_port()}/", bitrate)
    if transport == "udp_multicast":
        return BusConfig("udp_multicast", MULTICAST_GROUP, bitrate,
                         options=(("port", free_port()),))
    raise ValueError(f"transport {transport!r}: expected one of {TRANSPORTS}")


@dataclass
class Pair:
    """``path``: the config written for both sides; ``drives``: drives-sim's process;
    ``server``: the remote server (None for udp_multicast); ``first_line``: what drives-sim
    printed when it was up (its camera's address with ``--camera-port``)."""

    path: Path
    drives: subprocess.Popen
    server: RemoteServer | None
    first_line: str


@contextlib.contextmanager
def drives_sim(config: Config, transport: str, camera: bool = False,
               truth: Path | None = None) -> Iterator[Pair]:
    """``config`` on a fresh `loopback_bus`, written to a temporary file (``Pair.path``,
    for ``run`` too), the remote server started when the transport needs one, and
    drives-sim running on it (streaming its camera with ``camera``, each frame's true tips
    written to ``truth``); all stopped on leaving."""
    config = dataclasses.replace(config, bus=loopback_bus(transport, config.bus.bitrate))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hil.toml"
        path.write_text(format_config(config))
        server = RemoteServer(config.bus).start() if transport == "remote" else None
        drives = subprocess.Popen([sys.executable, "-m", "servo.app.cli", "drives-sim",
                                   "--config", str(path),
                                   *(["--camera-port", "0"] if camera else []),
                                   *(["--truth", str(truth)] if camera and truth else [])],
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                  text=True)
        try:
            assert drives.stdout is not None  # stdout=PIPE
            line = drives.stdout.readline()
            if not line.startswith("drives-sim:"):
                raise RuntimeError(f"drives-sim did not start: {line!r}")
            yield Pair(path, drives, server, line)
        finally:
            if drives.poll() is None:
                drives.terminate()
                try:
                    drives.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    drives.kill()
                    drives.wait()
            if server is not None:
                server.stop()
