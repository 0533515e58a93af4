"""The one configuration loader: TOML -> frozen dataclasses, every value checked.

Each problem is reported as one line naming the file, the key, the value and what was
expected, e.g. ``configs/sim.toml: instruments[0].limits.bending_rad = [1.6, -1.6]: expected
[min, max] with min < max``. All problems of a file are collected before `ConfigError` is
raised, so a user fixes them in one pass. Unknown keys are errors: a typo must not fall back
to a default silently. Every key is documented in ``configs/README.md``.

One module per concern: `reader` (typed access to a table), a module per group of sections
(`scene`, `can`, `sim`, `servo`), `model` (the frozen result), `loader`, `printing`.
"""

from servo.errors import ConfigError

from .loader import default_config_path, load_config, parse_config
from .model import Config, ServoConfig
from .printing import format_config

__all__ = ["Config", "ConfigError", "ServoConfig", "default_config_path", "format_config",
           "load_config", "parse_config"]
