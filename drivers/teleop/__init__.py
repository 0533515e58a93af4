"""Master-device input: where the surgeon wants each tip. Sources behind `TeleopSource`."""

from .base import TeleopSample, TeleopSource
from .scripted import ScriptedTeleop, default_script
from .udp import UdpTeleop

__all__ = ["ScriptedTeleop", "TeleopSample", "TeleopSource", "UdpTeleop", "default_script"]
