"""The fixed-rate loop: absolute deadlines on an injected clock.

Cycle k is due at ``start + k * period`` (the due time advances by the period, it is not a
sleep of one period after the work, so error never accumulates; python-can's cyclic sender
does the same). A cycle that overruns is counted, and the deadlines it missed are skipped:
the next cycle is the first one still in the future, so there is no burst of catch-up
cycles, which would hand the drives several setpoints at once. ``step`` is given the run's
time, ``k * period`` from the loop's start (the clock's own origin is arbitrary: monotonic
time on a real clock). Statistics are kept in preallocated arrays.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .clock import Clock

__all__ = ["FixedRateLoop", "LoopStats"]


@dataclass(frozen=True)
class LoopStats:
    rate_hz: float
    cycles: int
    overruns: int
    skipped_deadlines: int
    compute_us: dict  # median, p99, max
    jitter_us: dict  # start minus deadline: median, p99, max


MAX_DURATION_S = 3600.0  # the longest run: its per-cycle log is kept in memory (0.3 GB an hour)


class FixedRateLoop:
    """``FixedRateLoop(period_s, clock).run(step, cycles)``; ``step(k, t)``, ``t`` the
    deadline in seconds from the loop's start, returns False to stop early."""

    def __init__(self, period_s: float, clock: Clock, capacity: int = 1 << 20) -> None:
        if not period_s > 0:
            raise ValueError(f"loop period {period_s} s must be > 0")
        self.period_s = period_s
        self.clock = clock
        self._compute = np.zeros(capacity)
        self._jitter = np.zeros(capacity)
        self.start = float("nan")  # the clock's time of the first deadline (t = 0)
        self.cycles = 0
        self.overruns = 0
        self.skipped = 0

    def run(self, step: Callable[[int, float], bool], cycles: int) -> LoopStats:
        period, clock = self.period_s, self.clock
        start = self.start = clock.now()
        k = 0
        while self.cycles < cycles:
            due = start + k * period
            clock.sleep_until(due)
            began = clock.now()
            t0 = time.perf_counter()
            keep_going = step(self.cycles, due - start)
            compute = time.perf_counter() - t0
            i = self.cycles % self._compute.size
            self._compute[i] = compute
            self._jitter[i] = began - due
            self.cycles += 1
            k += 1
            late = clock.now() - (start + k * period)
            if late > 0:  # the next deadline has already passed: skip, do not catch up
                self.overruns += 1
                if keep_going is not False and self.cycles < cycles:
                    missed = int(late // period) + 1  # (none after the last cycle)
                    self.skipped += missed
                    k += missed
            if keep_going is False:
                break
        return self.stats()

    def stats(self) -> LoopStats:
        n = min(self.cycles, self._compute.size)
        c, j = self._compute[:n] * 1e6, self._jitter[:n] * 1e6
        return LoopStats(
            rate_hz=1.0 / self.period_s, cycles=self.cycles, overruns=self.overruns,
            skipped_deadlines=self.skipped,
            compute_us=_summary(c), jitter_us=_summary(j))


def _summary(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"median": 0.0, "p99": 0.0, "max": 0.0}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)),
            "max": float(values.max())}
