"""One declaration per config key: the file's name, unit, range, default and meaning.

A section's keys are a tuple of `Key`. From it the reader checks and reads the table
(`read_keys`), builds the section's settings (`build`), `format_config` prints it back
(`format_keys`) and `configs/README.md`'s tables are made (`markdown_table`; a test holds the
README to them). A key's ``attr`` is its place in the section's settings, a dotted path
through attributes, dict keys and tuple indexes (``transmissions.2.backlash``); its default is
read from there in the section's default settings, so the dataclass that uses a value is
where its default is written. ``scale`` turns the file's unit into the settings' (degrees in
the file, radians in the model).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .reader import MISSING, Table

__all__ = ["FROM_SETTINGS", "REQUIRED", "Key", "build", "default_of", "field_default",
           "format_keys",
           "get_path", "markdown_table", "read_keys", "set_path"]

REQUIRED = object()  # the file must give the key
FROM_SETTINGS = object()  # the default is the section's default settings at ``attr``

Bound = float | str | tuple[float, ...]  # a str names a key read before in the same table


@dataclass(frozen=True)
class Key:
    """One key of a TOML table.

    ``kind``: ``number``, ``integer``, ``vector`` (``n`` numbers, ``lo``/``hi`` bound each;
    ``hi`` may give one bound per element), ``bool``, ``string``, ``choice`` (one of
    ``choices``) or ``custom`` (declared for the documentation and the printing, read by the
    section's own code). ``shown``: the README's default when the value alone would mislead.
    """

    name: str
    unit: str
    doc: str
    attr: str | None = None
    kind: str = "number"
    lo: Bound = -math.inf
    hi: Bound = math.inf
    lo_open: bool = False
    n: int = 3
    choices: tuple[str, ...] = ()
    scale: float = 1.0
    default: Any = FROM_SETTINGS
    shown: str | None = None

    def file_value(self, model_value: Any) -> Any:
        """The settings' value in the file's unit and type."""
        if isinstance(model_value, enum.Enum):
            return model_value.value
        if self.kind == "vector":
            return [float(x) / self.scale for x in model_value]
        if self.kind == "number" and self.scale != 1.0:
            return float(model_value) / self.scale
        return model_value

    def model_value(self, file_value: Any, current: Any) -> Any:
        """The file's value as the settings hold it (``current``: what is there now)."""
        if isinstance(current, enum.Enum):
            return type(current)(file_value)
        if self.kind == "vector":
            return tuple(x * self.scale for x in file_value)
        if self.kind == "number" and self.scale != 1.0:
            return file_value * self.scale
        return file_value


def get_path(obj: Any, path: str) -> Any:
    for part in path.split("."):
        if isinstance(obj, Mapping):
            obj = obj[part]
        elif isinstance(obj, tuple):
            obj = obj[int(part)]
        else:
            obj = getattr(obj, part)
    return obj


def set_path(obj: Any, path: str, value: Any) -> Any:
    """A copy of ``obj`` (frozen dataclasses, dicts, tuples) with ``value`` at ``path``."""
    head, _, rest = path.partition(".")
    if isinstance(obj, Mapping):
        new = set_path(obj[head], rest, value) if rest else value
        return {**obj, head: new}
    if isinstance(obj, tuple):
        i = int(head)
        new = set_path(obj[i], rest, value) if rest else value
        return obj[:i] + (new,) + obj[i + 1:]
    new = set_path(getattr(obj, head), rest, value) if rest else value
    return dataclasses.replace(obj, **{head: new})


def field_default(cls: type, name: str) -> Any:
    """A dataclass field's default: for a key whose settings cannot be built without the
    file (a drive needs its node id), the default still written once, where it is used."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is dataclasses.MISSING:
        raise TypeError(f"{cls.__name__}.{name} has no default")
    return f.default


def default_of(key: Key, base: Any = None) -> Any:
    """The key's default in the file's unit; `REQUIRED` when the file must give it."""
    if key.default is not FROM_SETTINGS:
        return key.default
    if key.attr is None or base is None:
        raise TypeError(f"{key.name}: a default from the settings needs attr and settings")
    return key.file_value(get_path(base, key.attr))


def _bound(bound: Bound, values: dict[str, Any], fallback: float) -> Any:
    if isinstance(bound, str):
        v = values.get(bound)
        return fallback if v is None else v
    return bound


def _read_vector(t: Table, key: Key, default: Any) -> tuple | None:
    v = t.vector(key.name, key.n, key.unit, default=default)
    if v is None:
        return None
    lo = key.lo if isinstance(key.lo, int | float) else -math.inf
    his = key.hi if isinstance(key.hi, tuple) else (key.hi,) * key.n
    too_low = (lambda x: x <= lo) if key.lo_open else (lambda x: x < lo)
    if any(too_low(x) or x > h for x, h in zip(v, his, strict=True)):
        word = "three" if key.n == 3 else str(key.n)
        if all(h == math.inf for h in his):
            expected = f"{word} numbers {'>' if key.lo_open else '>='} {lo:g}"
        else:
            expected = f"{word} numbers from {lo:g} to " + ", ".join(f"{h:g}" for h in his)
        t.error(key.name, list(v), expected)
        return None
    return v


def read_keys(t: Table, keys: tuple[Key, ...], base: Any = None) -> dict[str, Any] | None:
    """Every key of ``keys`` read from ``t`` in the file's units (defaults from ``base``, the
    section's default settings); None when any is wrong (each problem is in ``t.errors``).
    ``custom`` keys are left to the caller; so is `Table.finish`."""
    values: dict[str, Any] = {}
    ok = True
    for key in keys:
        if key.kind == "custom":
            continue
        default = default_of(key, base)
        default = MISSING if default is REQUIRED else default
        if isinstance(default, tuple):
            default = list(default)
        if key.kind in ("number", "integer"):
            v = t.number(key.name, key.unit, _bound(key.lo, values, -math.inf),
                         _bound(key.hi, values, math.inf), default=default,
                         lo_open=key.lo_open, integer=key.kind == "integer")
        elif key.kind == "vector":
            v = _read_vector(t, key, default)
        elif key.kind == "bool":
            v = t.raw(key.name, default=default, expected="true or false")
            if v is not MISSING and not isinstance(v, bool):
                t.error(key.name, v, "true or false")
                v = None
        elif key.kind in ("string", "choice"):
            v = t.string(key.name, key.choices or None, default=default)
        else:
            raise ValueError(f"{key.name}: unknown kind {key.kind!r}")
        if v is None or v is MISSING:
            ok = False
            continue
        values[key.name] = v
    return values if ok else None


def build(base: Any, keys: tuple[Key, ...], values: dict[str, Any]) -> Any:
    """``base`` with every key that has an ``attr`` set from ``values``."""
    for key in keys:
        if key.attr is not None and key.name in values:
            base = set_path(base, key.attr, key.model_value(values[key.name],
                                                            get_path(base, key.attr)))
    return base


# TOML basic strings: the quote, the backslash and every control character escaped
_TOML_ESCAPES = {chr(c): f"\\u{c:04X}" for c in [*range(0x20), 0x7F]} | {
    "\\": "\\\\", '"': '\\"', "\t": "\\t", "\n": "\\n", "\r": "\\r"}


def toml_value(value: Any, scaled: bool = False) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return '"' + "".join(_TOML_ESCAPES.get(ch, ch) for ch in value) + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v, scaled) for v in value) + "]"
    if isinstance(value, float) and scaled:
        return f"{value:.12g}" if math.isfinite(value) else repr(value)
    return repr(value)


def format_keys(keys: tuple[Key, ...], settings: Any,
                extra: dict[str, Any] | None = None) -> list[str]:
    """``key = value`` lines of the resolved ``settings`` (``extra``: the values of keys
    without an ``attr``, by name; a key in neither is left out)."""
    lines = []
    for key in keys:
        if extra is not None and key.name in extra:
            value = extra[key.name]
        elif key.attr is not None:
            value = key.file_value(get_path(settings, key.attr))
        else:
            continue
        lines.append(f"{key.name} = {toml_value(value, key.scale != 1.0)}")
    return lines


def _shown_default(key: Key, base: Any) -> str:
    if key.shown is not None:
        return key.shown
    value = default_of(key, base)
    if value is REQUIRED:
        return "required"
    text = toml_value(value, scaled=True)
    return f"`{text}`" if isinstance(value, str) else text


def _num(x: float) -> str:
    if x == int(x) and abs(x) < 1e12:
        return str(int(x))
    return f"{x:g}"


def _range_cell(key: Key) -> str:
    """The range in the README's words: ``> 0``, ``0–10``, ``(0, 1]``, a bound by key name."""
    def side(b: Bound) -> str:
        return f"`{b}`" if isinstance(b, str) else _num(b)  # type: ignore[arg-type]
    lo, hi = key.lo, key.hi
    if isinstance(hi, tuple):
        return f"each from {side(lo)} to " + ", ".join(_num(h) for h in hi)
    lo_inf = not isinstance(lo, str) and lo == -math.inf
    hi_inf = not isinstance(hi, str) and hi == math.inf
    each = "each " if key.kind == "vector" else ""
    if lo_inf and hi_inf:
        return ""
    if hi_inf:
        return f"{each}{'>' if key.lo_open else '≥'} {side(lo)}"
    if lo_inf:
        return f"{each}≤ {side(hi)}"
    return f"{each}{'(' if key.lo_open else '['}{side(lo)}, {side(hi)}]"


def _unit_cell(key: Key) -> str:
    unit = key.unit or "—"
    if key.kind not in ("number", "integer", "vector"):
        return unit
    parts = [p for p in ("integer" if key.kind == "integer" else "", _range_cell(key)) if p]
    return f"{unit}; {' '.join(parts)}" if parts else unit


def markdown_table(keys: tuple[Key, ...], base: Any = None) -> str:
    """The README's table of a section: key, unit (and range), default, meaning."""
    rows = ["| key | unit | default | meaning |", "| --- | --- | --- | --- |"]
    for key in keys:
        rows.append(f"| `{key.name}` | {_unit_cell(key)} | {_shown_default(key, base)} "
                    f"| {key.doc} |")
    return "\n".join(rows)
