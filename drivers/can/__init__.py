"""CAN: the bus from config (python-can) and CiA 402 drives on it (canopen).

Data flow per servo cycle: joint setpoints -> `DriveGroup.cycle` -> one RPDO per drive
(controlword, target position), one SYNC -> SYNC-driven TPDOs (statusword, position actual,
mode display) -> `Feedback`. Supervision the library does not give lives in `supervision`.
"""

from .bus import BusConfig, open_bus
from .config import CanSettings, DriveSpec, JointKind
from .drive import DriveGroup, Feedback
from .errors import CanError, DriveFault, DriveSetupError, FaultKind, SetpointRefused

__all__ = ["BusConfig", "CanError", "CanSettings", "DriveFault", "DriveGroup", "DriveSetupError",
           "DriveSpec", "FaultKind", "Feedback", "JointKind", "SetpointRefused", "open_bus"]
