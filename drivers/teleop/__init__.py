"""Master-device input: where the surgeon wants each tip. Sources behind `TeleopSource`."""

from .base import TeleopSample, TeleopSource
from .scripted import CsvScript, ScriptedTeleop, ScriptError, default_script, load_csv, make_scripts
from .udp import UdpTeleop

__all__ = ["CsvScript", "ScriptError", "ScriptedTeleop", "TeleopSample", "TeleopSource",
           "UdpTeleop", "default_script", "load_csv", "make_scripts"]
