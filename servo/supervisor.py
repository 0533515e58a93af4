"""The safety supervisor of one instrument: a state table, checked every cycle.

::

    DISABLED --enable--> ENABLING --drives enabled--> HOLD <--> SERVOING
        ^                                               (fresh estimate, fresh teleop,
        +------------------ reset ---- FAULT <-- any     deadman held)

HOLD keeps the last setpoint (ruckig brings the motion to rest within its limits); FAULT has
quick-stopped the drives and waits for an operator reset. The reasons a cycle is not
SERVOING are values (`HoldReason`), counted for the report.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["HoldReason", "ServoState", "Supervisor", "SupervisorSettings", "roll_scale"]


class ServoState(enum.Enum):
    DISABLED = "disabled"
    ENABLING = "enabling"
    HOLD = "hold"
    SERVOING = "servoing"
    FAULT = "fault"


class HoldReason(enum.Enum):
    NONE = "servoing"
    ESTIMATE_STALE = "estimate older than the limit"
    ESTIMATE_FUTURE = "estimate stamped in the future"
    TELEOP_STALE = "teleop older than the limit"
    DEADMAN = "deadman released"
    NO_ESTIMATE = "no valid estimate yet"


# how far a stamp may lie ahead of the loop's clock (clocks tied together at the start drift
# apart by less); one further ahead is no measure of age
FUTURE_TOLERANCE_S = 0.02


@dataclass(frozen=True)
class SupervisorSettings:
    estimate_timeout_s: float = 0.150
    teleop_timeout_s: float = 0.100
    tip_speed_mm_s: float = 20.0
    singular_low: float = 25.0  # condition number of the tip Jacobian where roll slows
    singular_high: float = 80.0  # and where it stops (MoveIt Servo's two thresholds)


# (state, event) -> state; events not listed leave the state as it is
_TABLE = {
    (ServoState.DISABLED, "enable"): ServoState.ENABLING,
    (ServoState.ENABLING, "drives_enabled"): ServoState.HOLD,
    (ServoState.HOLD, "ready"): ServoState.SERVOING,
    (ServoState.SERVOING, "not_ready"): ServoState.HOLD,
    (ServoState.FAULT, "reset"): ServoState.DISABLED,
}


class Supervisor:
    def __init__(self, settings: SupervisorSettings = SupervisorSettings()) -> None:
        self.settings = settings
        self.state = ServoState.DISABLED
        self.reason = HoldReason.NO_ESTIMATE
        self.fault = ""
        self.transitions: list[tuple[float, ServoState, ServoState, str]] = []

    def _go(self, t: float, event: str, why: str = "") -> None:
        new = ServoState.FAULT if event == "fault" else _TABLE.get((self.state, event))
        if new is not None and new is not self.state:
            self.transitions.append((t, self.state, new, why or event))
            self.state = new

    def enable(self, t: float) -> None:
        self._go(t, "enable")

    def drives_enabled(self, t: float) -> None:
        self._go(t, "drives_enabled")

    def trip(self, t: float, why: str) -> None:
        """Drive fault, heartbeat loss, following error...: FAULT from anywhere."""
        if self.state is not ServoState.FAULT:
            self.fault = why
            self._go(t, "fault", why)

    def reset(self, t: float) -> None:
        self._go(t, "reset")
        self.fault = ""

    def update(self, t: float, estimate_time_s: float, teleop_time_s: float,
               deadman: bool) -> ServoState:
        """HOLD <-> SERVOING from the ages of the estimate and the teleop and the deadman."""
        s = self.settings
        if not math.isfinite(estimate_time_s):
            self.reason = HoldReason.NO_ESTIMATE
        elif t - estimate_time_s > s.estimate_timeout_s:
            self.reason = HoldReason.ESTIMATE_STALE
        elif estimate_time_s - t > FUTURE_TOLERANCE_S:  # a clock that is off: its age unknown
            self.reason = HoldReason.ESTIMATE_FUTURE
        elif not math.isfinite(teleop_time_s) or t - teleop_time_s > s.teleop_timeout_s:
            self.reason = HoldReason.TELEOP_STALE
        elif not deadman:
            self.reason = HoldReason.DEADMAN
        else:
            self.reason = HoldReason.NONE
        self._go(t, "ready" if self.reason is HoldReason.NONE else "not_ready",
                 self.reason.value)
        return self.state


def roll_scale(J_tip: np.ndarray, low: float, high: float, length_mm: float) -> float:
    """1 below condition number ``low``, 0 above ``high``, linear between: how much of a roll
    command to pass near the straight singularity, where roll moves the tip ever less.

    The condition number is taken of the tip Jacobian with its angle columns divided by the
    bending length: dimensionless, about 1 / q3 near straight, where the raw one (mm/mm beside
    mm/rad) would sit near 20 whatever the bend."""
    sv = np.linalg.svd(J_tip * np.array([1.0, 1.0 / length_mm, 1.0 / length_mm]),
                       compute_uv=False)
    kappa = sv[0] / max(sv[-1], 1e-12)
    if kappa <= low:
        return 1.0
    if kappa >= high:
        return 0.0
    return float((high - kappa) / (high - low))
