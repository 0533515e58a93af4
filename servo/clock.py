"""Time for the servo, injected: the one clock abstraction of the application.

`RealClock` is the monotonic wall clock (HIL, hardware). `SimulatedClock` is stepped: a
lockstep simulation sleeps in no time, so it runs as fast as the computation allows and is
deterministic. Code that needs time takes a clock; nothing reads ``time`` directly.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod

__all__ = ["Clock", "RealClock", "SimulatedClock"]


class Clock(ABC):
    @abstractmethod
    def now(self) -> float:
        """Seconds, monotonic."""

    @abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (at once when it has passed)."""


class RealClock(Clock):
    """``time.monotonic``; sleeps, then spins the last fraction of a millisecond, so a
    deadline is met to tens of microseconds without a core burnt for the whole period."""

    SPIN_S = 2e-4

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining > self.SPIN_S:
            time.sleep(remaining - self.SPIN_S)
        while time.monotonic() < t:
            pass


class SimulatedClock(Clock):
    """A clock that moves only when told: ``sleep_until`` jumps to the deadline."""

    def __init__(self, start: float = 0.0) -> None:
        self.t = start

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, t)

    def advance(self, dt: float) -> None:
        self.t += dt
