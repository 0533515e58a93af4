"""``[can]``: the bus, the drive group's timing and supervision, the joints' transmissions
and the node ids: one `DriveSpec` per joint of every instrument."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

from drivers.can.bus import INTERFACES, RESERVED_OPTIONS, BusConfig
from drivers.can.config import CanSettings, DriveSpec, JointKind
from drivers.can.setup import eds_problem

from .keys import Key, build, field_default, read_keys
from .reader import MISSING, Table, is_number, show

__all__ = ["CAN_KEYS", "JOINT_DEFAULTS", "JOINT_KEYS", "JOINT_UNITS", "can_file_problems",
           "default_can", "read_can"]

JOINT_DEFAULTS = {
    JointKind.INSERTION: dict(gear_ratio=16.0, lead_mm_per_rev=2.0, max_speed_rpm=8000.0,
                              following_error_window=0.5),
    JointKind.ROLL: dict(gear_ratio=32.0, max_speed_rpm=8000.0, following_error_window=0.1),
    JointKind.BENDING: dict(gear_ratio=24.0, tendon_offset_mm=1.5, pulley_radius_mm=6.0,
                            max_speed_rpm=8000.0, following_error_window=0.1),
}
JOINT_UNITS = {JointKind.INSERTION: "mm", JointKind.ROLL: "rad", JointKind.BENDING: "rad"}

EDS_DEFAULT = "drives/endoservo_csp_drive.eds"

CAN_KEYS = (
    Key("interface", "", 'any python-can interface: `"virtual"` (in-process), '
        '`"udp_multicast"` (between processes, no server), `"remote"` (python-can-remote), '
        '`"socketcan"`, `"pcan"`, `"kvaser"`, `"ixxat"`, …; its own options in '
        '`[can.options]`', "bus.interface", kind="choice", choices=INTERFACES, shown=None),
    Key("channel", "", 'virtual: a name; udp_multicast: an IPv4 multicast group such as '
        '`"239.74.163.2"` (its port in `[can.options] port`); socketcan: `"vcan0"`, `"can0"`; '
        'remote: `"ws://127.0.0.1:PORT/"`', "bus.channel", kind="string"),
    Key("bitrate", "bit/s", "bus bitrate (the bus-load figures use it)", "bus.bitrate",
        kind="integer", lo=10_000, hi=1_000_000),
    Key("allow_non_loopback", "", "a remote channel must name a loopback host unless this is "
        "true", "bus.allow_non_loopback", kind="bool"),
    Key("eds", "path", "the drives' EDS, relative to the config file", kind="string",
        default="drives/endoservo_csp_drive.eds"),
    Key("heartbeat_period_ms", "ms", "producer heartbeat time written to every drive "
        "(0x1017); 0 = off", "can.heartbeat_period_ms", kind="integer", lo=0, hi=10_000),
    Key("heartbeat_timeout_ms", "ms", "a drive silent this long is a fault "
        "(`HEARTBEAT_LOST`)", "can.heartbeat_timeout_ms", lo=1, hi=60_000),
    Key("feedback_timeout_ms", "ms", "how long a cycle waits for the TPDOs after SYNC",
        "can.feedback_timeout_ms", lo=0.1, hi=1000),
    Key("max_missed_feedback", "cycles", "this many cycles in a row without a drive's TPDO is "
        "a fault (`FEEDBACK_MISSING`)", "can.max_missed_feedback", kind="integer", lo=1,
        hi=10_000),
    Key("sdo_timeout_s", "s", "SDO answer timeout at start-up; a node that does not answer is "
        "named in the error", "can.sdo_timeout_s", lo=0.01, hi=60),
    Key("log", "path", 'candump `.log` of all traffic (python-can `Logger`); `""` = none',
        kind="custom", default=""),
    Key("encoder_counts_per_rev", "counts", "motor encoder resolution (quadrature counts per "
        "motor revolution)", "drive.encoder_counts_per_rev", kind="integer", lo=1, hi=2**24,
        default=4096),
    Key("following_error_timeout_ms", "ms", "written to 0x6066",
        "drive.following_error_timeout_ms", kind="integer", lo=1, hi=60_000,
        default=field_default(DriveSpec, "following_error_timeout_ms")),
)

_JOINT_DOCS = {
    "gear_ratio": ("", 1e6, "motor turns per output turn"),
    "lead_mm_per_rev": ("mm", 1e4, "lead screw advance per output turn"),
    "tendon_offset_mm": ("mm", 1e4, "tendon distance from the neutral axis: it shortens by "
                                    "`offset × q3`"),
    "pulley_radius_mm": ("mm", 1e4, "the pulley that winds the tendon"),
    "max_speed_rpm": ("rpm", 1e6, "motor speed limit (the simulated drive's)"),
    "following_error_window": ("", 1e6, "written to 0x6065 in counts; a drive beyond it for "
                                        "the timeout faults with EMCY 0x8611"),
}


def _joint_keys(kind: JointKind) -> tuple[Key, ...]:
    keys = []
    for attr, (unit, hi, doc) in _JOINT_DOCS.items():
        if attr not in JOINT_DEFAULTS[kind]:
            continue
        name = attr
        if attr == "following_error_window":
            unit = JOINT_UNITS[kind]
            name = f"{attr}_{unit}"
        keys.append(Key(name, unit, doc, attr, lo=0, hi=hi,
                        lo_open=True, default=JOINT_DEFAULTS[kind][attr]))
    return tuple(keys)


JOINT_KEYS = {kind: _joint_keys(kind) for kind in JointKind}


def default_can(rate_hz: float) -> dict:
    """The ``[can]`` section's settings before the file: the bus, the drive group's timing
    (its EDS path and each drive's own keys come from the keys' declared defaults)."""
    return {"bus": BusConfig(),
            "can": CanSettings(eds_path=Path(EDS_DEFAULT), period_s=1.0 / rate_hz)}


def read_can(t: Table, source: Path, instruments, names: list[str],
             rate_hz: float) -> tuple | None:
    """``names``: every instrument name the file gives, valid instrument or not, so that a
    broken instrument does not turn its node ids into unknown keys. ``rate_hz``: the
    control rate (``[servo] rate_hz``), the SYNC's."""
    base = default_can(rate_hz)
    v = read_keys(t, CAN_KEYS, base)
    if "cycle_rate_hz" in t.data:  # the key of earlier releases: said where it went
        t.used.add("cycle_rate_hz")
        t.errors.append(f"{t.source}: can.cycle_rate_hz = {show(t.data['cycle_rate_hz'])}: "
                        "moved: the control rate is [servo] rate_hz")
    log_path = t.raw("log", default="")
    if not isinstance(log_path, str):
        t.error("log", log_path, 'a candump .log path, or "" for none')
        log_path = None
    joints = _read_joints(t)
    options = _read_options(t)
    nt = t.table("nodes") if "nodes" in t.data else None
    t.finish()
    node_ids, nodes_ok = _read_nodes(t, nt, instruments, names)
    transmissions = {kind: j for kind, j in joints.items() if j is not None}
    if v is None or log_path is None or len(transmissions) != len(joints) or options is None:
        return None
    if not nodes_ok:
        return None
    section = build(base, tuple(k for k in CAN_KEYS if k.attr and k.attr[:4] in ("bus.", "can.")),
                    v)
    bus = dataclasses.replace(section["bus"], options=options)
    if (problem := bus.network_problem()) is not None:
        t.error("channel", bus.channel, f"an address the bus may use ({problem})")
        return None
    folder = source.parent if source.suffix else Path.cwd()
    settings = dataclasses.replace(
        section["can"], eds_path=(folder / v["eds"]).resolve(),
        log_path=(folder / log_path).resolve() if log_path else None)
    drives = []
    for g in instruments:
        for kind in JointKind:
            drives.append(DriveSpec(
                node_id=node_ids[g.name][kind.index], instrument=g.name, joint=kind,
                lower=g.limits.lower[kind.index], upper=g.limits.upper[kind.index],
                encoder_counts_per_rev=v["encoder_counts_per_rev"],
                following_error_timeout_ms=v["following_error_timeout_ms"],
                **transmissions[kind]))
    return bus, settings, tuple(drives)



def can_file_problems(settings: CanSettings, source: str) -> list[str]:
    """The files ``[can]`` names, as a config file on disk gives them: the EDS read and
    checked for what the drives' start-up needs, the CAN log's place writable."""
    problems = []
    if (problem := eds_problem(settings.eds_path)) is not None:
        problems.append(f"{source}: can.eds = {show(str(settings.eds_path))}: expected the "
                        f"drives' EDS ({problem})")
    if settings.log_path is not None and (problem := _log_problem(settings.log_path)):
        problems.append(f"{source}: can.log = {show(str(settings.log_path))}: expected a "
                        f'candump .log path, or "" for none ({problem})')
    return problems


def _log_problem(path: Path) -> str | None:
    """Why a CAN log cannot be written at ``path``, or None."""
    if path.is_dir():
        return f"{path} is a folder"
    if not path.parent.is_dir():
        return f"its folder {path.parent} does not exist"
    if not os.access(path.parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return f"{path} cannot be written"
    return None


def _read_options(t: Table) -> tuple[tuple[str, object], ...] | None:
    """``[can.options]``: the interface's own keyword arguments, as python-can takes them
    (numbers, strings, true or false); None when one is not."""
    if "options" not in t.data:
        return ()
    ot = t.table("options")
    out = []
    for key, value in ot.data.items():
        ot.used.add(key)
        if key in RESERVED_OPTIONS:
            ot.error(key, value, f"no value here: it is [can] {key}'s")
        elif not isinstance(value, bool | int | float | str) or (
                isinstance(value, float) and not math.isfinite(value)):
            ot.error(key, value, "a number, a string, or true or false (passed to can.Bus)")
        else:
            out.append((key, value))
    ot.finish()
    return tuple(out) if len(out) == len(ot.data) else None


def _read_joints(t: Table) -> dict[JointKind, dict | None]:
    """``[can.joints.KIND]``: each joint's transmission, by its `DriveSpec` field names."""
    joints: dict[JointKind, dict | None] = {}
    jt = t.table("joints") if "joints" in t.data else Table({}, t.key("joints"), t.source,
                                                           t.errors)
    for kind in JointKind:
        sub = jt.table(kind.value) if kind.value in jt.data else Table(
            {}, jt.key(kind.value), t.source, t.errors)
        jv = read_keys(sub, JOINT_KEYS[kind])
        joints[kind] = None if jv is None else {
            k.attr: jv[k.name] for k in JOINT_KEYS[kind] if k.attr is not None}
        sub.finish()
    if "joints" in t.data:
        jt.finish()
    return joints


def _read_nodes(t: Table, nt: Table | None, instruments,
                names: list[str]) -> tuple[dict[str, tuple], bool]:
    """``[can.nodes]``: each instrument's node ids (1, 2, 3 for the first by default), and
    whether they and the instruments are all sound."""
    node_ids: dict[str, tuple] = {}
    for k, name in enumerate(names):
        if nt is None:
            node_ids[name] = (3 * k + 1, 3 * k + 2, 3 * k + 3)
            continue
        ids = nt.raw(name, expected="[insertion, roll, bending] node ids (1-127)")
        if ids is MISSING:
            continue
        if not (isinstance(ids, list) and len(ids) == 3 and all(
                is_number(i, integer=True) and 1 <= i <= 127 for i in ids)):
            nt.error(name, ids, "[insertion, roll, bending] node ids (1-127)")
            continue
        node_ids[name] = tuple(ids)
    instruments_ok = bool(names) and len(set(names)) == len(names) and all(
        g is not None for g in instruments)
    if nt is not None and instruments_ok:
        nt.finish()  # unknown node keys only count when the instruments themselves are sound
    flat = [i for ids in node_ids.values() for i in ids]
    if len(set(flat)) != len(flat):
        t.error("nodes", flat, "unique node ids")
    return node_ids, len(node_ids) == len(names) and instruments_ok
