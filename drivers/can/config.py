"""Configuration of the CAN layer: timing and supervision, and one `DriveSpec` per motor.

Built by ``servo.config`` from the ``[can]`` section; units are in the names.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from pathlib import Path


class JointKind(enum.Enum):
    INSERTION = "insertion"  # q1, mm, lead screw
    ROLL = "roll"  # q2, rad, gear and encoder
    BENDING = "bending"  # q3, rad, tendon pulley

    @property
    def index(self) -> int:
        return {"insertion": 0, "roll": 1, "bending": 2}[self.value]


@dataclass(frozen=True)
class DriveSpec:
    """One motor: its node, the joint it drives and that joint's transmission.

    ``lead_mm_per_rev`` (insertion), ``tendon_offset_mm`` and ``pulley_radius_mm``
    (bending) describe the transmission; `counts_per_unit` follows from them (counts per mm
    or per rad of the instrument's joint). ``lower``/``upper`` are the joint limits in joint
    units: setpoints outside are refused before the bus. ``following_error_window`` (joint
    units) is written to the drive; inf leaves the drive's own.
    """

    node_id: int
    instrument: str
    joint: JointKind
    lower: float
    upper: float
    encoder_counts_per_rev: int
    gear_ratio: float
    max_speed_rpm: float
    lead_mm_per_rev: float = math.nan
    tendon_offset_mm: float = math.nan
    pulley_radius_mm: float = math.nan
    following_error_window: float = math.inf
    following_error_timeout_ms: int = 20
    counts_per_unit: float = field(init=False)

    def __post_init__(self) -> None:
        cpu = counts_per_unit(self.joint, self.encoder_counts_per_rev, self.gear_ratio,
                              self.lead_mm_per_rev, self.tendon_offset_mm,
                              self.pulley_radius_mm)
        if not (math.isfinite(cpu) and cpu > 0):
            raise ValueError(f"{self.label}: the transmission gives {cpu} counts per unit")
        object.__setattr__(self, "counts_per_unit", cpu)

    def to_counts(self, value: float) -> int:
        return int(round(value * self.counts_per_unit))

    def to_joint(self, counts: int) -> float:
        return counts / self.counts_per_unit

    @property
    def label(self) -> str:
        return f"node {self.node_id} ({self.instrument} {self.joint.value})"

    @property
    def following_error_window_counts(self) -> int | None:
        if not math.isfinite(self.following_error_window):
            return None
        return max(1, int(round(self.following_error_window * self.counts_per_unit)))

    @property
    def max_speed_counts_s(self) -> float:
        return self.max_speed_rpm / 60.0 * self.encoder_counts_per_rev


def counts_per_unit(joint: JointKind, encoder_counts_per_rev: int, gear_ratio: float,
                    lead_mm_per_rev: float = math.nan, tendon_offset_mm: float = math.nan,
                    pulley_radius_mm: float = math.nan) -> float:
    """Encoder counts per joint unit for the transmission of each joint kind.

    Insertion: a lead screw advances ``lead_mm_per_rev`` per output revolution. Roll: the
    output turns once per ``gear_ratio`` motor turns. Bending: a tendon at
    ``tendon_offset_mm`` from the neutral axis shortens by ``offset * q3`` and a pulley of
    ``pulley_radius_mm`` winds it.
    """
    per_output_rev = encoder_counts_per_rev * gear_ratio
    if joint is JointKind.INSERTION:
        return per_output_rev / lead_mm_per_rev
    if joint is JointKind.ROLL:
        return per_output_rev / (2 * math.pi)
    return per_output_rev * tendon_offset_mm / (pulley_radius_mm * 2 * math.pi)


@dataclass(frozen=True)
class CanSettings:
    """Timing and supervision of the drive group. ``period_s``: one cycle, one SYNC (the
    servo's control period, set by its config)."""

    eds_path: Path
    period_s: float
    heartbeat_period_ms: int = 50
    heartbeat_timeout_ms: float = 125.0
    feedback_timeout_ms: float = 20.0
    max_missed_feedback: int = 5
    sdo_timeout_s: float = 0.5
    enable_timeout_cycles: int = 100
    log_path: Path | None = None
