"""Servo motor under a drive's position loop, in encoder counts.

Second order: ``a = wn^2 (x_ref - x) + 2 zeta wn (v_ref - v)``, the acceleration clipped at
the current limit and the speed at the speed limit, integrated in sub-steps within one SYNC
period. In CSP the drive interpolates linearly between consecutive targets and feeds their
difference forward as the velocity reference, as real CSP drives do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class MotorParams:
    bandwidth_hz: float = 40.0
    damping: float = 1.0
    max_speed_counts_s: float = 400_000.0
    max_accel_counts_s2: float = 2.0e7  # current limit / inertia
    substeps: int = 4


class Motor:
    """One motor; ``position`` and ``velocity`` in counts and counts/s."""

    def __init__(self, params: MotorParams, position_counts: float = 0.0) -> None:
        self.params = params
        self.position = float(position_counts)
        self.velocity = 0.0
        self._wn = 2 * math.pi * params.bandwidth_hz

    def follow(self, start: float, end: float, period_s: float) -> None:
        """Track a target ramping from ``start`` to ``end`` over one period."""
        p = self.params
        n = p.substeps
        dt = period_s / n
        v_ref = (end - start) / period_s
        wn, zeta = self._wn, p.damping
        a_max, v_max = p.max_accel_counts_s2, p.max_speed_counts_s
        x, v = self.position, self.velocity
        span = end - start
        for k in range(n):  # `_integrate`, inline: six drives, every SYNC
            # the reference where this sub-step begins, like the state the law sees
            x_ref = start + span * k / n
            a = wn * wn * (x_ref - x) + 2 * zeta * wn * (v_ref - v)
            if a > a_max:  # the clips as comparisons: min and max calls cost more here
                a = a_max
            elif a < -a_max:
                a = -a_max
            v_new = v + a * dt
            if v_new > v_max:
                v_new = v_max
            elif v_new < -v_max:
                v_new = -v_max
            x += 0.5 * (v + v_new) * dt
            v = v_new
        self.position, self.velocity = x, v

    def decelerate(self, decel_counts_s2: float, period_s: float) -> None:
        """Brake at ``decel`` toward standstill (quick stop, fault reaction)."""
        n = self.params.substeps
        dt = period_s / n
        for _ in range(n):
            if self.velocity == 0.0:
                return
            dv = min(abs(self.velocity), decel_counts_s2 * dt)
            self._integrate(-math.copysign(dv / dt, self.velocity), dt)

    def coast(self, period_s: float, time_constant_s: float = 0.02) -> None:
        """Power off: friction brings the motor to rest; the gear holds the load."""
        decay = math.exp(-period_s / time_constant_s)
        self.position += self.velocity * time_constant_s * (1.0 - decay)
        self.velocity *= decay

    def _integrate(self, accel: float, dt: float) -> None:
        p = self.params
        accel = max(-p.max_accel_counts_s2, min(p.max_accel_counts_s2, accel))
        v = max(-p.max_speed_counts_s, min(p.max_speed_counts_s, self.velocity + accel * dt))
        self.position += 0.5 * (self.velocity + v) * dt
        self.velocity = v

    @property
    def encoder(self) -> int:
        """Position actual as the encoder reports it: whole counts."""
        return math.floor(self.position + 0.5)
