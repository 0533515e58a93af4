"""``[can]``: the bus, the drive group's timing and supervision, the joints' transmissions
and the node ids: one `DriveSpec` per joint of every instrument."""

from __future__ import annotations

from pathlib import Path

from drivers.can.bus import INTERFACES, BusConfig
from drivers.can.config import CanSettings, DriveSpec, JointKind
from drivers.can.errors import CanError

from .reader import MISSING, Table, is_number, show

__all__ = ["JOINT_DEFAULTS", "JOINT_UNITS", "read_can"]

JOINT_DEFAULTS = {
    JointKind.INSERTION: dict(gear_ratio=16.0, lead_mm_per_rev=2.0, max_speed_rpm=8000.0,
                              following_error_window=0.5),
    JointKind.ROLL: dict(gear_ratio=32.0, max_speed_rpm=8000.0, following_error_window=0.1),
    JointKind.BENDING: dict(gear_ratio=24.0, tendon_offset_mm=1.5, pulley_radius_mm=6.0,
                            max_speed_rpm=8000.0, following_error_window=0.1),
}
JOINT_UNITS = {JointKind.INSERTION: "mm", JointKind.ROLL: "rad", JointKind.BENDING: "rad"}


def read_can(t: Table, source: Path, instruments, names: list[str],
             rate_hz: float) -> tuple | None:
    """``names``: every instrument name the file gives, valid instrument or not, so that a
    broken instrument does not turn its node ids into unknown keys. ``rate_hz``: the
    control rate (``[servo] rate_hz``), the SYNC's."""
    interface = t.string("interface", INTERFACES, default="virtual")
    channel = t.string("channel", default="endoservo")
    bitrate = t.number("bitrate", "bit/s", 10_000, 1_000_000, integer=True, default=1_000_000)
    non_loopback = t.raw("allow_non_loopback", default=False)
    if not isinstance(non_loopback, bool):
        t.error("allow_non_loopback", non_loopback, "true or false")
    eds = t.string("eds", default="drives/endoservo_csp_drive.eds")
    if "cycle_rate_hz" in t.data:  # the key of earlier releases: said where it went
        t.used.add("cycle_rate_hz")
        t.errors.append(f"{t.source}: can.cycle_rate_hz = {show(t.data['cycle_rate_hz'])}: "
                        "moved: the control rate is [servo] rate_hz")
    hb = t.number("heartbeat_period_ms", "ms", 0, 10_000, integer=True, default=50)
    hb_timeout = t.number("heartbeat_timeout_ms", "ms", 1, 60_000, default=125.0)
    fb_timeout = t.number("feedback_timeout_ms", "ms", 0.1, 1000, default=20.0)
    missed = t.number("max_missed_feedback", "cycles", 1, 10_000, integer=True, default=5)
    sdo_timeout = t.number("sdo_timeout_s", "s", 0.01, 60, default=0.5)
    log_path = t.raw("log", default="")
    if not isinstance(log_path, str):
        t.error("log", log_path, 'a candump .log path, or "" for none')
        log_path = None
    cpr = t.number("encoder_counts_per_rev", "counts", 1, 2**24, integer=True, default=4096)
    fe_timeout = t.number("following_error_timeout_ms", "ms", 1, 60_000, integer=True,
                          default=20)
    joints = {}
    jt = t.table("joints") if "joints" in t.data else Table({}, t.key("joints"), t.source,
                                                           t.errors)
    for kind, defaults in JOINT_DEFAULTS.items():
        sub = jt.table(kind.value) if kind.value in jt.data else Table(
            {}, jt.key(kind.value), t.source, t.errors)
        unit = JOINT_UNITS[kind]
        values = {"gear_ratio": sub.number("gear_ratio", "", 0, 1e6, lo_open=True,
                                           default=defaults["gear_ratio"]),
                  "max_speed_rpm": sub.number("max_speed_rpm", "rpm", 0, 1e6, lo_open=True,
                                              default=defaults["max_speed_rpm"]),
                  "following_error_window": sub.number(
                      f"following_error_window_{unit}", unit, 0, 1e6, lo_open=True,
                      default=defaults["following_error_window"])}
        for key in ("lead_mm_per_rev", "tendon_offset_mm", "pulley_radius_mm"):
            if key in defaults:
                values[key] = sub.number(key, "mm", 0, 1e4, lo_open=True, default=defaults[key])
        sub.finish()
        joints[kind] = values
    if "joints" in t.data:
        jt.finish()
    nt = t.table("nodes") if "nodes" in t.data else None
    t.finish()
    node_ids = {}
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
    parts = (interface, channel, bitrate, eds, hb, hb_timeout, fb_timeout, missed,
             sdo_timeout, cpr, fe_timeout, log_path)
    if any(p is None for p in parts) or any(v is None for j in joints.values()
                                            for v in j.values()):
        return None
    if len(node_ids) != len(names) or not instruments_ok:
        return None
    bus = BusConfig(interface, channel, bitrate, bool(non_loopback))
    if interface == "remote":
        try:
            bus.remote_address()
        except CanError as exc:
            t.error("channel", channel, f"a loopback ws://HOST:PORT/ address ({exc})")
            return None
    base = source.parent if source.suffix else Path.cwd()
    settings = CanSettings(eds_path=(base / eds).resolve(), period_s=1.0 / rate_hz,
                           heartbeat_period_ms=hb, heartbeat_timeout_ms=hb_timeout,
                           feedback_timeout_ms=fb_timeout, max_missed_feedback=missed,
                           sdo_timeout_s=sdo_timeout,
                           log_path=(base / log_path).resolve() if log_path else None)
    drives = []
    for g in instruments:
        for kind in JointKind:
            drives.append(DriveSpec(
                node_id=node_ids[g.name][kind.index], instrument=g.name, joint=kind,
                lower=g.limits.lower[kind.index], upper=g.limits.upper[kind.index],
                encoder_counts_per_rev=cpr, following_error_timeout_ms=fe_timeout,
                **joints[kind]))
    return bus, settings, tuple(drives)

