"""``[ros2]``: the controller as a ROS 2 peer (``run --ros2``, ``sim --realtime --ros2``)."""

from __future__ import annotations

from servo.ros2.peer import Ros2Settings

from .keys import Key, build, read_keys
from .reader import Table

__all__ = ["ROS2_KEYS", "read_ros2"]

ROS2_KEYS = (
    Key("domain_id", "", "the DDS domain (ROS_DOMAIN_ID) the peer joins", "domain_id",
        kind="integer", lo=0, hi=232),
    Key("allow_network", "", "false: discovery and data on the loopback interface only "
        "(a node on this machine uses the same Cyclone configuration, `endoservo ros2-config` "
        "prints it); true: Cyclone's own choice of interface, other machines reach the "
        "controller", "allow_network", kind="bool"),
    Key("joints_every", "cycles", "`/joints/actual` and `/joints/demand` every this many "
        "control cycles", "joints_every", kind="integer", lo=1, hi=1000),
    Key("images", "", "publish `/camera/image/compressed` (each camera frame, JPEG)",
        "images", kind="bool"),
)


def read_ros2(t: Table) -> Ros2Settings | None:
    base = Ros2Settings()
    values = read_keys(t, ROS2_KEYS, base)
    t.finish()
    return None if values is None else build(base, ROS2_KEYS, values)
