"""The process set up for a real-time loop, shared by `run` and `drives-sim`, and the
side processes kept behind it.

- The CAN receive threads (and the telemetry writer) share the interpreter with the loop:
  a thread that wants it back waits up to the switch interval, 5 ms by default, over a
  cycle; `short_switch_interval` makes it 0.2 ms while the loop runs.
- Everything built before the loop lives for the whole run: `freeze_heap` keeps it out of
  the cyclic collector, whose full passes over a large heap took 29 ms here, longer than
  the drives' 20 ms feedback timeout.
- `realtime_priority` (``[servo] realtime_priority``) puts the process under SCHED_FIFO
  before its threads are made (they inherit it): a thread of the loop's process that wakes
  (a TPDO in) takes its core at once instead of waiting for whatever ran there, and the
  interpreter lock is handed between the loop and its receive threads without a delay of
  the scheduler's. The loop sleeps between its cycles, so the core is free the rest of the
  time; Linux's real-time throttling (95 % by default) stays the backstop.
- The side processes (the camera's estimator, the recording's writer, the simulated
  endoscope) take their share of two cores only when the loop does not want it: they start
  at the ordinary scheduling (SCHED_RESET_ON_FORK), and `behind_the_loop` gives them a
  niceness `SIDE_NICE` higher (no privilege needed). Their work is latency-tolerant
  (a frame a few ms later, a file written a second later); the loop's is not.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import sys
from collections.abc import Iterator

__all__ = ["SIDE_NICE", "SWITCH_INTERVAL_S", "behind_the_loop", "freeze_heap",
           "realtime_priority", "short_switch_interval"]

SWITCH_INTERVAL_S = 2e-4
SIDE_NICE = 10  # added to a side process's niceness (19 the lowest priority)


@contextlib.contextmanager
def short_switch_interval() -> Iterator[None]:
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
    try:
        yield
    finally:
        sys.setswitchinterval(switch)


def freeze_heap() -> None:
    gc.collect()
    gc.freeze()


@contextlib.contextmanager
def realtime_priority(priority: int, who: str) -> Iterator[str]:
    """This process under SCHED_FIFO at ``priority`` (1-98; 0: left as it is) while the
    context lasts, its scheduling before restored at the end. Yields how it is scheduled,
    for the report. A refusal of the system is a warning, not an error: the run goes on at
    the ordinary priority (its supervision does not depend on timing it cannot get, only
    its overruns do)."""
    if priority <= 0:
        yield "ordinary"
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        # (the processes it starts begin at the ordinary scheduling: SCHED_RESET_ON_FORK)
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        why = getattr(exc, "strerror", None) or str(exc)
        logging.getLogger("endoservo.realtime").warning(
            "%s: SCHED_FIFO priority %d refused (%s; it needs CAP_SYS_NICE or an rtprio "
            "limit): the ordinary scheduling", who, priority, why)
        yield f"ordinary (SCHED_FIFO {priority} refused: {why})"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, before[0], before[1])


def behind_the_loop() -> None:
    """This process (a side process of a run) behind the loop's: the ordinary scheduling
    (a child inherits SCHED_FIFO) and a niceness `SIDE_NICE` higher. Where the system has
    neither, nothing changes."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        os.nice(SIDE_NICE)
