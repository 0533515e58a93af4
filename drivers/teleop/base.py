"""The seam every teleop source sits behind."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

WORKSPACE_HALF_MM = 25.0  # the box around each start tip every teleop target is clamped to


def workspace_around(homes: dict[str, np.ndarray], half_mm: float = WORKSPACE_HALF_MM
                     ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each instrument's workspace box: ``half_mm`` around its start tip (C0, mm)."""
    return {n: (np.asarray(h, float) - half_mm, np.asarray(h, float) + half_mm)
            for n, h in homes.items()}


class TeleopError(ValueError):
    """A teleop source that cannot be set up: a script that cannot be run, a port that
    cannot be bound. Bad input: nothing was enabled."""


@dataclass(frozen=True, eq=False)
class TeleopSample:
    """The surgeon's command for one instrument: the tip target in the camera frame (mm),
    the deadman, and when it was issued (s, the controller's clock)."""

    time_s: float
    tip_mm: np.ndarray
    enable: bool


class TeleopSource(ABC):
    @abstractmethod
    def poll(self, t: float) -> dict[str, TeleopSample]:
        """The latest sample of each instrument at time ``t`` (instruments not heard from
        are absent)."""
