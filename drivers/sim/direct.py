"""A synchronous in-process CAN bus for lockstep simulation.

python-can's ``virtual`` bus hands every frame to a receiving thread per peer: a SYNC and the
TPDOs it triggers cross threads four times per cycle. Here ``send`` delivers the frame to
every other bus on the channel by calling its listeners directly, in the sender's thread:
a simulated drive answers a SYNC before ``send`` returns, an SDO answer is queued before the
client waits for it. Same frames, same order, no threads: deterministic and several times
faster. A frame sent while its receiver is still handling one is queued and delivered right
after, so callbacks never nest on one bus.

A receiver gets the sender's frame itself, never to keep or change, where it says it only
reads: canopen's own listener (its network is notified with a copy of the data, as that
listener would do it), and a listener with a ``frame(msg, channel)`` method. Any other
listener gets a copy of the frame, received (``is_rx``) on the channel.

Each bus adds the time its ``send`` spends in the peers' hands (their listeners, and what
they send back meanwhile) to ``peer_s``: on a real interface that work is another node's,
so a sender timing its own share of a cycle takes it out (`DriveGroup.last_cost_s`).
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import can
from canopen.network import MessageListener

from drivers.can.protocols import FrameReader

__all__ = ["DirectBus", "copy_frame", "monitor", "unmonitor"]

_channels: dict[str, list[DirectBus]] = collections.defaultdict(list)
_monitors: dict[str, list] = collections.defaultdict(list)
_lock = threading.RLock()
_reader_types: dict[type, bool] = {}  # listener type: is it a `FrameReader`
logger = logging.getLogger(__name__)


_new_message = can.Message.__new__


def copy_frame(msg: can.Message, channel: str) -> can.Message:
    """A receiver's own copy of a frame sent on ``channel`` (received: ``is_rx``). Made
    field by field: ``can.Message()`` would check again what its sender's constructor
    checked: 0.75 us more for each of the 13 frames of a cycle."""
    copy = _new_message(can.Message)
    copy.timestamp = msg.timestamp
    copy.arbitration_id = msg.arbitration_id
    copy.is_extended_id = msg.is_extended_id
    copy.is_remote_frame = msg.is_remote_frame
    copy.is_error_frame = msg.is_error_frame
    copy.channel = channel
    copy.dlc = msg.dlc
    copy.data = bytearray(msg.data)
    copy.is_fd = msg.is_fd
    copy.is_rx = True
    copy.bitrate_switch = msg.bitrate_switch
    copy.error_state_indicator = msg.error_state_indicator
    return copy


def monitor(channel: str, listener: can.Listener):
    """Give ``listener`` every frame sent on ``channel``, in the sender's thread, before its
    peers get it: a passive listener (a CAN log). One with a ``frame(msg, channel)`` method
    gets the sender's frame itself (to read, never to keep or change); any other gets its
    own copy. Returns what `unmonitor` takes."""
    callback = listener.frame if isinstance(listener, FrameReader) else (
        lambda msg, ch: listener.on_message_received(copy_frame(msg, ch)))
    with _lock:
        _monitors[channel].append(callback)
    return callback


def unmonitor(channel: str, callback) -> None:
    with _lock:
        if callback in _monitors[channel]:
            _monitors[channel].remove(callback)


class DirectBus(can.BusABC):
    """``DirectBus(channel)``; attach the canopen network's listeners with `listen`."""

    def __init__(self, channel: str = "direct", **kwargs) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"direct bus {channel}"
        self._channel = channel
        self.listeners: list = []
        self._pending: collections.deque = collections.deque()
        self._delivering = False
        self.peer_s = 0.0  # time spent in the peers' hands during this bus's sends
        self._monitors = _monitors[channel]  # the channel's own list, changed in place
        self._peers: tuple[DirectBus, ...] = ()
        with _lock:
            _channels[channel].append(self)
            _meet(channel)

    def listen(self, listeners: list) -> None:
        """Deliver received frames to these (a canopen ``Network.listeners`` list)."""
        self.listeners = listeners

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        channel = self._channel
        with _lock:
            for callback in self._monitors:
                callback(msg, channel)
            t0 = time.perf_counter()
            for bus in self._peers:  # made anew when a bus joins or leaves: a callback may
                bus._receive(msg, channel)  # shut one down meanwhile
            self.peer_s += time.perf_counter() - t0

    def _receive(self, msg: can.Message, channel: str) -> None:
        if self._delivering:  # the outer delivery drains it; the sender may change its own
            self._pending.append(copy_frame(msg, channel))
            return
        self._delivering = True
        try:
            self._deliver(msg, channel)
            while self._pending:
                self._deliver(self._pending.popleft(), channel)
        finally:
            self._delivering = False

    def _deliver(self, msg: can.Message, channel: str) -> None:
        copy = None
        for listener in list(self.listeners):
            if type(listener) is MessageListener:  # what it does, without a frame of its own
                if msg.is_error_frame or msg.is_remote_frame:
                    continue
                try:
                    listener.network.notify(msg.arbitration_id, bytearray(msg.data),
                                            msg.timestamp)
                except Exception:  # as canopen's: a callback's failure is not the bus's
                    logger.exception("%s: a subscriber failed on frame 0x%X",
                                     self.channel_info, msg.arbitration_id)
                continue
            kind = type(listener)
            reads = _reader_types.get(kind)
            if reads is None:  # the protocol's check, once per type (13 frames a cycle)
                reads = _reader_types[kind] = isinstance(listener, FrameReader)
            if reads:
                listener.frame(msg, channel)
                continue
            if copy is None:
                copy = copy_frame(msg, channel)
            listener.on_message_received(copy)

    def _recv_internal(self, timeout):
        return None, False  # frames arrive by `send` of a peer, never by polling

    def shutdown(self) -> None:
        with _lock:
            if self in _channels[self._channel]:
                _channels[self._channel].remove(self)
                _meet(self._channel)
            self._peers = ()
        super().shutdown()


def _meet(channel: str) -> None:
    """Each bus on ``channel`` told the others (under `_lock`)."""
    buses = _channels[channel]
    for bus in buses:
        bus._peers = tuple(b for b in buses if b is not bus)
