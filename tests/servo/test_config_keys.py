"""The keys' declarations drive reading, printing and the README's tables."""

import math
import tomllib
from pathlib import Path

import pytest

from servo.config import ConfigError, format_config, parse_config
from servo.config.can import CAN_KEYS, JOINT_KEYS
from servo.config.keys import REQUIRED, Key, default_of, get_path, set_path
from servo.config.reference import BLOCK, render, tables
from servo.config.scene import CAMERA_KEYS, INSTRUMENT_KEYS, MARKERS_KEYS, TRACKER_KEYS
from servo.config.servo import SERVO_KEYS
from servo.config.sim import CAMERA_ERROR_KEYS, SHAPE_KEYS, SIM_KEYS
from tests.conftest import SIM_TOML

README = Path(__file__).resolve().parents[2] / "configs" / "README.md"

# where each declared table lives in a config file (instruments: the first one)
SECTIONS = [(("camera",), CAMERA_KEYS), (("tracker",), TRACKER_KEYS),
            (("instruments", 0), INSTRUMENT_KEYS), (("can",), CAN_KEYS),
            (("can", "joints", "insertion"), JOINT_KEYS[next(iter(JOINT_KEYS))]),
            (("sim",), SIM_KEYS), (("sim", "shape"), SHAPE_KEYS),
            (("sim", "camera"), CAMERA_ERROR_KEYS),
            (("markers",), MARKERS_KEYS), (("servo",), SERVO_KEYS)]
CASES = [(where, key) for where, keys in SECTIONS for key in keys if key.kind != "custom"]


def _table(data, where):
    node = data
    for part in where:
        node = node.setdefault(part, {}) if isinstance(part, str) else node[part]
    return node


def _name(where):
    return ".".join(f"{p}" if isinstance(p, str) else f"[{p}]" for p in where) \
        .replace(".[", "[")


def test_the_readme_tables_are_the_declared_ones():
    text = README.read_text(encoding="utf-8")
    assert render(text) == text, ("configs/README.md differs from the keys' declarations: "
                                  "python -m servo.config.reference configs/README.md")
    shown = {m["name"] for m in BLOCK.finditer(text)}
    assert shown == set(tables())  # every declared section is in the README, once


@pytest.mark.parametrize("where, key", CASES, ids=[f"{_name(w)}.{k.name}" for w, k in CASES])
def test_every_declared_key_is_read_and_checked(where, key):
    data = tomllib.loads(SIM_TOML.read_text())
    _table(data, where)[key.name] = {"not": "a value"}
    with pytest.raises(ConfigError) as exc:
        parse_config(data, "bad.toml")
    errors = exc.value.errors
    assert len(errors) == 1, errors
    assert f"{_name(where)}.{key.name} = " in errors[0], errors[0]


def _nudged(x, key: Key):
    """A valid value near ``x``: 1 % smaller, or a little above the bottom of the range."""
    lo = key.lo if isinstance(key.lo, int | float) and math.isfinite(key.lo) else 0.0
    if x != 0 and x * 0.99 > lo:
        return x * 0.99
    return x * 1.01 if x != 0 else lo + 0.01


def _other_valid_value(key: Key, current):
    if key.kind == "bool":
        return not current
    if key.kind == "choice":
        return next(c for c in key.choices if c != current)
    if key.kind == "string":
        return current + "x"
    if key.kind == "integer":
        lo = key.lo if isinstance(key.lo, int | float) else 0
        return current - 1 if current - 1 >= lo else current + 1
    if key.kind == "vector":
        return [_nudged(x, key) for x in current]
    return _nudged(current, key)


PRINTED = [(w, k) for w, k in CASES
           if k.attr is not None and k.name not in ("interface", "channel", "bitrate")
           and (w, k.name) != (("camera",), "model")
           and not (w == ("instruments", 0) and k.name in ("tip_offset_mm", "distal_length_mm",
                                                          "name"))]


@pytest.mark.parametrize("where, key", PRINTED,
                         ids=[f"{_name(w)}.{k.name}" for w, k in PRINTED])
def test_a_key_set_in_the_file_reaches_the_settings_and_prints_back(where, key):
    data = tomllib.loads(SIM_TOML.read_text())
    before = parse_config(data, "sim.toml")
    printed = tomllib.loads(format_config(before))
    current = _table(printed, where)[key.name]
    value = _other_valid_value(key, current)
    _table(data, where)[key.name] = value
    if (where, key.name) == (("servo",), "singular_low"):
        _table(data, where)["singular_high"] = 1e6
    if where == ("servo",) and key.name.startswith("crossing_"):
        # a joint with a crossing velocity needs its acceleration and jerk: nudge, keep zeros
        value = [x * 0.99 for x in current]
        _table(data, where)[key.name] = value
    after = parse_config(data, "sim.toml")
    again = _table(tomllib.loads(format_config(after)), where)[key.name]
    if isinstance(value, list | float):
        assert again == pytest.approx(value, rel=1e-9)
    else:
        assert again == value
    assert format_config(after) != format_config(before)


def test_paths_reach_through_attributes_dicts_and_tuples():
    from drivers.sim.drives import SimSettings

    s = SimSettings()
    assert get_path(s, "transmissions.2.time_constant_s") == s.transmissions[2].time_constant_s
    t = set_path(s, "transmissions.2.time_constant_s", 0.5)
    assert t.transmissions[2].time_constant_s == 0.5 and s.transmissions[2] != t.transmissions[2]
    assert t.transmissions[:2] == s.transmissions[:2]
    d = set_path({"a": s}, "a.seed", 3)
    assert d["a"].seed == 3 and s.seed == 0


def test_a_default_comes_from_the_settings_or_the_declaration():
    from servo.config.servo import default_servo

    gain = next(k for k in SERVO_KEYS if k.name == "gain")
    assert default_of(gain, default_servo()) == default_servo().law.gain
    assert default_of(CAMERA_KEYS[0]) is REQUIRED
    deg = next(k for k in SIM_KEYS if k.name == "backlash_roll_deg")
    from drivers.sim.drives import SimSettings

    assert default_of(deg, SimSettings()) == pytest.approx(6.0)  # radians in, degrees out
