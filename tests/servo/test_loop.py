import numpy as np
import pytest

from servo.clock import SimulatedClock
from servo.loop import FixedRateLoop


class SlowClock(SimulatedClock):
    """Each cycle's work takes ``cost(k)`` seconds of simulated time."""

    def __init__(self, cost):
        super().__init__()
        self.cost = cost


def test_deadlines_are_absolute():
    clock = SimulatedClock()
    starts = []
    loop = FixedRateLoop(0.004, clock)
    stats = loop.run(lambda k, t: starts.append(t) or True, 1000)
    np.testing.assert_allclose(np.diff(starts), 0.004, atol=1e-12)
    assert starts[-1] == pytest.approx(999 * 0.004)  # no drift over 1000 cycles
    assert stats.cycles == 1000 and stats.overruns == 0


def test_an_overrun_is_counted_and_not_caught_up():
    clock = SimulatedClock()
    starts = []

    def step(k, t):
        starts.append(t)
        if k == 10:
            clock.advance(0.0105)  # this cycle's work took 2.6 periods
        return True

    loop = FixedRateLoop(0.004, clock)
    stats = loop.run(step, 20)
    assert stats.overruns == 1 and stats.skipped_deadlines == 2
    gaps = np.diff(starts)
    assert gaps[10] == pytest.approx(0.012)  # the next cycle is the next future deadline
    np.testing.assert_allclose(np.delete(gaps, 10), 0.004)  # and no burst of short ones


def test_1_khz_in_process():
    clock = SimulatedClock()
    stats = FixedRateLoop(0.001, clock).run(lambda k, t: True, 5000)
    assert stats.rate_hz == 1000 and stats.cycles == 5000 and stats.overruns == 0


def test_step_can_stop_the_loop():
    stats = FixedRateLoop(0.004, SimulatedClock()).run(lambda k, t: k < 9, 100)
    assert stats.cycles == 10


def test_a_bad_period_is_refused():
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, SimulatedClock())


def test_step_gets_the_run_time_whatever_the_clock_origin():
    clock = SimulatedClock()
    clock.advance(12345.678)  # a monotonic clock reads hours at start-up
    starts = []
    FixedRateLoop(0.004, clock).run(lambda k, t: starts.append(t) or True, 10)
    np.testing.assert_allclose(starts, 0.004 * np.arange(10), atol=1e-9)


def test_an_overrun_of_the_last_cycle_skips_nothing():
    """The last cycle's overrun is counted; no deadline follows it to be skipped, so the run
    time of every cycle stays (k + skipped before it) periods."""
    clock = SimulatedClock()

    def step(k, t):
        if k == 9:
            clock.advance(0.0105)
        return True

    stats = FixedRateLoop(0.004, clock).run(step, 10)
    assert stats.overruns == 1 and stats.skipped_deadlines == 0
