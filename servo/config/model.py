"""The resolved configuration: frozen dataclasses, built by `parse_config` alone."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.can.bus import BusConfig
from drivers.can.config import CanSettings, DriveSpec
from drivers.sim.camera_error import CameraMismatch
from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch
from estimator import CameraIntrinsics, InstrumentGeometry, TrackerSettings
from estimator.markers import MarkerSet
from servo.law import LawSettings
from servo.ros2.peer import Ros2Settings
from servo.smoothing import MotionLimits
from servo.supervisor import SupervisorSettings

__all__ = ["Config", "ServoConfig"]


@dataclass(frozen=True)
class ServoConfig:
    """``[servo]``: the control rate, the law, ruckig's limits per joint, the supervisor's
    thresholds. ``rate_hz`` is the one control rate: the SYNC, the setpoints, the loop."""

    law: LawSettings
    motion: MotionLimits  # velocity, acceleration, jerk, margins (the range: the instrument's)
    supervisor: SupervisorSettings
    rate_hz: float = 250.0
    # SCHED_FIFO at this priority for run's and drives-sim's processes; 0: the system's
    # ordinary scheduling
    realtime_priority: int = 0


@dataclass(frozen=True)
class Config:
    """The resolved configuration. ``source`` is the file it came from."""

    source: str
    camera: CameraIntrinsics
    instruments: tuple[InstrumentGeometry, ...]
    tracker: TrackerSettings
    pixel_sigma_px: float
    bus: BusConfig
    can: CanSettings
    drives: tuple[DriveSpec, ...]
    sim: SimSettings
    markers: tuple[MarkerSet, ...]  # per instrument
    shape: ShapeMismatch
    servo: ServoConfig
    camera_error: CameraMismatch = CameraMismatch()  # the simulated world's camera
    ros2: Ros2Settings = Ros2Settings()  # --ros2: the DDS peer

    @property
    def period_s(self) -> float:
        """The control period: one cycle of the loop, one SYNC on the bus."""
        return self.can.period_s

