"""The one configuration loader: TOML -> frozen dataclasses, every value checked.

Each problem is reported as one line naming the file, the key, the value and what was
expected, e.g. ``configs/sim.toml: instruments[0].limits.bending_rad = [1.6, -1.6]: expected
[min, max] with min < max``. All problems of a file are collected before `ConfigError` is
raised, so a user fixes them in one pass. Unknown keys are errors: a typo must not fall back
to a default silently. Every key is documented in ``configs/README.md``.
"""

from __future__ import annotations

import math
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.can.bus import INTERFACES, BusConfig
from drivers.can.config import CanSettings, DriveSpec, JointKind
from drivers.can.errors import CanError
from drivers.sim.drives import SimSettings
from drivers.sim.shape import ShapeMismatch
from drivers.sim.transmission import JointTransmission
from estimator import CameraIntrinsics, InstrumentGeometry, JointLimits, TrackerSettings
from estimator.camera import make_camera
from estimator.errors import EstimatorError
from estimator.markers import PALETTE, MarkerSet, MarkerSpec
from estimator.se3 import is_rotation, rotation_from_euler_xyz, transform
from servo.law import LawKind, LawSettings
from servo.smoothing import MotionLimits
from servo.supervisor import SupervisorSettings

__all__ = ["Config", "ConfigError", "default_config_path", "format_config", "load_config",
           "parse_config"]

_MISSING = object()


class ConfigError(ValueError):
    """A configuration that cannot be used; ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors


@dataclass(frozen=True)
class ServoConfig:
    """``[servo]``: the law, ruckig's limits per joint, the supervisor's thresholds."""

    law: LawSettings
    motion: MotionLimits  # velocity, acceleration, jerk, margins (the range: the instrument's)
    supervisor: SupervisorSettings


@dataclass(frozen=True)
class Config:
    """The resolved configuration. ``source`` is the file it came from."""

    source: str
    camera: CameraIntrinsics
    instruments: tuple[InstrumentGeometry, ...]
    tracker: TrackerSettings
    pixel_sigma_px: float
    bus: BusConfig
    can: CanSettings
    drives: tuple[DriveSpec, ...]
    sim: SimSettings
    markers: tuple[MarkerSet, ...]  # per instrument
    shape: ShapeMismatch
    servo: ServoConfig


def default_config_path() -> Path:
    """``configs/sim.toml`` of a source checkout, else the copy installed with the package."""
    here = Path(__file__).resolve().parents[2] / "configs" / "sim.toml"
    if here.is_file():
        return here
    return Path(sys.prefix) / "share" / "endoservo" / "configs" / "sim.toml"


def load_config(path: str | Path | None = None) -> Config:
    """Read and validate a TOML config; the embedded default when ``path`` is None."""
    path = Path(path) if path is not None else default_config_path()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read: {exc.strerror or exc}"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{path}: not valid TOML: {exc}"]) from None
    return parse_config(data, str(path))


# -- the reader: typed access with one message format ----------------------------------------
class _Table:
    """A TOML table being read; records errors and the keys it consumed."""

    def __init__(self, data: Any, path: str, source: str, errors: list[str]) -> None:
        self.path, self.source, self.errors = path, source, errors
        if not isinstance(data, dict):
            self.error("", data, "a table")
            data = {}
        self.data = data
        self.used: set[str] = set()

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, value: Any, expected: str) -> None:
        where = self.key(key) if key else (self.path or "(top level)")
        shown = "(missing)" if value is _MISSING else f"= {_show(value)}"
        self.errors.append(f"{self.source}: {where} {shown}: expected {expected}")

    def raw(self, key: str, default: Any = _MISSING, expected: str = "a value") -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            self.error(key, _MISSING, expected)
        return default

    def number(self, key: str, unit: str, lo: float = -math.inf, hi: float = math.inf,
               default: Any = _MISSING, lo_open: bool = False, integer: bool = False) -> Any:
        kind = "an integer" if integer else "a number"
        rng = _range_text(lo, hi, lo_open)
        expected = f"{kind}{f' in {unit}' if unit else ''}{rng}"
        value = self.raw(key, default, expected)
        if value is _MISSING or value is None:
            return None
        if not _is_number(value, integer):
            self.error(key, value, expected)
            return None
        value = int(value) if integer else float(value)
        too_low = value <= lo if lo_open else value < lo
        if not math.isfinite(value) or too_low or value > hi:
            self.error(key, value, expected)
            return None
        return value

    def string(self, key: str, choices: tuple[str, ...] | None = None,
               default: Any = _MISSING) -> str | None:
        expected = f"one of {', '.join(map(repr, choices))}" if choices else "a string"
        value = self.raw(key, default, expected)
        if value is _MISSING or value is None:
            return None
        if not isinstance(value, str) or not value or (choices and value not in choices):
            self.error(key, value, expected)
            return None
        return value

    def vector(self, key: str, n: int, unit: str, default: Any = _MISSING) -> tuple | None:
        expected = f"a list of {n} finite numbers{f' in {unit}' if unit else ''}"
        value = self.raw(key, default, expected)
        if value is _MISSING or value is None:
            return None
        if not (isinstance(value, list) and len(value) == n
                and all(_is_number(v) and math.isfinite(v) for v in value)):
            self.error(key, value, expected)
            return None
        return tuple(float(v) for v in value)

    def interval(self, key: str, unit: str, lo: float = -math.inf,
                 hi: float = math.inf) -> tuple[float, float] | None:
        expected = f"[min, max] in {unit} with min < max{_range_text(lo, hi, False)}"
        value = self.vector(key, 2, unit)
        if value is None:
            return None
        if not (value[0] < value[1] and value[0] >= lo and value[1] <= hi):
            self.error(key, list(value), expected)
            return None
        return value

    def table(self, key: str) -> _Table:
        return _Table(self.raw(key, expected="a table"), self.key(key), self.source,
                      self.errors)

    def finish(self) -> None:
        for key in sorted(set(self.data) - self.used):
            self.errors.append(f"{self.source}: {self.key(key)}: unknown key")


def _is_number(value: Any, integer: bool = False) -> bool:
    if isinstance(value, bool):
        return False
    return isinstance(value, int) if integer else isinstance(value, int | float)


def _range_text(lo: float, hi: float, lo_open: bool) -> str:
    if lo == -math.inf and hi == math.inf:
        return ""
    if hi == math.inf:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if lo == -math.inf:
        return f" <= {hi:g}"
    return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def _show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


# -- sections ------------------------------------------------------------------------------
_DISTORTION_TERMS = {"pinhole": 5, "fisheye": 4}


def _camera(t: _Table) -> CameraIntrinsics | None:
    model = t.string("model", tuple(_DISTORTION_TERMS))
    width = t.number("width_px", "pixels", 16, 16384, integer=True)
    height = t.number("height_px", "pixels", 16, 16384, integer=True)
    fx = t.number("fx_px", "pixels", 0, 1e5, lo_open=True)
    fy = t.number("fy_px", "pixels", 0, 1e5, lo_open=True)
    cx = t.number("cx_px", "pixels", 0, width or math.inf)
    cy = t.number("cy_px", "pixels", 0, height or math.inf)
    n_terms = _DISTORTION_TERMS.get(model or "", 0)
    names = "(k1, k2, p1, p2, k3)" if model == "pinhole" else "(k1, k2, k3, k4)"
    distortion = t.vector("distortion", n_terms, names) if n_terms else t.raw("distortion")
    t.finish()
    parts = (model, width, height, fx, fy, cx, cy, distortion)
    if any(p is None for p in parts) or not n_terms:
        return None
    intrinsics = CameraIntrinsics(model, width, height, fx, fy, cx, cy, distortion)
    try:
        camera = make_camera(intrinsics)
    except EstimatorError as exc:
        t.error("", t.data, f"a usable camera ({exc})")
        return None
    if not math.isfinite(camera.diagonal_fov_deg()):
        t.error("distortion", list(distortion),
                "a distortion that is one-to-one out to the image corners")
        return None
    return intrinsics


def _exit_pose(t: _Table) -> np.ndarray | None:
    position = t.vector("position_mm", 3, "mm")
    has_matrix, has_euler = "rotation" in t.data, "euler_xyz_deg" in t.data
    R = None
    if has_matrix == has_euler:
        t.error("", t.data, "exactly one of 'rotation' (3x3 matrix) or 'euler_xyz_deg'")
        t.used.update({"rotation", "euler_xyz_deg"})
    elif has_matrix:
        value = t.raw("rotation")
        ok = (isinstance(value, list) and len(value) == 3
              and all(isinstance(r, list) and len(r) == 3 and all(
                  _is_number(v) for v in r) for r in value))
        if ok and is_rotation(np.array(value, dtype=float)):
            R = np.array(value, dtype=float)
        else:
            t.error("rotation", value, "a 3x3 rotation matrix (orthonormal rows, det +1, "
                                       "to 1e-6)")
    else:
        angles = t.vector("euler_xyz_deg", 3, "degrees (intrinsic x-y'-z'')")
        if angles is not None:
            R = rotation_from_euler_xyz(np.radians(angles))
    t.finish()
    if position is None or R is None:
        return None
    return transform(R, np.array(position))


def _instrument(t: _Table, index: int) -> InstrumentGeometry | None:
    name = t.string("name")
    bending = t.number("bending_length_mm", "mm", 0, 500, lo_open=True)
    distal = t.number("distal_length_mm", "mm", 0, 500)
    tip = t.number("tip_offset_mm", "mm", 0, distal if distal is not None else 500)
    b_offset = t.number("b_offset_mm", "mm", 0, tip if tip is not None else 500, default=0.0)
    diameter = t.number("diameter_mm", "mm", 0, 50, lo_open=True)
    t.used.add("markers")  # read with [markers]
    T = _exit_pose(t.table("exit"))
    lt = t.table("limits")
    q1 = lt.interval("insertion_mm", "mm", 0, 1000)
    q2 = lt.interval("roll_rad", "rad", -2 * math.pi, 2 * math.pi)
    q3 = lt.interval("bending_rad", "rad", -math.pi, math.pi)
    lt.finish()
    t.finish()
    parts = (name, bending, distal, tip, b_offset, diameter, T, q1, q2, q3)
    if any(p is None for p in parts):
        return None
    limits = JointLimits((q1[0], q2[0], q3[0]), (q1[1], q2[1], q3[1]))
    try:
        return InstrumentGeometry(name, bending, distal, tip, diameter, T, limits, b_offset)
    except EstimatorError as exc:
        t.error("", t.data, f"a consistent geometry ({exc})")
        return None


def _tracker(t: _Table) -> tuple[TrackerSettings, float] | None:
    d = TrackerSettings()
    sigma = t.number("pixel_sigma_px", "pixels", 0, 100, lo_open=True, default=0.5)
    s1 = t.number("prior_insertion_std_mm", "mm", 0, 100, lo_open=True, default=d.prior_std[0])
    s2 = t.number("prior_roll_std_rad", "rad", 0, 10, lo_open=True, default=d.prior_std[1])
    s3 = t.number("prior_bending_std_rad", "rad", 0, 10, lo_open=True, default=d.prior_std[2])
    tau = t.number("offset_correlation_s", "s", 0, 3600, default=d.offset_correlation_s)
    iters = t.number("max_iterations", "", 1, 1000, integer=True, default=d.max_iterations)
    gate = t.number("gate_probability", "", 0.5, 1.0 - 1e-12, default=d.gate_probability)
    gate_scale = t.number("gate_prior_scale", "", 1, 100, default=d.gate_prior_scale)
    max_std = t.number("max_tip_std_mm", "mm", 0, 1000, lo_open=True,
                       default=d.max_tip_std_mm)
    t.finish()
    parts = (sigma, s1, s2, s3, tau, iters, gate, gate_scale, max_std)
    if any(p is None for p in parts):
        return None
    settings = TrackerSettings(prior_std=(s1, s2, s3), offset_correlation_s=tau,
                               max_iterations=iters,
                               gate_probability=gate, gate_prior_scale=gate_scale,
                               max_tip_std_mm=max_std)
    return settings, sigma


_JOINT_DEFAULTS = {
    JointKind.INSERTION: dict(gear_ratio=16.0, lead_mm_per_rev=2.0, max_speed_rpm=8000.0,
                              following_error_window=0.5),
    JointKind.ROLL: dict(gear_ratio=32.0, max_speed_rpm=8000.0, following_error_window=0.1),
    JointKind.BENDING: dict(gear_ratio=24.0, tendon_offset_mm=1.5, pulley_radius_mm=6.0,
                            max_speed_rpm=8000.0, following_error_window=0.1),
}
_JOINT_UNITS = {JointKind.INSERTION: "mm", JointKind.ROLL: "rad", JointKind.BENDING: "rad"}


def _bus_and_can(t: _Table, source: Path, instruments, names: list[str]) -> tuple | None:
    """``names``: every instrument name the file gives, valid instrument or not, so that a
    broken instrument does not turn its node ids into unknown keys."""
    interface = t.string("interface", INTERFACES, default="virtual")
    channel = t.string("channel", default="endoservo")
    bitrate = t.number("bitrate", "bit/s", 10_000, 1_000_000, integer=True, default=1_000_000)
    non_loopback = t.raw("allow_non_loopback", default=False)
    if not isinstance(non_loopback, bool):
        t.error("allow_non_loopback", non_loopback, "true or false")
    eds = t.string("eds", default="drives/endoservo_csp_drive.eds")
    rate = t.number("cycle_rate_hz", "Hz", 1, 2000, default=250.0)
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
    jt = t.table("joints") if "joints" in t.data else _Table({}, t.key("joints"), t.source,
                                                           t.errors)
    for kind, defaults in _JOINT_DEFAULTS.items():
        sub = jt.table(kind.value) if kind.value in jt.data else _Table(
            {}, jt.key(kind.value), t.source, t.errors)
        unit = _JOINT_UNITS[kind]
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
        if ids is _MISSING:
            continue
        if not (isinstance(ids, list) and len(ids) == 3 and all(
                _is_number(i, integer=True) and 1 <= i <= 127 for i in ids)):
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
    parts = (interface, channel, bitrate, eds, rate, hb, hb_timeout, fb_timeout, missed,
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
    settings = CanSettings(eds_path=(base / eds).resolve(), cycle_rate_hz=rate,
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


def _sim(t: _Table) -> SimSettings | None:
    t.used.add("shape")
    seed = t.number("seed", "", 0, 2**32 - 1, integer=True, default=0)
    q0 = t.vector("initial_q", 3, "[mm, rad, rad]", default=[15.0, 0.0, 0.3])
    bw = t.number("motor_bandwidth_hz", "Hz", 0, 1000, lo_open=True, default=40.0)
    damping = t.number("motor_damping", "", 0, 10, lo_open=True, default=1.0)
    accel = t.number("motor_max_accel_rev_s2", "rev/s^2", 0, 1e6, lo_open=True, default=5000.0)
    b1 = t.number("backlash_insertion_mm", "mm", 0, 20, default=1.0)
    b2 = t.number("backlash_roll_deg", "deg", 0, 90, default=6.0)
    b3 = t.number("backlash_bending_deg", "deg", 0, 90, default=8.0)
    tau = t.number("bending_time_constant_s", "s", 0, 10, default=0.06)
    friction = t.number("bending_friction_deg", "deg", 0, 45, default=0.5)
    drift = t.number("drift_bending_deg_per_min", "deg/min", -60, 60, default=0.0)
    drop = t.number("drop_tpdo_probability", "", 0, 1, default=0.0)
    t.finish()
    parts = (seed, q0, bw, damping, accel, b1, b2, b3, tau, friction, drift, drop)
    if any(p is None for p in parts):
        return None
    transmissions = (JointTransmission(backlash=b1),
                     JointTransmission(backlash=math.radians(b2)),
                     JointTransmission(backlash=math.radians(b3), time_constant_s=tau,
                                       friction=math.radians(friction),
                                       drift_per_s=math.radians(drift) / 60.0))
    return SimSettings(seed=seed, motor_bandwidth_hz=bw, motor_damping=damping,
                       motor_max_accel_rev_s2=accel, transmissions=transmissions,
                       initial_q=q0, drop_tpdo_probability=drop)


def _markers(t: _Table, raw_instruments) -> tuple[MarkerSet, ...] | None:
    """``[markers]``: band width, blob size, the palette; each instrument's colours at A, B, C
    by name (``instruments[i].markers``), by default the palette cyclically shifted by i."""
    width = t.number("width_mm", "mm", 0, 20, lo_open=True, default=2.0)
    min_area = t.number("min_area_px", "pixels", 1, 10_000, integer=True, default=6)
    palette = dict(PALETTE)
    if "palette" in t.data:
        pt = t.table("palette")
        for name in list(pt.data):
            ct = pt.table(name)
            bgr = ct.vector("color_bgr", 3, "BGR 0-255")
            lo = ct.vector("hsv_low", 3, "H 0-179, S 0-255, V 0-255")
            hi = ct.vector("hsv_high", 3, "H 0-179, S 0-255, V 0-255")
            ct.finish()
            values = [v for v in (bgr, lo, hi) if v is not None]
            if len(values) == 3 and all(0 <= x <= 255 for v in values for x in v) and \
                    lo[0] <= 179 and hi[0] <= 179:
                palette[name] = MarkerSpec(name, *(tuple(int(x) for x in v) for v in values))
            elif len(values) == 3:
                ct.error("", ct.data, "colour values in range (H <= 179, others <= 255)")
        pt.finish()
    t.finish()
    if width is None or min_area is None:
        return None
    names = tuple(palette)
    sets = []
    for i, item in enumerate(raw_instruments):
        chosen = item.get("markers") if isinstance(item, dict) else None
        if chosen is None:
            base = ("green", "blue", "yellow")
            chosen = [base[(k + i) % 3] for k in range(3)]
        if not (isinstance(chosen, list) and len(chosen) == 3 and all(
                isinstance(c, str) and c in palette for c in chosen)):
            t.errors.append(f"{t.source}: instruments[{i}].markers = {_show(chosen)}: expected "
                            f"3 colour names for A, B, C from {list(names)}")
            return None
        sets.append(MarkerSet(width, tuple(palette[c] for c in chosen), min_area))
    return tuple(sets)


def _shape(t: _Table) -> ShapeMismatch | None:
    e = t.number("curvature_variation", "fraction", 0, 0.9, default=0.0)
    deg = t.number("exit_play_deg", "deg", 0, 10, default=0.0)
    mm = t.number("exit_play_mm", "mm", 0, 5, default=0.0)
    t.finish()
    return None if None in (e, deg, mm) else ShapeMismatch(e, deg, mm)


def _servo(t: _Table) -> ServoConfig | None:
    dl, dm, ds = LawSettings(), MotionLimits(), SupervisorSettings()
    law = t.string("law", tuple(k.value for k in LawKind), default=dl.kind.value)
    gain = t.number("gain", "per frame", 0, 1, lo_open=True, default=dl.gain)
    damping = t.number("damping", "", 0, 10, default=dl.damping)
    backlash = t.raw("backlash_compensation", default=dl.backlash_compensation)
    if not isinstance(backlash, bool):
        t.error("backlash_compensation", backlash, "true or false")
        backlash = None
    b_gain = t.number("backlash_gain", "per frame", 0, 1, default=dl.backlash_gain)
    drift = t.vector("offset_drift", 3, "[mm, rad, rad] per frame",
                     default=list(dl.offset_drift))
    width = t.vector("backlash", 3, "[mm, rad, rad]", default=list(dl.backlash))
    lag = t.vector("tendon_lag_s", 3, "[s, s, s]", default=list(dl.lag_s))
    friction = t.vector("tendon_friction", 3, "[mm, rad, rad]", default=list(dl.friction))
    vel = t.vector("max_velocity", 3, "[mm/s, rad/s, rad/s]", default=list(dm.max_velocity))
    acc = t.vector("max_acceleration", 3, "[mm/s^2, rad/s^2, rad/s^2]",
                   default=list(dm.max_acceleration))
    jerk = t.vector("max_jerk", 3, "[mm/s^3, rad/s^3, rad/s^3]", default=list(dm.max_jerk))
    margin = t.vector("limit_margin", 3, "[mm, rad, rad]", default=list(dm.margin))
    c_vel = t.vector("crossing_velocity", 3, "[mm/s, rad/s, rad/s] (0: not split)",
                     default=list(dm.crossing_velocity))
    c_acc = t.vector("crossing_acceleration", 3, "[mm/s^2, rad/s^2, rad/s^2]",
                     default=list(dm.crossing_acceleration))
    c_jerk = t.vector("crossing_jerk", 3, "[mm/s^3, rad/s^3, rad/s^3]",
                      default=list(dm.crossing_jerk))
    est_to = t.number("estimate_timeout_s", "s", 0, 10, lo_open=True,
                      default=ds.estimate_timeout_s)
    tel_to = t.number("teleop_timeout_s", "s", 0, 10, lo_open=True, default=ds.teleop_timeout_s)
    tip_speed = t.number("tip_speed_mm_s", "mm/s", 0, 1000, lo_open=True,
                         default=ds.tip_speed_mm_s)
    low = t.number("singular_low", "", 1, 1e6, default=ds.singular_low)
    high = t.number("singular_high", "", 1, 1e6, default=ds.singular_high)
    t.finish()
    for key, v in (("max_velocity", vel), ("max_acceleration", acc), ("max_jerk", jerk)):
        if v is not None and not all(x > 0 for x in v):
            t.error(key, list(v), "three numbers > 0")
            return None
    if c_vel is not None and c_acc is not None and c_jerk is not None:
        for key, v in (("crossing_velocity", c_vel), ("crossing_acceleration", c_acc),
                       ("crossing_jerk", c_jerk)):
            if not all(x >= 0 for x in v):
                t.error(key, list(v), "three numbers >= 0")
                return None
        if any(v > 0 and not (a > 0 and j > 0) for v, a, j in zip(c_vel, c_acc, c_jerk,
                                                                  strict=True)):
            t.error("crossing_acceleration", list(c_acc), "a number > 0 (and crossing_jerk "
                    "too) for every joint with a crossing_velocity above 0")
            return None
    if margin is not None and not all(x >= 0 for x in margin):
        t.error("limit_margin", list(margin), "three numbers >= 0")
        return None
    if low is not None and high is not None and not low < high:
        t.error("singular_high", high, f"a condition number above singular_low = {low:g}")
        return None
    if drift is not None and not all(x >= 0 for x in drift):
        t.error("offset_drift", list(drift), "three numbers >= 0")
        return None
    for key, v, hi in (("backlash", width, dl.max_backlash), ("tendon_lag_s", lag, (1.0,) * 3),
                       ("tendon_friction", friction, (1.0, 0.2, 0.2))):
        if v is not None and not all(0 <= x <= h for x, h in zip(v, hi, strict=True)):
            t.error(key, list(v), "three numbers from 0 to " + ", ".join(f"{h:g}" for h in hi))
            return None
    parts = (law, gain, damping, backlash, b_gain, drift, width, lag, friction, vel, acc, jerk,
             margin, c_vel, c_acc, c_jerk, est_to, tel_to, tip_speed, low, high)
    if any(p is None for p in parts):
        return None
    return ServoConfig(
        law=LawSettings(kind=LawKind(law), gain=gain, damping=damping,
                        backlash_compensation=backlash, backlash_gain=b_gain,
                        offset_drift=drift, backlash=tuple(width), lag_s=tuple(lag),
                        friction=tuple(friction)),
        motion=MotionLimits(max_velocity=vel, max_acceleration=acc, max_jerk=jerk,
                            margin=margin, crossing_velocity=tuple(c_vel),
                            crossing_acceleration=tuple(c_acc), crossing_jerk=tuple(c_jerk)),
        supervisor=SupervisorSettings(estimate_timeout_s=est_to, teleop_timeout_s=tel_to,
                                      tip_speed_mm_s=tip_speed, singular_low=low,
                                      singular_high=high))


def parse_config(data: dict, source: str = "<config>") -> Config:
    """Validate a parsed TOML document; raises `ConfigError` listing every problem."""
    errors: list[str] = []
    top = _Table(data, "", source, errors)
    camera = _camera(top.table("camera"))
    raw = top.raw("instruments", expected="an array of [[instruments]] tables")
    instruments = []
    if raw is not _MISSING:
        if not isinstance(raw, list) or not raw:
            top.error("instruments", raw, "an array of [[instruments]] tables, at least one")
        else:
            for i, item in enumerate(raw):
                instruments.append(_instrument(_Table(item, f"instruments[{i}]", source,
                                                      errors), i))
    tracker = _tracker(_Table(top.raw("tracker", default={}), "tracker", source, errors))
    raw_names = [item.get("name") for item in raw if isinstance(item, dict)] \
        if isinstance(raw, list) else []
    can_parts = _bus_and_can(_Table(top.raw("can", default={}), "can", source, errors),
                             Path(source), instruments,
                             [n for n in raw_names if isinstance(n, str)])
    sim_table = _Table(top.raw("sim", default={}), "sim", source, errors)
    shape = _shape(sim_table.table("shape") if "shape" in sim_table.data else
                   _Table({}, "sim.shape", source, errors))
    sim = _sim(sim_table)
    markers = _markers(_Table(top.raw("markers", default={}), "markers", source, errors),
                       raw if isinstance(raw, list) else [])
    servo = _servo(_Table(top.raw("servo", default={}), "servo", source, errors))
    top.finish()
    names = [g.name for g in instruments if g is not None]
    if len(set(names)) != len(names):
        errors.append(f"{source}: instruments: names {names}: expected unique names")
    if errors:
        raise ConfigError(errors)
    bus, can_settings, drives = can_parts
    return Config(source=source, camera=camera, instruments=tuple(instruments),
                  tracker=tracker[0], pixel_sigma_px=tracker[1], bus=bus, can=can_settings,
                  drives=drives, sim=sim, markers=markers, shape=shape, servo=servo)


# -- printing ------------------------------------------------------------------------------
def format_config(config: Config) -> str:
    """The resolved config as TOML in the file's own keys, defaults filled in, with derived
    figures as comments; `parse_config` reads it back to an equal config."""
    c, t = config.camera, config.tracker
    fov = make_camera(c).diagonal_fov_deg()
    lines = [f"# resolved from {config.source}", "", "[camera]",
             f"model = {c.model!r}".replace("'", '"'),
             f"width_px = {c.width_px}", f"height_px = {c.height_px}",
             f"fx_px = {c.fx_px!r}", f"fy_px = {c.fy_px!r}",
             f"cx_px = {c.cx_px!r}", f"cy_px = {c.cy_px!r}",
             f"distortion = {list(c.distortion)!r}",
             f"# diagonal field of view {fov:.1f} deg",
             "", "[tracker]",
             f"pixel_sigma_px = {config.pixel_sigma_px!r}",
             f"prior_insertion_std_mm = {t.prior_std[0]!r}",
             f"prior_roll_std_rad = {t.prior_std[1]!r}",
             f"prior_bending_std_rad = {t.prior_std[2]!r}",
             f"offset_correlation_s = {t.offset_correlation_s!r}",
             f"max_iterations = {t.max_iterations}",
             f"gate_probability = {t.gate_probability!r}",
             f"gate_prior_scale = {t.gate_prior_scale!r}",
             f"max_tip_std_mm = {t.max_tip_std_mm!r}"]
    for k, g in enumerate(config.instruments):
        R, p = g.T_cam_exit[:3, :3], g.T_cam_exit[:3, 3]
        tilt = math.degrees(math.acos(float(np.clip(R[2, 2], -1, 1))))
        lo, hi = g.limits.lower, g.limits.upper
        lines += ["", "[[instruments]]", f'name = "{g.name}"',
                  f"bending_length_mm = {g.bending_length_mm!r}",
                  f"distal_length_mm = {g.distal_length_mm!r}",
                  f"tip_offset_mm = {g.tip_offset_mm!r}",
                  f"b_offset_mm = {g.b_offset_mm!r}",
                  f"diameter_mm = {g.diameter_mm!r}",
                  *([f"markers = {[m.name for m in config.markers[k].markers]!r}".replace(
                      "'", '"')] if config.markers else []),
                  "", "[instruments.exit]",
                  f"position_mm = {p.tolist()!r}",
                  f"rotation = {R.tolist()!r}",
                  f"# exit axis {tilt:.2f} deg from the optical axis",
                  "", "[instruments.limits]",
                  f"insertion_mm = {[lo[0], hi[0]]!r}",
                  f"roll_rad = {[lo[1], hi[1]]!r}",
                  f"bending_rad = {[lo[2], hi[2]]!r}"]
    lines += _format_can(config) + _format_sim(config.sim, config.shape)
    lines += _format_markers(config) + _format_servo(config.servo)
    return "\n".join(lines) + "\n"


def _format_servo(s: ServoConfig) -> list[str]:
    law, m, sup = s.law, s.motion, s.supervisor
    return ["", "[servo]", f'law = "{law.kind.value}"', f"gain = {law.gain!r}",
            f"damping = {law.damping!r}",
            f"backlash_compensation = {str(law.backlash_compensation).lower()}",
            f"backlash_gain = {law.backlash_gain!r}",
            f"offset_drift = {list(law.offset_drift)!r}",
            f"backlash = {list(law.backlash)!r}", f"tendon_lag_s = {list(law.lag_s)!r}",
            f"tendon_friction = {list(law.friction)!r}",
            f"max_velocity = {list(m.max_velocity)!r}",
            f"max_acceleration = {list(m.max_acceleration)!r}",
            f"max_jerk = {list(m.max_jerk)!r}", f"limit_margin = {list(m.margin)!r}",
            f"crossing_velocity = {list(m.crossing_velocity)!r}",
            f"crossing_acceleration = {list(m.crossing_acceleration)!r}",
            f"crossing_jerk = {list(m.crossing_jerk)!r}",
            f"estimate_timeout_s = {sup.estimate_timeout_s!r}",
            f"teleop_timeout_s = {sup.teleop_timeout_s!r}",
            f"tip_speed_mm_s = {sup.tip_speed_mm_s!r}",
            f"singular_low = {sup.singular_low!r}", f"singular_high = {sup.singular_high!r}"]


def _format_markers(config: Config) -> list[str]:
    if not config.markers:
        return []
    first = config.markers[0]
    lines = ["", "[markers]", f"width_mm = {first.width_mm!r}",
             f"min_area_px = {first.min_area_px}"]
    seen = {}
    for ms in config.markers:
        for spec in ms.markers:
            seen[spec.name] = spec
    for name, spec in seen.items():
        lines += ["", f"[markers.palette.{name}]", f"color_bgr = {list(spec.color_bgr)}",
                  f"hsv_low = {list(spec.hsv_low)}", f"hsv_high = {list(spec.hsv_high)}"]
    return lines


def _format_can(config: Config) -> list[str]:
    b, c = config.bus, config.can
    first = {d.joint: d for d in config.drives}
    lines = ["", "[can]", f'interface = "{b.interface}"', f'channel = "{b.channel}"',
             f"bitrate = {b.bitrate}", f"allow_non_loopback = {str(b.allow_non_loopback).lower()}",
             f'eds = "{c.eds_path.as_posix()}"', f"cycle_rate_hz = {c.cycle_rate_hz!r}",
             f"heartbeat_period_ms = {c.heartbeat_period_ms}",
             f"heartbeat_timeout_ms = {c.heartbeat_timeout_ms!r}",
             f"feedback_timeout_ms = {c.feedback_timeout_ms!r}",
             f"max_missed_feedback = {c.max_missed_feedback}",
             f"sdo_timeout_s = {c.sdo_timeout_s!r}",
             f'log = "{c.log_path.as_posix() if c.log_path else ""}"']
    if first:
        any_drive = next(iter(first.values()))
        lines += [f"encoder_counts_per_rev = {any_drive.encoder_counts_per_rev}",
                  f"following_error_timeout_ms = {any_drive.following_error_timeout_ms}"]
    for kind, d in first.items():
        unit = _JOINT_UNITS[kind]
        lines += ["", f"[can.joints.{kind.value}]", f"gear_ratio = {d.gear_ratio!r}",
                  f"max_speed_rpm = {d.max_speed_rpm!r}",
                  f"following_error_window_{unit} = {d.following_error_window!r}",
                  f"# {d.counts_per_unit:.6g} counts per {unit}"]
        for key in ("lead_mm_per_rev", "tendon_offset_mm", "pulley_radius_mm"):
            if key in _JOINT_DEFAULTS[kind]:
                lines.insert(len(lines) - 1, f"{key} = {getattr(d, key)!r}")
    lines += ["", "[can.nodes]"]
    for g in config.instruments:
        ids = [d.node_id for d in config.drives if d.instrument == g.name]
        lines.append(f"{g.name} = {ids}")
    return lines


def _format_sim(s: SimSettings, shape: ShapeMismatch) -> list[str]:
    t1, t2, t3 = s.transmissions
    return ["", "[sim.shape]", f"curvature_variation = {shape.curvature_variation!r}",
            f"exit_play_deg = {shape.exit_play_deg!r}", f"exit_play_mm = {shape.exit_play_mm!r}",
            "", "[sim]", f"seed = {s.seed}", f"initial_q = {list(s.initial_q)!r}",
            f"motor_bandwidth_hz = {s.motor_bandwidth_hz!r}",
            f"motor_damping = {s.motor_damping!r}",
            f"motor_max_accel_rev_s2 = {s.motor_max_accel_rev_s2!r}",
            f"backlash_insertion_mm = {t1.backlash!r}",
            f"backlash_roll_deg = {math.degrees(t2.backlash):.12g}",
            f"backlash_bending_deg = {math.degrees(t3.backlash):.12g}",
            f"bending_time_constant_s = {t3.time_constant_s!r}",
            f"bending_friction_deg = {math.degrees(t3.friction):.12g}",
            f"drift_bending_deg_per_min = {math.degrees(t3.drift_per_s) * 60.0:.12g}",
            f"drop_tpdo_probability = {s.drop_tpdo_probability!r}"]
