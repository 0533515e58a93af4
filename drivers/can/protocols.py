"""What a bus or a listener may offer beyond python-can's interfaces, declared.

`TimesPeers`: a bus that runs its peers inside ``send`` (the simulation's direct bus) says
how long they took, so that a sender timing its own share of a cycle takes that out
(`DriveGroup.last_cost_s`). `FrameReader`: a listener that only reads the frames it is
given gets the sender's frame itself, with its channel, instead of a copy of it (a CAN log).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import can

__all__ = ["FrameReader", "TimesPeers"]


@runtime_checkable
class TimesPeers(Protocol):
    peer_s: float  # seconds spent in the peers' hands during this bus's sends, so far


@runtime_checkable
class FrameReader(Protocol):
    def frame(self, msg: can.Message, channel: str | None) -> None:
        """``msg`` as sent on ``channel``: to read, never to keep or change."""
