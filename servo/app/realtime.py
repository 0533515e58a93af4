"""The interpreter set up for a real-time loop, shared by `run` and `drives-sim`.

- The CAN receive threads (and the telemetry writer) share the interpreter with the loop:
  a thread that wants it back waits up to the switch interval, 5 ms by default, over a
  cycle; `short_switch_interval` makes it 0.2 ms while the loop runs.
- Everything built before the loop lives for the whole run: `freeze_heap` keeps it out of
  the cyclic collector, whose full passes over a large heap took 29 ms here, longer than
  the drives' 20 ms feedback timeout.
"""

from __future__ import annotations

import contextlib
import gc
import sys
from collections.abc import Iterator

__all__ = ["SWITCH_INTERVAL_S", "freeze_heap", "short_switch_interval"]

SWITCH_INTERVAL_S = 2e-4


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
