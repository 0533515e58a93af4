"""A fixed piece of reference work, timed: how fast this machine is now.

The benchmarks time it before and after what they measure and print their figures over it:
on a shared machine whose speed drifts (twofold within minutes here), that ratio stays put
where the microseconds do not.
"""

from __future__ import annotations

import math
import time

import numpy as np

__all__ = ["reference_us"]


def reference_us(repeats: int = 300) -> float:
    """This machine's speed now: the median time of a fixed piece of interpreter work of
    the cycle's kind (scalar arithmetic, small lists, a few tiny numpy calls), none of it
    this project's code. Taken at the start and the end of the run, it tells a slow stretch
    of a shared machine from a slow cycle: the cycle over it is a ratio that stays put."""
    times = []
    a = np.zeros(3)
    for _ in range(repeats):
        t0 = time.perf_counter()
        values = [0.1, 0.2, 0.3]
        for k in range(300):
            x, y, z = values
            c, s = math.cos(x + k), math.sin(y - k)
            values = [c * y - s * z, s * x + c * z, min(max(z + 1e-3, -1.0), 1.0)]
        for _ in range(10):
            a = np.array(values) + a
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e6
