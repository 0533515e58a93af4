"""What the drive group knows of each node as it runs (`NodeState`, written by the bus's
receive thread under the group's lock), and one cycle's feedback (`Feedback`)."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import can
import numpy as np
from canopen.profiles.p402 import BaseNode402

from .cia402 import State
from .config import DriveSpec
from .errors import DriveFault

__all__ = ["Feedback", "NodeState"]


@dataclass(frozen=True, eq=False)
class Feedback:
    """One cycle's feedback, drives in the group's order.

    ``positions`` joint units (mm / rad), the last received value for a drive whose TPDO is
    missing (``fresh`` False); ``faults`` new this cycle; ``faulted`` the group's state.
    """

    cycle: int
    time_s: float
    positions: np.ndarray
    states: tuple[State | None, ...]
    fresh: np.ndarray
    faults: tuple[DriveFault, ...]
    faulted: bool


class NodeState:
    """Runtime state of one node; written by the notifier thread under the group's lock."""

    def __init__(self, spec: DriveSpec, node: BaseNode402) -> None:
        self.spec = spec
        self.node = node
        self.node_id = spec.node_id
        self.counts_per_unit = spec.counts_per_unit  # joint = counts / this (spec.to_joint)
        self.rpdo: tuple[int, struct.Struct] | None = None
        self.rpdo_message: can.Message | None = None
        self.tpdo: tuple[int, struct.Struct] | None = None
        self.controlword = 0
        self.target = 0
        self.position = 0
        self.statusword = 0
        self.state: State | None = None  # decoded with each TPDO
        self.mode = 0
        self.received = False
        self.ever_received = False
        self.missed_run = 0
        self.missed_total = 0
        self.last_heartbeat_s = math.nan
        self.in_fault = False
