"""Reading a config file: TOML in, a `Config` out, or `ConfigError` with every problem."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

from servo.errors import ConfigError

from .can import can_file_problems, read_can
from .model import Config, ServoConfig
from .reader import MISSING, Table
from .ros2 import read_ros2
from .scene import read_camera, read_instrument, read_markers, read_tracker
from .servo import read_servo
from .sim import read_camera_error, read_shape, read_sim

__all__ = ["default_config_path", "load_config", "parse_config"]


def default_config_path() -> Path:
    """``configs/sim.toml`` of a source checkout, else the copy installed with the package."""
    here = Path(__file__).resolve().parents[2] / "configs" / "sim.toml"
    if here.is_file():
        return here
    return Path(sys.prefix) / "share" / "endoservo" / "configs" / "sim.toml"


def load_config(path: str | Path | None = None, drives: bool = False) -> Config:
    """Read and validate a TOML config; the embedded default when ``path`` is None. With
    ``drives`` (a command that brings the drives up), the files ``[can]`` names are checked
    too: the EDS read, the CAN log's place writable. Commands on images alone do not need
    them, and a config for a camera may name an EDS that is not there."""
    path = Path(path) if path is not None else default_config_path()
    try:
        if not path.is_file():  # a FIFO would block the read, a folder fail it obscurely
            what = "no such file" if not path.exists() else "not a regular file"
            raise ConfigError([f"{path}: cannot read: {what}"])
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read: {exc.strerror or exc}"]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{path}: not UTF-8 text (byte {exc.start}: "
                           f"{exc.object[exc.start:exc.start + 1]!r})"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: not valid TOML: {exc}"]) from None
    config = parse_config(data, str(path))
    problems = can_file_problems(config.can, str(path)) if drives else []
    if problems:
        raise ConfigError(problems)
    return config


def parse_config(data: dict, source: str = "<config>") -> Config:
    """Validate a parsed TOML document; raises `ConfigError` listing every problem."""
    errors: list[str] = []
    top = Table(data, "", source, errors)
    camera = read_camera(top.table("camera"))
    raw = top.raw("instruments", expected="an array of [[instruments]] tables")
    instruments = []
    if raw is not MISSING:
        if not isinstance(raw, list) or not raw:
            top.error("instruments", raw, "an array of [[instruments]] tables, at least one")
        else:
            for i, item in enumerate(raw):
                instruments.append(read_instrument(Table(item, f"instruments[{i}]", source,
                                                         errors), i))
    tracker = read_tracker(Table(top.raw("tracker", default={}), "tracker", source, errors))
    raw_names = [item.get("name") for item in raw if isinstance(item, dict)] \
        if isinstance(raw, list) else []
    # the servo's first: its control rate is the drive group's SYNC
    servo = read_servo(Table(top.raw("servo", default={}), "servo", source, errors))
    can_parts = read_can(Table(top.raw("can", default={}), "can", source, errors),
                         Path(source), instruments,
                         [n for n in raw_names if isinstance(n, str)],
                         servo.rate_hz if servo is not None else ServoConfig.rate_hz)
    sim_table = Table(top.raw("sim", default={}), "sim", source, errors)
    shape = read_shape(sim_table.table("shape") if "shape" in sim_table.data else
                       Table({}, "sim.shape", source, errors))
    camera_error = read_camera_error(sim_table.table("camera") if "camera" in sim_table.data
                                     else Table({}, "sim.camera", source, errors))
    sim = read_sim(sim_table)
    ros2 = read_ros2(Table(top.raw("ros2", default={}), "ros2", source, errors))
    markers = read_markers(Table(top.raw("markers", default={}), "markers", source, errors),
                           raw if isinstance(raw, list) else [])
    top.finish()
    names = [g.name for g in instruments if g is not None]
    if len(set(names)) != len(names):
        errors.append(f"{source}: instruments: names {names}: expected unique names")
    valid = tuple(g for g in instruments if g is not None)
    if errors or camera is None or tracker is None or can_parts is None or sim is None or \
            markers is None or shape is None or servo is None or camera_error is None or \
            ros2 is None or \
            len(valid) != len(instruments):
        # every reader that returns None has said why; the second line only guards that
        raise ConfigError(errors or [f"{source}: not a valid config (no reason given)"])
    bus, can_settings, drives = can_parts
    return Config(source=source, camera=camera, instruments=valid,
                  tracker=tracker[0], pixel_sigma_px=tracker[1], bus=bus, can=can_settings,
                  drives=drives, sim=sim, markers=markers, shape=shape, servo=servo,
                  camera_error=camera_error, ros2=ros2)

