"""``configs/README.md``'s key tables, made from the keys' declarations.

Each table sits between ``<!-- keys: SECTION -->`` and ``<!-- end keys -->``;
`render` puts the declared tables in their place and a test holds the file to it.
``python -m servo.config.reference configs/README.md`` rewrites the file.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from drivers.can.config import JointKind
from drivers.sim.camera_error import CameraMismatch
from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch
from estimator.markers import default_markers
from servo.ros2.peer import Ros2Settings

from .can import CAN_KEYS, JOINT_KEYS, default_can
from .keys import markdown_table, toml_value
from .model import ServoConfig
from .ros2 import ROS2_KEYS
from .scene import CAMERA_KEYS, INSTRUMENT_KEYS, MARKERS_KEYS, TRACKER_KEYS, default_tracker
from .servo import SERVO_KEYS, default_servo
from .sim import CAMERA_ERROR_KEYS, SHAPE_KEYS, SIM_KEYS

__all__ = ["BLOCK", "joints_table", "render", "tables"]

BLOCK = re.compile(r"(<!-- keys: (?P<name>[\w.]+) -->\n)(?P<body>.*?)(<!-- end keys -->)",
                   re.DOTALL)


def joints_table() -> str:
    """``[can.joints.*]``: one row per key, the three joints' defaults side by side."""
    rows = ["| key | unit | default (insertion / roll / bending) | meaning |",
            "| --- | --- | --- | --- |"]
    seen: dict[str, list] = {}
    for kind in JointKind:
        for key in JOINT_KEYS[kind]:
            seen.setdefault(key.attr or key.name, []).append((kind, key))
    for entries in seen.values():
        names = sorted({k.name for _, k in entries})
        name = " / ".join(f"`{n}`" for n in names)
        unit = " / ".join(dict.fromkeys(k.unit or "—" for _, k in entries))
        if len(entries) == len(JointKind):
            default = " / ".join(toml_value(k.default) for _, k in entries)
        else:
            default = "; ".join(f"{toml_value(k.default)} ({kind.value} only)"
                                for kind, k in entries)
        rows.append(f"| {name} | {unit} | {default} | {entries[0][1].doc} |")
    return "\n".join(rows)


def tables() -> dict[str, str]:
    """Each section's table by its name in the README's markers."""
    return {
        "camera": markdown_table(CAMERA_KEYS),
        "tracker": markdown_table(TRACKER_KEYS, default_tracker()),
        "instruments": markdown_table(INSTRUMENT_KEYS),
        "can": markdown_table(CAN_KEYS, default_can(ServoConfig.rate_hz)),
        "can.joints": joints_table(),
        "sim": markdown_table(SIM_KEYS, SimSettings()),
        "sim.shape": markdown_table(SHAPE_KEYS, ShapeMismatch()),
        "sim.camera": markdown_table(CAMERA_ERROR_KEYS, CameraMismatch()),
        "markers": markdown_table(MARKERS_KEYS, default_markers()),
        "servo": markdown_table(SERVO_KEYS, default_servo()),
        "ros2": markdown_table(ROS2_KEYS, Ros2Settings()),
    }


def render(text: str) -> str:
    """``text`` with every marked table replaced by its declaration's; a marker naming no
    section is an error."""
    made = tables()

    def one(m: re.Match) -> str:
        name = m["name"]
        if name not in made:
            raise KeyError(f"<!-- keys: {name} -->: no such section (known: {sorted(made)})")
        return m.group(1) + made[name] + "\n" + m.group(4)

    return BLOCK.sub(one, text)


def main(argv: list[str]) -> int:
    for name in argv or ["configs/README.md"]:
        path = Path(name)
        path.write_text(render(path.read_text(encoding="utf-8")), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
