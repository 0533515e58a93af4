"""A synchronous in-process CAN bus for lockstep simulation.

python-can's ``virtual`` bus hands every frame to a receiving thread per peer: a SYNC and the
TPDOs it triggers cross threads four times per cycle. Here ``send`` delivers the frame to
every other bus on the channel by calling its listeners directly, in the sender's thread:
a simulated drive answers a SYNC before ``send`` returns, an SDO answer is queued before the
client waits for it. Same frames, same order, no threads: deterministic and several times
faster. A frame sent while its receiver is still handling one is queued and delivered right
after, so callbacks never nest on one bus.

Each bus adds the time its ``send`` spends in the peers' hands (their listeners, and what
they send back meanwhile) to ``peer_s``: on a real interface that work is another node's,
so a sender timing its own share of a cycle takes it out (`DriveGroup.last_cost_s`).
"""

from __future__ import annotations

import collections
import threading
import time

import can

__all__ = ["DirectBus", "copy_frame", "monitor", "unmonitor"]

_channels: dict[str, list[DirectBus]] = collections.defaultdict(list)
_monitors: dict[str, list] = collections.defaultdict(list)
_lock = threading.RLock()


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
    callback = getattr(listener, "frame", None) or (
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
        with _lock:
            _channels[channel].append(self)

    def listen(self, listeners: list) -> None:
        """Deliver received frames to these (a canopen ``Network.listeners`` list)."""
        self.listeners = listeners

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        with _lock:
            for callback in _monitors[self._channel]:
                callback(msg, self._channel)
            t0 = time.perf_counter()
            for bus in tuple(_channels[self._channel]):  # a callback may shut a bus down
                if bus is self:
                    continue
                bus._receive(copy_frame(msg, self._channel))
            self.peer_s += time.perf_counter() - t0

    def _receive(self, msg: can.Message) -> None:
        self._pending.append(msg)
        if self._delivering:
            return  # the outer delivery drains it
        self._delivering = True
        try:
            while self._pending:
                frame = self._pending.popleft()
                for listener in list(self.listeners):
                    listener.on_message_received(frame)
        finally:
            self._delivering = False

    def _recv_internal(self, timeout):
        return None, False  # frames arrive by `send` of a peer, never by polling

    def shutdown(self) -> None:
        with _lock:
            if self in _channels[self._channel]:
                _channels[self._channel].remove(self)
        super().shutdown()
