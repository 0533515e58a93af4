"""The CAN bus from config, passed to python-can.

``interface`` is any name python-can knows (`INTERFACES`): ``virtual`` (in-process mock
bus), ``socketcan`` (``vcan0``, ``can0`` on a Linux host), ``pcan``, ``kvaser``, ``ixxat``,
…, ``remote`` (python-can-remote: a server on 127.0.0.1 shares one bus between processes),
``udp_multicast`` (python-can's CAN over UDP multicast between processes, no server), each
with its own options (``[can.options]``, passed to ``can.Bus`` as they are).

Only the loopback is reached unless ``allow_non_loopback``: a remote channel must name a
loopback host, a ``socketcand`` host must be one, and a ``udp_multicast`` bus (whose python-
can code would send on the default multicast interface, the LAN) is kept to 127.0.0.1: it
sends there and joins its group there only.
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import socket
import struct
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass

import can

from ..net import is_loopback
from .errors import CanError

INTERFACES = tuple(sorted(can.VALID_INTERFACES))  # python-can's names, its plugins' too
# set by their own keys, never by [can.options]
RESERVED_OPTIONS = ("interface", "channel", "bitrate", "receive_own_messages")


@dataclass(frozen=True)
class BusConfig:
    """``channel``: a name for virtual, a device for socketcan, ``ws://HOST:PORT/`` for
    remote. ``remote_server_channel`` is the virtual channel the remote server serves."""

    interface: str = "virtual"
    channel: str = "endoservo"
    bitrate: int = 1_000_000
    allow_non_loopback: bool = False
    options: tuple[tuple[str, object], ...] = ()  # the interface's own keyword arguments

    def network_problem(self) -> str | None:
        """Why this bus would reach beyond the loopback without ``allow_non_loopback``, or
        why its address is not one; None when it is fine."""
        options = dict(self.options)
        if self.interface == "remote":
            try:
                self.remote_address()
            except CanError as exc:
                return str(exc)
        elif self.interface == "udp_multicast":
            try:
                group = ipaddress.ip_address(self.channel)
            except ValueError:
                return f"udp_multicast channel {self.channel!r}: expected a multicast group " \
                       "address such as 239.74.163.2"
            if not group.is_multicast:
                return f"udp_multicast channel {self.channel}: not a multicast address"
            if group.version != 4 and not self.allow_non_loopback:
                return f"udp_multicast group {self.channel}: only an IPv4 group is kept to " \
                       "the loopback; set can.allow_non_loopback = true to use it"
        elif self.interface == "socketcand":
            host = str(options.get("host", ""))
            if not self.allow_non_loopback and not is_loopback(host):
                return f"socketcand host {host!r} is not a loopback address; set " \
                       "can.allow_non_loopback = true to use it"
        return None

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
    if (problem := config.network_problem()) is not None:
        raise CanError(problem)
    kwargs: dict = {"interface": config.interface, "channel": config.channel,
                    **dict(config.options)}
    if config.interface == "remote":
        kwargs["bitrate"] = config.bitrate
    elif config.interface != "udp_multicast":  # (which cannot receive its own)
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        bus = can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError, TypeError, ImportError) as exc:
        raise CanError(f"cannot open CAN bus {config.interface}:{config.channel}: {exc}") \
            from None
    if config.interface == "udp_multicast":
        if not config.allow_non_loopback:
            _keep_to_loopback(bus, config.channel)
        _drop_own_echoes(bus)
    return bus


class _OwnEchoes:
    """A udp_multicast bus's own datagrams, dropped where they come back to it.

    Every member of the group gets every datagram, its sender too (python-can's bus does not
    filter them: ``receive_own_messages`` is not implemented). The controller's own RPDOs and
    SYNC came back to its receive thread, each unpacked and dispatched for nothing, and that
    thread took the interpreter from the loop for them in the middle of its sends. The
    datagrams a bus sent (its bytes: each carries its own timestamp) are remembered, the last
    `KEEP`, and the first copy of each that comes back is dropped before it is unpacked."""

    KEEP = 256

    def __init__(self, multicast) -> None:
        self._send, self._recv = multicast.send, multicast.recv
        self._order: collections.deque[bytes] = collections.deque()
        self._sent: set[bytes] = set()
        self.dropped = 0
        multicast.send, multicast.recv = self.send, self.recv

    def send(self, data: bytes, timeout: float | None = None) -> None:
        if len(self._order) >= self.KEEP:
            self._sent.discard(self._order.popleft())
        self._order.append(data)
        self._sent.add(data)
        self._send(data, timeout)

    def recv(self, timeout: float | None = None):
        got = self._recv(timeout)
        if got is not None and got[0] in self._sent:
            self._sent.discard(got[0])
            self.dropped += 1
            return None  # python-can's recv waits on for the time left
        return got


def _drop_own_echoes(bus: can.BusABC) -> None:
    multicast = getattr(bus, "_multicast", None)
    if callable(getattr(multicast, "send", None)) and callable(getattr(multicast, "recv", None)):
        bus.own_echoes = _OwnEchoes(multicast)  # type: ignore[attr-defined]


def _keep_to_loopback(bus: can.BusABC, group: str) -> None:
    """Send a udp_multicast bus's frames on 127.0.0.1 and receive its group there only
    (python-can joins and sends on the default interface: the LAN)."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if not isinstance(sock, socket.socket) or sock.family != socket.AF_INET:
        bus.shutdown()
        raise CanError("udp_multicast: this python-can's bus cannot be kept to the loopback "
                       "(its socket is not where it was); set can.allow_non_loopback = true "
                       "to use it as it is")
    lo, g = socket.inet_aton("127.0.0.1"), socket.inet_aton(group)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP,
                        g + struct.pack("@I", socket.INADDR_ANY))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, g + lo)
    except OSError as exc:
        bus.shutdown()
        raise CanError(f"udp_multicast {group}: cannot keep it to the loopback: {exc}") \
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
