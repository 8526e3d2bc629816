"""Declarative schemas for TOML configuration: types, ranges, defaults, and errors by key path.

A schema is a dict of key -> :class:`Option` or nested schema (a table), or :class:`TableList`
for arrays of tables (``[[phase]]``). :func:`validate` returns a plain dict with defaults filled in
and raises :class:`ConfigError` naming the file, the key path (``phase[1].dt_s``), the value and
what is allowed. Unknown keys are errors, so typos never pass silently.
"""

from __future__ import annotations

import math
import numbers
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REQUIRED = object()


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class Option:
    """One configuration value.

    Attributes:
        kind: ``float``, ``int``, ``str``, ``bool`` or ``list`` (of ``item``, see ``length``).
        default: value when absent; ``REQUIRED`` makes the key mandatory.
        low, high: numeric range, inclusive (``low`` exclusive with ``low_open``); for lists,
            the range of each entry.
        choices: allowed strings (for lists: of each entry).
        length: required list length (for vectors).
        broadcast: a single number stands for a list of ``length`` equal entries (vectors).
        doc: meaning and unit, shown in errors.
    """

    kind: type
    default: Any = REQUIRED
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    length: int | None = None
    item: type = float
    doc: str = ""
    low_open: bool = False
    broadcast: bool = False

    def _bounds(self) -> str:
        if self.low is None and self.high is None:
            return ""
        return f" in {'(' if self.low_open else '['}{self.low}, {self.high}]"

    def allowed(self) -> str:
        if self.kind is list:
            what = "numbers" if self.item is float else f"{self.item.__name__} values"
            each = (" from " + ", ".join(repr(c) for c in self.choices)) if self.choices else ""
            single = "a number or " if self.broadcast else ""
            count = self.length or "any number of"
            return f"{single}a list of {count} {what}{each}{self._bounds()}"
        if self.choices:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        return f"{self.kind.__name__}{self._bounds()}"

    def _outside(self, value) -> bool:
        below = self.low is not None and (value <= self.low if self.low_open else value < self.low)
        return below or self.high is not None and value > self.high

    def check(self, value: Any, path: str) -> Any:
        def fail(reason: str):
            doc = f" ({self.doc})" if self.doc else ""
            raise ConfigError(f"{path} = {value!r}: {reason}; allowed: {self.allowed()}{doc}")

        if self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                fail("not a number")
            value = float(value)
            if not math.isfinite(value):
                fail("not finite")
        elif self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                fail("not an integer")
        elif self.kind is list:
            numeric = self.item is float
            entries = value
            if (
                self.broadcast
                and numeric
                and isinstance(value, (int, float))
                and not isinstance(value, bool)
            ):
                entries = [value] * self.length
            if not isinstance(entries, list) or not all(
                (isinstance(v, (int, float)) and not isinstance(v, bool))
                if numeric
                else isinstance(v, self.item)
                for v in entries
            ):
                fail("not a list of the right kind")
            if numeric and not all(math.isfinite(v) for v in entries):
                fail("has non-finite entries")
            if self.length is not None and len(entries) != self.length:
                fail(f"has {len(entries)} entries")
            if self.choices is not None and any(v not in self.choices for v in entries):
                fail("unknown choice")
            if numeric and any(self._outside(v) for v in entries):
                fail("out of range")
            return [float(v) for v in entries] if numeric else list(entries)
        elif not isinstance(value, self.kind):
            fail(f"not a {self.kind.__name__}")
        if self.choices is not None and value not in self.choices:
            fail("unknown choice")
        if self._outside(value):
            fail("out of range")
        return value


@dataclass(frozen=True)
class TableList:
    """An array of tables (``[[name]]``), each validated by ``schema``; ``min_items`` required."""

    schema: dict
    min_items: int = 0
    doc: str = ""


@dataclass(frozen=True)
class FreeTable:
    """A table whose values are checked later by the consumer (e.g. solver parameters).

    ``keys``: the allowed keys (None: any key).
    """

    doc: str = ""
    default: dict = field(default_factory=dict)
    keys: tuple[str, ...] | None = None


def _check_keys(data: dict, allowed, path: str) -> None:
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(
            f"{where}{unknown[0]}: unknown key; allowed keys here: " + ", ".join(sorted(allowed))
        )


def validate(data: dict, schema: dict, path: str = "") -> dict:
    """Validate ``data`` against ``schema``; return it with defaults filled in."""
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'document'}: expected a table, got {type(data).__name__}")
    _check_keys(data, schema, path)
    out = {}
    for key, spec in schema.items():
        key_path = f"{path}.{key}" if path else key
        present = key in data
        if isinstance(spec, Option):
            if present:
                out[key] = spec.check(data[key], key_path)
            elif spec.default is REQUIRED:
                raise ConfigError(
                    f"{key_path}: missing; required: {spec.allowed()}"
                    + (f" ({spec.doc})" if spec.doc else "")
                )
            else:
                out[key] = spec.default
        elif isinstance(spec, TableList):
            items = data.get(key, [])
            if not isinstance(items, list):
                raise ConfigError(f"{key_path}: expected an array of tables ([[{key}]])")
            if len(items) < spec.min_items:
                raise ConfigError(f"{key_path}: needs at least {spec.min_items} [[{key}]] table(s)")
            out[key] = [
                validate(item, spec.schema, f"{key_path}[{i}]") for i, item in enumerate(items)
            ]
        elif isinstance(spec, FreeTable):
            value = data.get(key, spec.default)
            if not isinstance(value, dict):
                raise ConfigError(f"{key_path}: expected a table")
            if spec.keys is not None:
                _check_keys(value, spec.keys, key_path)
            out[key] = dict(value)
        else:
            out[key] = validate(data.get(key, {}), spec, key_path)
    return out


def read_toml(path: str | Path) -> dict:
    """The tables of a TOML file, unvalidated; ConfigError naming the file if unreadable."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder; allowed: a TOML file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start}); "
            "allowed: a UTF-8 TOML file"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_toml(path: str | Path, schema: dict) -> dict:
    """Read and validate a TOML file; errors are prefixed with the file name."""
    data = read_toml(path)
    try:
        return validate(data, schema)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def check_range(
    name: str, value: float, low: float, high: float, unit: str, low_inclusive: bool = True
) -> None:
    """Raise ValueError unless ``value`` is a number with ``low <= value <= high``
    (``low < value`` if not inclusive)."""
    bracket = "[" if low_inclusive else "("
    allowed = f"the allowed range {bracket}{low:g}, {high:g}] {unit}"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} = {value!r} is not a number; allowed: a number in {allowed}")
    ok = math.isfinite(value) and value <= high and (value >= low if low_inclusive else value > low)
    if not ok:
        raise ValueError(f"{name} = {value!r} is outside {allowed}")


def validate_ranges(params) -> None:
    """Check every field of a parameter dataclass named in its ``RANGES`` table
    (name -> (low, high, unit, low_inclusive))."""
    import dataclasses

    for f in dataclasses.fields(params):
        if f.name in params.RANGES:
            check_range(f.name, getattr(params, f.name), *params.RANGES[f.name])


def build_params(cls, values: dict, path: str):
    """Instantiate a parameter dataclass from a table, naming the key path in any error."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(
            f"{path}.{unknown[0]}: unknown parameter of {cls.__name__}; allowed: "
            + ", ".join(sorted(names))
        )
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: {exc}") from None
