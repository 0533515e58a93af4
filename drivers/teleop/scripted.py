"""Scripted targets, as functions of time: built-ins and CSV files.

The built-ins, per instrument, around its start tip ``home`` (camera frame, mm):

- 0-2 s: hold at home (the loop closes, the estimate settles);
- ``eight`` (the default): a figure-eight (Gerono lemniscate) in the image plane at constant
  depth, its path speed ``speed_mm_s``, for ``eight_s``; ``circle``: a circle of radius
  ``eight_size_mm / 2`` through home at the same speed; ``steps``: no path, the steps only;
- then 5 mm steps, ``step_every_s`` apart: out along x (toward the optical axis) and back,
  out along y and back, so the target stays in the workspace.

A CSV script (`load_csv`) gives waypoints per instrument, linearly interpolated; two rows of
one instrument at the same time make a step. ``step_events`` lists every step as (time,
jump vector), so the report takes tracking figures over the continuous parts and settling
and overshoot over the steps.
"""

from __future__ import annotations

import csv
import logging
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .base import TeleopError, TeleopSample, TeleopSource

log = logging.getLogger(__name__)

BUILTINS = ("eight", "circle", "steps")


class ScriptError(TeleopError):
    """A teleop script that cannot be run: the file, the line and what is wrong."""


@dataclass(frozen=True)
class Script:
    home: np.ndarray
    shape: str = "eight"
    hold_s: float = 2.0
    eight_s: float = 10.0
    eight_size_mm: float = 6.0
    speed_mm_s: float = 5.0
    step_mm: float = 5.0
    step_every_s: float = 2.5
    step_axes: tuple[int, ...] = (0, 0, 1, 1)
    step_signs: tuple[float, ...] = (1.0, -1.0, -1.0, 1.0)
    x_toward_axis: float = 1.0  # sign of x that points toward the optical axis
    steps: list = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.shape not in BUILTINS:
            raise ScriptError(f"unknown built-in script {self.shape!r} (one of {BUILTINS})")
        t0 = self.hold_s + self._path_s
        self.steps.extend(t0 + self.step_every_s * (k + 0.5) for k in range(len(self.step_axes)))

    @property
    def _path_s(self) -> float:
        return 0.0 if self.shape == "steps" else self.eight_s

    @property
    def duration_s(self) -> float:
        return self.hold_s + self._path_s + self.step_every_s * (len(self.step_axes) + 0.5)

    @property
    def step_events(self) -> list[tuple[float, np.ndarray]]:
        out = []
        for ts, axis, sign in zip(self.steps, self.step_axes, self.step_signs, strict=True):
            jump = np.zeros(3)
            jump[axis] = sign * self.step_mm * (self.x_toward_axis if axis == 0 else 1.0)
            out.append((ts, jump))
        return out

    def _eight(self, u: float) -> np.ndarray:
        a = self.eight_size_mm
        if self.shape == "circle":  # through home, centred toward the optical axis
            r = a / 2
            return np.array([self.x_toward_axis * r * (1 - math.cos(u)), r * math.sin(u), 0.0])
        return np.array([a * math.sin(u), a * math.sin(u) * math.cos(u), 0.0])

    def _speed_per_u(self, u: float) -> float:
        a = self.eight_size_mm  # |d/du (a sin u, a sin u cos u)|
        if self.shape == "circle":
            return a / 2
        return a * math.hypot(math.cos(u), math.cos(2 * u))

    def table(self, dt: float, until_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Times (N,) and targets (N, 3) every ``dt``, up to the script's end (or
        ``until_s``, if sooner); the figure-eight's parameter is integrated along the way so
        its path speed stays ``speed_mm_s``."""
        end = self.duration_s if until_s is None else min(self.duration_s, until_s)
        times = np.arange(0.0, end + dt, dt)
        out = np.empty((times.size, 3))
        u = 0.0
        end_eight = self.hold_s + self._path_s
        for k, t in enumerate(times):
            p = np.asarray(self.home, float).copy()
            if self.hold_s < t <= end_eight:
                u += self.speed_mm_s * dt / max(self._speed_per_u(u), 1e-6)
            if t > self.hold_s:
                p += self._eight(u)
            for axis, sign, ts in zip(self.step_axes, self.step_signs, self.steps,
                                      strict=True):
                if t >= ts:
                    p[axis] += sign * self.step_mm * (self.x_toward_axis if axis == 0 else 1)
            out[k] = p
        return times, out


def default_script(homes: dict[str, np.ndarray], shape: str = "eight") -> dict[str, Script]:
    return {name: Script(home=np.asarray(home, float), shape=shape,
                         x_toward_axis=-1.0 if home[0] > 0 else 1.0)
            for name, home in homes.items()}


@dataclass(frozen=True, eq=False)
class CsvScript:
    """Waypoints of one instrument from a CSV file: ``times`` (N,), non-decreasing, and
    ``targets`` (N, 3) in the camera frame (mm). Between waypoints the target moves linearly;
    two waypoints at one time are a step; before the first and after the last it holds."""

    times: np.ndarray
    targets: np.ndarray
    hold_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    @property
    def step_events(self) -> list[tuple[float, np.ndarray]]:
        same = np.nonzero(np.diff(self.times) == 0.0)[0]
        return [(float(self.times[k]), self.targets[k + 1] - self.targets[k]) for k in same]

    def at(self, t: np.ndarray) -> np.ndarray:
        times, targets = self.times, self.targets
        k = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
        nxt = np.minimum(k + 1, len(times) - 1)
        span = times[nxt] - times[k]
        w = np.where(span > 0, (t - times[k]) / np.where(span > 0, span, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)[:, None]
        return targets[k] * (1 - w) + targets[nxt] * w

    def table(self, dt: float, until_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        end = self.duration_s if until_s is None else min(self.duration_s, until_s)
        times = np.arange(0.0, max(end, dt) + dt, dt)
        return times, self.at(times)


_ABSOLUTE = ("x_mm", "y_mm", "z_mm")
_RELATIVE = ("dx_mm", "dy_mm", "dz_mm")


def load_csv(path: str | Path, homes: dict[str, np.ndarray]) -> dict[str, CsvScript]:
    """A teleop script: a header row, then one waypoint per row.

    Columns ``time_s, instrument`` and either ``x_mm, y_mm, z_mm`` (camera frame) or
    ``dx_mm, dy_mm, dz_mm`` (from the instrument's start tip ``homes[instrument]``). Times
    start at 0 or later and never go back within an instrument; a time may appear twice (a
    step), not three times. Every instrument in ``homes`` needs at least one row. Anything
    else is a `ScriptError` naming the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScriptError(f"{path}: cannot read the teleop script: {exc}") from exc
    rows = csv.reader(text.splitlines())
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise ScriptError(f"{path}: empty teleop script") from None
    cols = _ABSOLUTE if set(_ABSOLUTE) <= set(header) else _RELATIVE
    need = ("time_s", "instrument") + cols
    missing = [c for c in need if c not in header]
    if missing or (set(_ABSOLUTE) <= set(header) and set(_RELATIVE) & set(header)):
        raise ScriptError(f"{path}:1: the header needs time_s, instrument and either "
                          f"{', '.join(_ABSOLUTE)} or {', '.join(_RELATIVE)}; got {header}")
    at = {c: header.index(c) for c in need}
    points: dict[str, list[tuple[float, np.ndarray]]] = {n: [] for n in homes}
    for lineno, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        where = f"{path}:{lineno}"
        if len(row) != len(header):
            raise ScriptError(f"{where}: {len(row)} fields, the header has {len(header)}")
        name = row[at["instrument"]].strip()
        if name not in points:
            raise ScriptError(f"{where}: unknown instrument {name!r} (the config has "
                              f"{sorted(points)})")
        try:
            t = float(row[at["time_s"]])
            xyz = np.array([float(row[at[c]]) for c in cols])
        except ValueError as exc:
            raise ScriptError(f"{where}: not a number: {exc}") from None
        if not (math.isfinite(t) and np.all(np.isfinite(xyz))):
            raise ScriptError(f"{where}: time and coordinates must be finite")
        if t < 0:
            raise ScriptError(f"{where}: time {t} s is before the start")
        seen = points[name]
        if seen and t < seen[-1][0]:
            raise ScriptError(f"{where}: time {t} s goes back (previous row of {name}: "
                              f"{seen[-1][0]} s)")
        if len(seen) >= 2 and t == seen[-1][0] == seen[-2][0]:
            raise ScriptError(f"{where}: a third row of {name} at {t} s (two make a step)")
        target = xyz if cols is _ABSOLUTE else np.asarray(homes[name], float) + xyz
        seen.append((t, target))
    empty = [n for n, p in points.items() if not p]
    if empty:
        raise ScriptError(f"{path}: no rows for instrument(s) {empty}")
    return {n: CsvScript(np.array([t for t, _ in p]), np.array([x for _, x in p]))
            for n, p in points.items()}


def make_scripts(which: str, homes: dict[str, np.ndarray]) -> dict:
    """``which``: a built-in name (`BUILTINS`) or the path of a CSV script."""
    if which in BUILTINS:
        return default_script(homes, which)
    if not which.lower().endswith(".csv"):
        raise ScriptError(f"teleop script {which!r} is neither a built-in {BUILTINS} nor a "
                          f".csv file")
    return load_csv(which, homes)


class ScriptedTeleop(TeleopSource):
    """Samples of the scripts, issued at every poll (a master device at the loop's rate).
    The figure-eight's phase is tabulated once, so a poll costs an interpolation; up to
    ``until_s`` (the run's length) when given, the script's own length at most.

    ``workspace``: each instrument's box (lower, upper corner, mm, C0); a target outside is
    clamped into it as a UDP target is, each clamped poll counted in ``counters`` and the
    first one warned of."""

    def __init__(self, scripts: dict[str, Script], dt: float, until_s: float | None = None,
                 workspace: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        self.scripts = scripts
        self.counters: Counter = Counter()
        self._tables = {}
        for name, s in scripts.items():
            times, targets = s.table(dt, until_s)
            clamped = np.zeros(len(times), bool)
            if workspace is not None and name in workspace:
                lo, hi = (np.asarray(c, float) for c in workspace[name])
                inside = np.clip(targets, lo, hi)
                clamped = np.any(inside != targets, axis=1)
                targets = inside
            # the step and the last index as plain numbers: numpy scalars cost a poll more
            self._tables[name] = (float(times[1] - times[0]), len(times) - 1, targets,
                                  clamped.tolist())

    def poll(self, t: float) -> dict[str, TeleopSample]:
        out = {}
        for name, (step, last, targets, clamped) in self._tables.items():
            k = min(int(round(t / step)), last)
            if clamped[k]:
                self._clamped(name, t)
            out[name] = TeleopSample(t, targets[k], True)
        return out

    def _clamped(self, name: str, t: float) -> None:
        self.counters["clamped"] += 1
        if self.counters["clamped"] == 1:
            log.warning("teleop script: %s's target at %.3f s is outside its workspace; "
                        "clamped into it (the polls clamped are counted)", name, t)

    @property
    def duration_s(self) -> float:
        return max(s.duration_s for s in self.scripts.values())
