"""Transmission from the motors to the instrument: what makes the tip miss.

Per joint, in joint units (mm, rad), from the motor-side joint value u (the motor position
divided by the drive's counts per unit) to the true joint value q:

- backlash: a dead band of width ``b`` (the play operator: the output moves only when the
  input pushes against one side of the band);
- tendon elasticity and friction (bending, and optionally the others): the output follows
  with a first-order lag ``time_constant_s`` and sticks while the tension difference stays
  inside the friction band ``friction``, so bending lags and shows hysteresis;
- slow drift: a constant rate added to the output (cable creep), off by default.

Exact per step (exponential integration over one SYNC period); deterministic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class JointTransmission:
    """Backlash width, lag, friction band in joint units; drift per second."""

    backlash: float
    time_constant_s: float = 0.0
    friction: float = 0.0
    drift_per_s: float = 0.0


class TransmissionState:
    """One joint's transmission: ``update(u, dt) -> q``."""

    def __init__(self, params: JointTransmission, initial: float) -> None:
        self.params = params
        self.band_centre = initial  # where the play operator's output sits
        self.q = initial
        self.drift = 0.0

    def update(self, u: float, dt: float) -> float:
        p = self.params
        half = 0.5 * p.backlash
        self.band_centre = min(max(self.band_centre, u - half), u + half)
        self.drift += p.drift_per_s * dt
        goal = self.band_centre + self.drift
        if p.time_constant_s <= 0.0:
            self.q = goal
            return self.q
        gap = goal - self.q
        if abs(gap) <= p.friction:
            return self.q  # static friction holds
        # the elastic tendon pulls with the stretch beyond the friction band
        pull = gap - math.copysign(p.friction, gap)
        self.q += pull * (1.0 - math.exp(-dt / p.time_constant_s))
        return self.q


def default_transmissions() -> tuple[JointTransmission, JointTransmission, JointTransmission]:
    """Insertion 1.0 mm, roll 6 deg, bending 8 deg of backlash; bending lags 60 ms and
    sticks within 0.5 deg."""
    return (JointTransmission(backlash=1.0),
            JointTransmission(backlash=math.radians(6.0)),
            JointTransmission(backlash=math.radians(8.0), time_constant_s=0.06,
                              friction=math.radians(0.5)))


def approach(params: JointTransmission, targets: list[float], sides: list[int],
             overshoot: float, dt: float = 0.004, settle_s: float = 1.0) -> list[float]:
    """The true joint values reached at each motor target in turn, as a calibration takes
    its poses: each approached from below (side +1: back to ``target - overshoot``, more than
    the backlash, then a slow ramp up) or from above (side -1, mirrored), then ``settle_s``
    at rest."""
    if not targets:
        return []
    motor = targets[0] - sides[0] * overshoot
    state = TransmissionState(params, motor)
    out = []
    for target, side in zip(targets, sides, strict=True):
        start = target - side * overshoot
        for u in [*np.linspace(motor, start, 100), *np.linspace(start, target, 200)]:
            state.update(float(u), dt)
        for _ in range(int(settle_s / dt)):
            state.update(target, dt)
        out.append(state.q)
        motor = target
    return out
