"""The reader of one TOML table: typed access, every problem one line in one format.

A line names the file, the key, the value and what was expected (``configs/sim.toml:
servo.gain = 2.0: expected a number in per frame in (0, 1]``); the lines of a whole file are
collected before `ConfigError` is raised. A key a table does not read is an error: a typo
must not fall back to a default silently.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["MISSING", "Table", "is_number", "show"]

MISSING = object()


class Table:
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
        shown = "(missing)" if value is MISSING else f"= {show(value)}"
        self.errors.append(f"{self.source}: {where} {shown}: expected {expected}")

    def raw(self, key: str, default: Any = MISSING, expected: str = "a value") -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is MISSING:
            self.error(key, MISSING, expected)
        return default

    def number(self, key: str, unit: str, lo: float = -math.inf, hi: float = math.inf,
               default: Any = MISSING, lo_open: bool = False, integer: bool = False) -> Any:
        kind = "an integer" if integer else "a number"
        rng = range_text(lo, hi, lo_open)
        expected = f"{kind}{f' in {unit}' if unit else ''}{rng}"
        value = self.raw(key, default, expected)
        if value is MISSING or value is None:
            return None
        if not is_number(value, integer):
            self.error(key, value, expected)
            return None
        value = int(value) if integer else float(value)
        too_low = value <= lo if lo_open else value < lo
        if not math.isfinite(value) or too_low or value > hi:
            self.error(key, value, expected)
            return None
        return value

    def string(self, key: str, choices: tuple[str, ...] | None = None,
               default: Any = MISSING) -> str | None:
        expected = f"one of {', '.join(map(repr, choices))}" if choices else "a string"
        value = self.raw(key, default, expected)
        if value is MISSING or value is None:
            return None
        if not isinstance(value, str) or not value or (choices and value not in choices):
            self.error(key, value, expected)
            return None
        return value

    def vector(self, key: str, n: int, unit: str, default: Any = MISSING) -> tuple | None:
        expected = f"a list of {n} finite numbers{f' in {unit}' if unit else ''}"
        value = self.raw(key, default, expected)
        if value is MISSING or value is None:
            return None
        if not (isinstance(value, list) and len(value) == n
                and all(is_number(v) and math.isfinite(v) for v in value)):
            self.error(key, value, expected)
            return None
        return tuple(float(v) for v in value)

    def interval(self, key: str, unit: str, lo: float = -math.inf,
                 hi: float = math.inf) -> tuple[float, float] | None:
        expected = f"[min, max] in {unit} with min < max{range_text(lo, hi, False)}"
        value = self.vector(key, 2, unit)
        if value is None:
            return None
        if not (value[0] < value[1] and value[0] >= lo and value[1] <= hi):
            self.error(key, list(value), expected)
            return None
        return value

    def table(self, key: str) -> Table:
        """The sub-table ``key``. A missing one is said once: its own keys, read from an
        empty table, go unreported (their errors to a list nobody reads)."""
        value = self.raw(key, expected="a table")
        if value is MISSING:
            return Table({}, self.key(key), self.source, [])
        return Table(value, self.key(key), self.source, self.errors)

    def finish(self) -> None:
        for key in sorted(set(self.data) - self.used):
            self.errors.append(f"{self.source}: {self.key(key)}: unknown key")


def is_number(value: Any, integer: bool = False) -> bool:
    if isinstance(value, bool):
        return False
    return isinstance(value, int) if integer else isinstance(value, int | float)


def range_text(lo: float, hi: float, lo_open: bool) -> str:
    if lo == -math.inf and hi == math.inf:
        return ""
    if hi == math.inf:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if lo == -math.inf:
        return f" <= {hi:g}"
    return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."

