"""What every master-device command passes before it becomes a target, whatever carried it
(the UDP datagrams, the ROS 2 topics): an instrument's command is a tip target or a tip
velocity (C0, mm or mm/s), ordered by its sender's sequence number, with the deadman.

A command naming an unknown instrument, carrying NaN or infinity, or not newer than the
last one heard (``seq``) is dropped; a velocity with no target heard before is dropped; a
target outside the workspace box is clamped into it. Each case is counted in ``counters``
(the keys `UdpTeleop`'s docs list). Samples are stamped with the controller's clock at
reception, so their age is the controller's to judge.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from .base import TeleopSample

__all__ = ["CommandGate"]


class CommandGate:
    def __init__(self, workspace: dict[str, tuple[np.ndarray, np.ndarray]],
                 counters: Counter | None = None) -> None:
        """``workspace``: name -> (lower corner, upper corner) in C0, mm."""
        self.workspace = {n: (np.asarray(lo, float), np.asarray(hi, float))
                          for n, (lo, hi) in workspace.items()}
        self.counters: Counter = Counter() if counters is None else counters
        self.last: dict[str, TeleopSample] = {}
        self.deadman: dict[str, bool] = {}  # as `enable` last heard it, where it comes alone
        self._seq: dict[str, int] = {}

    def offer(self, t: float, name: str, seq: int, enable: bool, vector: np.ndarray,
              velocity: bool = False) -> TeleopSample | None:
        """The command ``vector`` (a target, or with ``velocity`` a velocity) of ``name``
        heard at ``t``: the sample it makes, or None when it is dropped (and counted)."""
        if name not in self.workspace:
            self.counters["unknown_instrument"] += 1
            return None
        if not np.all(np.isfinite(vector)):
            self.counters["non_finite"] += 1
            return None
        if seq <= self._seq.get(name, -1):
            self.counters["out_of_order"] += 1
            return None
        self._seq[name] = seq
        if velocity:  # a velocity command moves the last target
            last = self.last.get(name)
            if last is None:
                self.counters["velocity_without_target"] += 1
                return None
            vector = last.tip_mm + vector * max(0.0, t - last.time_s)
        lo, hi = self.workspace[name]
        clamped = np.clip(vector, lo, hi)
        if not np.array_equal(clamped, vector):
            self.counters["clamped"] += 1
        self.counters["accepted"] += 1
        sample = self.last[name] = TeleopSample(t, clamped, bool(enable))
        return sample

    def last_seq(self, name: str) -> int:
        """The sequence number last accepted for ``name`` (-1: none)."""
        return self._seq.get(name, -1)

    def enable(self, name: str, enable: bool) -> None:
        """The deadman alone (a topic of its own): held in ``deadman`` for the commands
        that follow, and given to the last target (which keeps its age)."""
        if name not in self.workspace:
            self.counters["unknown_instrument"] += 1
            return
        self.deadman[name] = bool(enable)
        last = self.last.get(name)
        if last is not None and last.enable != enable:
            self.last[name] = TeleopSample(last.time_s, last.tip_mm, bool(enable))
