"""The CAN bus from config, passed to python-can.

``interface`` is python-can's name: ``virtual`` (in-process mock bus), ``socketcan``
(``vcan0``, ``can0`` on a Linux host), ``remote`` (python-can-remote: a server on
127.0.0.1 shares one bus between processes, where the kernel has no SocketCAN).
"""

from __future__ import annotations

import logging
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass

import can

from ..net import is_loopback
from .errors import CanError

INTERFACES = ("virtual", "socketcan", "remote")


@dataclass(frozen=True)
class BusConfig:
    """``channel``: a name for virtual, a device for socketcan, ``ws://HOST:PORT/`` for
    remote. ``remote_server_channel`` is the virtual channel the remote server serves."""

    interface: str = "virtual"
    channel: str = "endoservo"
    bitrate: int = 1_000_000
    allow_non_loopback: bool = False

    def remote_address(self) -> tuple[str, int]:
        """Host and port of a remote channel, checked to be loopback unless allowed."""
        url = urllib.parse.urlparse(self.channel)
        try:
            port = url.port
        except ValueError:  # out of 0-65535, or not a number
            port = None
        if url.scheme not in ("ws", "wss") or not url.hostname or not port:
            raise CanError(f"remote channel {self.channel!r}: expected ws://HOST:PORT/ with "
                           "a port from 1 to 65535")
        host = url.hostname
        if not self.allow_non_loopback and not is_loopback(host):
            raise CanError(f"remote channel {self.channel!r}: host {host} is not a loopback "
                           "address; set can.allow_non_loopback = true to use it")
        return host, port


def open_bus(config: BusConfig, receive_own_messages: bool = False) -> can.BusABC:
    """A python-can bus for the config; CanError with the interface's own words on failure."""
    if config.interface not in INTERFACES:
        raise CanError(f"unknown CAN interface {config.interface!r}; expected one of "
                       f"{', '.join(INTERFACES)}")
    kwargs = {"interface": config.interface, "channel": config.channel}
    if config.interface == "remote":
        config.remote_address()
        kwargs["bitrate"] = config.bitrate
    elif config.interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
    else:
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        return can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError) as exc:
        raise CanError(f"cannot open CAN bus {config.interface}:{config.channel}: {exc}") \
            from None


def connect_network(bus: can.BusABC):
    """A canopen network on the bus, its receive thread polling every 50 ms so that it
    stops promptly (canopen's default is 1 s)."""
    import canopen

    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = 0.05
    return network.connect()


def disconnect_network(network) -> None:
    """Stop the network's receive thread and shut its bus down; a bus that has already
    failed (its server gone) is logged, not raised: the run's own outcome is what counts."""
    try:
        network.disconnect()
    except (can.CanError, OSError) as exc:
        logging.getLogger(__name__).warning("CAN bus shutdown: %s (the bus had failed)", exc)


def add_listener(network, listener: can.Listener) -> None:
    """Hand ``listener`` every frame the network receives: from its receive thread, or, on a
    bus that delivers frames itself (no notifier: the simulation's direct bus), with the
    network's own listeners."""
    if network.notifier is not None:
        network.notifier.add_listener(listener)
    else:
        network.listeners.append(listener)


class CanLog:
    """A candump-format log (python-can ``Logger``; ``.log`` = candump -L) of every frame on
    the bus, from a listening bus of its own so both directions are recorded."""

    def __init__(self, config: BusConfig, path) -> None:
        self.bus = open_bus(config)
        self.logger = can.Logger(str(path))
        self.notifier = can.Notifier(self.bus, [self.logger], timeout=0.05)

    def close(self) -> None:
        self.notifier.stop()
        self.logger.stop()
        self.bus.shutdown()

    def __enter__(self) -> CanLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemoteServer:
    """A python-can-remote server on a loopback address, in its own process.

    It serves one virtual bus to every client that connects; used where the kernel has no
    SocketCAN. ``with RemoteServer(config): ...`` starts it and stops it again.
    """

    def __init__(self, config: BusConfig, served_channel: str = "endoservo-remote") -> None:
        self.host, self.port = config.remote_address()
        self.served_channel = served_channel
        self.process: subprocess.Popen | None = None

    def start(self, timeout_s: float = 10.0) -> RemoteServer:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", self.served_channel,
             "-H", self.host, "-p", str(self.port)],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + timeout_s
        import socket

        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                err = (self.process.stderr.read() or "").strip().splitlines()
                raise CanError(f"CAN remote server on {self.host}:{self.port} exited: "
                               f"{err[-1] if err else 'no message'}")
            try:
                with socket.create_connection((self.host, self.port), timeout=0.2):
                    return self
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise CanError(f"CAN remote server on {self.host}:{self.port} did not start within "
                       f"{timeout_s:g} s")

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.process = None

    def __enter__(self) -> RemoteServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
