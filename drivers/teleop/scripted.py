"""Scripted targets: the default figure-eight plus steps, as functions of time.

Per instrument, around its start tip ``home`` (camera frame, mm):

- 0-2 s: hold at home (the loop closes, the estimate settles);
- a figure-eight (Gerono lemniscate) in the image plane at constant depth, its path speed
  ``speed_mm_s``, for ``eight_s``;
- then 5 mm steps, ``step_every_s`` apart: out along x (toward the optical axis) and back,
  out along y and back, so the target stays in the workspace.

``steps`` lists the step times, so the report can take tracking figures over the continuous
parts and settling and overshoot over the steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .base import TeleopSample, TeleopSource


@dataclass(frozen=True)
class Script:
    home: np.ndarray
    hold_s: float = 2.0
    eight_s: float = 10.0
    eight_size_mm: float = 6.0
    speed_mm_s: float = 5.0
    step_mm: float = 5.0
    step_every_s: float = 2.5
    step_axes: tuple[int, ...] = (0, 0, 1, 1)
    step_signs: tuple[float, ...] = (1.0, -1.0, -1.0, 1.0)
    x_toward_axis: float = 1.0  # sign of x that points toward the optical axis
    steps: list = field(default_factory=list)

    def __post_init__(self) -> None:
        t0 = self.hold_s + self.eight_s
        self.steps.extend(t0 + self.step_every_s * (k + 0.5) for k in range(len(self.step_axes)))

    @property
    def duration_s(self) -> float:
        return self.hold_s + self.eight_s + self.step_every_s * (len(self.step_axes) + 0.5)

    def _eight(self, u: float) -> np.ndarray:
        a = self.eight_size_mm
        return np.array([a * math.sin(u), a * math.sin(u) * math.cos(u), 0.0])

    def _speed_per_u(self, u: float) -> float:
        a = self.eight_size_mm  # |d/du (a sin u, a sin u cos u)|
        return a * math.hypot(math.cos(u), math.cos(2 * u))

    def table(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Times (N,) and targets (N, 3) every ``dt``; the figure-eight's parameter is
        integrated along the way so its path speed stays ``speed_mm_s``."""
        times = np.arange(0.0, self.duration_s + dt, dt)
        out = np.empty((times.size, 3))
        u = 0.0
        end_eight = self.hold_s + self.eight_s
        for k, t in enumerate(times):
            p = np.asarray(self.home, float).copy()
            if self.hold_s < t <= end_eight:
                u += self.speed_mm_s * dt / max(self._speed_per_u(u), 1e-6)
            if t > self.hold_s:
                p += self._eight(u)
            for axis, sign, ts in zip(self.step_axes, self.step_signs, self.steps,
                                      strict=True):
                if t >= ts:
                    p[axis] += sign * self.step_mm * (self.x_toward_axis if axis == 0 else 1)
            out[k] = p
        return times, out


def default_script(homes: dict[str, np.ndarray]) -> dict[str, Script]:
    return {name: Script(home=np.asarray(home, float),
                         x_toward_axis=-1.0 if home[0] > 0 else 1.0)
            for name, home in homes.items()}


class ScriptedTeleop(TeleopSource):
    """Samples of the scripts, issued at every poll (a master device at the loop's rate).
    The figure-eight's phase is tabulated once, so a poll costs an interpolation."""

    def __init__(self, scripts: dict[str, Script], dt: float = 0.004) -> None:
        self.scripts = scripts
        self._tables = {name: s.table(dt) for name, s in scripts.items()}

    def poll(self, t: float) -> dict[str, TeleopSample]:
        out = {}
        for name, (times, targets) in self._tables.items():
            k = min(int(round(t / (times[1] - times[0]))), len(times) - 1)
            out[name] = TeleopSample(t, targets[k], True)
        return out

    @property
    def duration_s(self) -> float:
        return max(s.duration_s for s in self.scripts.values())
