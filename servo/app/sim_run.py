"""What one simulated run gives back: its per-cycle log, the estimates and the counts."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

__all__ = ["EstimateRow", "SimLog", "SimRun"]


class EstimateRow(NamedTuple):
    """One instrument's estimate of one frame, beside the truth of that frame (mm, C0)."""

    capture_s: float
    instrument: int
    valid: bool
    tip: np.ndarray
    true_tip: np.ndarray
    cov_tip: np.ndarray  # the estimate's reported covariance (3, 3), mm^2


@dataclass
class SimLog:
    """Per cycle (first axis), instrument (second) and joint or axis (third): the tip target
    and the true tip (mm, C0), the setpoint and the motor position (joint units), the
    supervisor's state (its index in `ServoState`), the true joints and the tracker's
    prior (`Station.predicted`)."""

    t: np.ndarray
    target: np.ndarray
    true: np.ndarray
    setpoint: np.ndarray
    motor: np.ndarray
    state: np.ndarray
    true_q: np.ndarray
    prior: np.ndarray

    @classmethod
    def zeros(cls, cycles: int, instruments: int) -> SimLog:
        rows = (cycles, instruments, 3)
        return cls(t=np.zeros(cycles), target=np.zeros(rows), true=np.zeros(rows),
                   setpoint=np.zeros(rows), motor=np.zeros(rows),
                   state=np.zeros(rows[:2], int), true_q=np.zeros(rows),
                   prior=np.zeros(rows))

    def head(self, cycles: int) -> SimLog:
        """The first ``cycles`` cycles."""
        return SimLog(**{f.name: getattr(self, f.name)[:cycles]
                         for f in dataclasses.fields(self)})


@dataclass
class SimRun:
    """One run of `sim.run_once`. ``can``: frames sent and received, the bus load, error
    frames; ``teleop``: the source's counters; ``scripts``: the targets as scripts (a UDP
    run's as received)."""

    log: SimLog
    estimates: list[EstimateRow]
    estimator_latency_s: list[float]
    stats: Any  # the loop's `LoopStats`
    wall_s: float
    sim_s: float
    faults: list
    names: list[str]
    controllers: list
    realtime: bool
    teleop: dict
    camera: str
    script: str
    can: dict
    scripts: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)  # instrument -> its last `LearntModel`
