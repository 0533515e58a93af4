"""Exceptions and fault records of the CAN layer.

::

    CanError                 anything the CAN layer refuses or cannot do
     +-- DriveSetupError     a drive that cannot be brought up: no answer, wrong object
     |                       dictionary, refuses CSP; names the node and the object
     +-- SetpointRefused     a setpoint outside the joint limits, refused before the bus

A fault during operation is not an exception but a `DriveFault` value in the cycle's
feedback: the group quick-stops on the next cycle and waits for an explicit reset.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class CanError(Exception):
    """Base of the CAN layer's exceptions."""


class DriveSetupError(CanError):
    """A drive could not be configured or enabled; nothing was enabled."""


class SetpointRefused(CanError, ValueError):
    """A joint setpoint outside its limits; nothing was sent."""


class FaultKind(enum.Enum):
    EMCY = "emergency message"
    DRIVE_FAULT = "drive reports FAULT"
    HEARTBEAT_LOST = "heartbeat lost"
    FEEDBACK_MISSING = "feedback TPDOs missing"
    BUS_ERROR = "CAN error frame"
    BUS_OFF = "CAN bus off"
    BUS_FAILED = "CAN interface failed"
    MODE_CHANGED = "drive left cyclic synchronous position"


@dataclass(frozen=True)
class DriveFault:
    """One fault: what, which node (0 = the bus), when (controller clock, s), details."""

    kind: FaultKind
    node_id: int
    time_s: float
    detail: str

    def __str__(self) -> str:
        who = "bus" if self.node_id == 0 else f"node {self.node_id}"
        return f"{who}: {self.kind.value}: {self.detail} (t = {self.time_s:.3f} s)"
