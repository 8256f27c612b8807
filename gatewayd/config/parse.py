"""Checking parsed TOML against a Settings dataclass: every problem with file, key, value and expectation.

One pass (`_Parser`) converts values to the schema's types and records each problem instead of
stopping at the first, so one ``check-config`` run shows them all; a key with a bad value keeps its
default while the rest is checked.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from enum import Enum, StrEnum
from typing import Any, get_args, get_origin

from gatewayd.config.introspect import (
    NO_VALUE,
    all_settings,
    array_of,
    field_default,
    hints,
    is_section_type,
    iter_sections,
    strip_optional,
    type_name,
)
from gatewayd.config.toml import format_choices, format_number, format_value, is_hex_key


class ProblemKind(StrEnum):
    """What is wrong; the message wording depends on it."""

    FILE = "file"  # missing or unreadable file
    SYNTAX = "syntax"  # not valid TOML
    UNKNOWN_KEY = "unknown key"
    MISSING_KEY = "missing key"
    TYPE = "wrong type"
    RANGE = "out of range"
    CHOICE = "not allowed"
    RULE = "rule"  # a cross-key rule (RULES) or a component's own __post_init__ check


@dataclass(frozen=True, slots=True)
class ConfigProblem:
    """One thing wrong with a config: where (file, dotted key), what (value) and what was expected."""

    file: str
    key: str
    value: Any
    expected: str
    kind: ProblemKind = ProblemKind.RULE
    line: int | None = None
    column: int | None = None

    def __str__(self) -> str:
        if self.kind is ProblemKind.SYNTAX:
            where = f"line {self.line}, column {self.column}" if self.line else "end of file"
            return f"{self.file}: {where}: invalid TOML: {self.expected}"
        if self.kind is ProblemKind.FILE:
            return f"{self.file}: {self.expected}"
        head = f"{self.file}: {self.key}" if self.value is NO_VALUE else \
            f"{self.file}: {self.key} = {format_value(self.value, self.key)}"
        if self.kind is ProblemKind.UNKNOWN_KEY:
            what = "table" if isinstance(self.value, Mapping) else "key"
            return f"{head}: unknown {what}; {self.expected}"
        return f"{head}: expected {self.expected}"


class ConfigError(ValueError):
    """A config that cannot be used; `problems` lists everything found, one message line each."""

    def __init__(self, problems: list[ConfigProblem] | tuple[ConfigProblem, ...]) -> None:
        self.problems: tuple[ConfigProblem, ...] = tuple(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


_BAD: Any = object()


_EXPECT_TYPE = {"boolean": "true or false", "integer": "an integer", "float": "a number",
                "string": "a string", "table": "a table"}


def _expect_type(tp: Any) -> str:
    name = type_name(strip_optional(tp)[0])
    return _EXPECT_TYPE.get(name, "an " + name if name[0] in "aeiou" else "a " + name)


def _looks_numeric(s: str) -> bool:
    try:
        int(s, 0)
        return True
    except ValueError:
        pass
    try:
        float(s)
        return True
    except ValueError:
        return False


class _Parser:
    """One pass over a file's data: converts values to the schema's types and records every problem."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.problems: list[ConfigProblem] = []
        self.bad_keys: set[str] = set()

    def problem(self, key: str, value: Any, expected: str, kind: ProblemKind) -> Any:
        self.problems.append(ConfigProblem(self.source, key, value, expected, kind))
        self.bad_keys.add(key)
        return _BAD

    # sections ------------------------------------------------------------------------------------
    def section(self, cls: type, data: Any, prefix: str) -> Any:
        if not isinstance(data, Mapping):
            return self.problem(prefix, data, f"a table [{prefix}]", ProblemKind.TYPE)
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            key = f"{prefix}.{name}" if prefix else name
            f = known.get(name)
            if f is None:
                self.problem(key, value, _suggest(cls, prefix, name), ProblemKind.UNKNOWN_KEY)
                continue
            converted = self.value(value, hints(cls)[name], f.metadata, key)
            if converted is not _BAD:
                kwargs[name] = converted
        for name, f in known.items():
            key = f"{prefix}.{name}" if prefix else name
            if name not in data and field_default(f) is NO_VALUE:
                self.problem(key, NO_VALUE, f"a value ({type_name(hints(cls)[name])}): the key is required",
                             ProblemKind.MISSING_KEY)
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:  # a component's own __post_init__ check
            self.problem(prefix or "(top level)", NO_VALUE, str(exc), ProblemKind.RULE)
            try:
                return cls()
            except (TypeError, ValueError):
                return _BAD

    # values --------------------------------------------------------------------------------------
    def value(self, value: Any, tp: Any, meta: Mapping[str, Any], key: str) -> Any:
        base, _ = strip_optional(tp)
        elem = array_of(base)
        if is_section_type(base):
            return self.section(base, value, key)
        if elem is not None:
            if not isinstance(value, list):
                return self.problem(key, value, _expect_type(base), ProblemKind.TYPE)
            items = [self.value(v, elem, meta, f"{key}[{i}]") for i, v in enumerate(value)]
            if any(v is _BAD for v in items):
                self.bad_keys.add(key)
                return _BAD
            return tuple(items) if get_origin(base) is tuple else items
        if get_origin(base) is tuple:  # fixed-length tuple[A, B, C]
            args = get_args(base)
            if not isinstance(value, list) or len(value) != len(args):
                return self.problem(key, value, f"an array of {len(args)} values ({type_name(base)})",
                                    ProblemKind.TYPE)
            items = [self.value(v, a, meta, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args,
                                                                                          strict=True))]
            if any(v is _BAD for v in items):
                self.bad_keys.add(key)
                return _BAD
            return tuple(items)
        if get_origin(base) is dict:
            if not isinstance(value, Mapping):
                return self.problem(key, value, "a table", ProblemKind.TYPE)
            vt = get_args(base)[1]
            out = {str(k): self.value(v, vt, meta, f"{key}.{k}") for k, v in value.items()}
            return _BAD if any(v is _BAD for v in out.values()) else out
        converted = self.scalar(value, base, key)
        if converted is _BAD:
            return _BAD
        return self.check_meta(converted, meta, key, value)

    def scalar(self, value: Any, tp: Any, key: str) -> Any:
        expected = _expect_type(tp)
        hint = " (without quotes)" if isinstance(value, str) and _looks_numeric(value) else ""
        if tp is bool:
            if isinstance(value, bool):
                return value
            return self.problem(key, value, expected, ProblemKind.TYPE)
        if tp is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return value
            if hint and value.strip().lower().startswith(("0x", "0o", "0b")):
                hint = f" (write {value.strip()} without quotes: TOML reads hex, octal and binary integers)"
            return self.problem(key, value, expected + hint, ProblemKind.TYPE)
        if tp is float:
            if isinstance(value, int | float) and not isinstance(value, bool):
                if isinstance(value, float) and math.isnan(value):
                    return self.problem(key, value, "a number, not nan", ProblemKind.TYPE)
                return float(value)
            return self.problem(key, value, expected + hint, ProblemKind.TYPE)
        if tp is str:
            if isinstance(value, str):
                return value
            return self.problem(key, value, expected, ProblemKind.TYPE)
        if isinstance(tp, type) and issubclass(tp, Enum):
            try:
                return tp(value)
            except ValueError:
                return self.problem(key, value, "one of " + format_choices(tuple(m.value for m in tp), key),
                                    ProblemKind.CHOICE)
        if tp is Any:
            return value
        return self.problem(key, value, expected, ProblemKind.TYPE)

    def check_meta(self, value: Any, meta: Mapping[str, Any], key: str, raw: Any = NO_VALUE) -> Any:
        """Choices and range of a converted value; messages show ``raw``, the value as the file wrote it."""
        shown = value if raw is NO_VALUE else raw
        choices = meta.get("choices")
        unit = meta.get("unit") or ""
        if choices is not None and value not in choices:
            u = f" ({unit})" if unit else ""
            return self.problem(key, shown, f"one of {format_choices(tuple(choices), key)}{u}",
                                ProblemKind.CHOICE)
        lo, hi = meta.get("min"), meta.get("max")
        if isinstance(value, int | float) and not isinstance(value, bool) and (
                (lo is not None and value < lo) or (hi is not None and value > hi)):
            return self.problem(key, shown, _range_text(value, lo, hi, unit, key), ProblemKind.RANGE)
        return value


def _range_text(value: Any, lo: float | None, hi: float | None, unit: str, key: str = "") -> str:
    what = "an integer" if isinstance(value, int) else "a number"
    u = f" {unit}" if unit else ""

    def n(x: float) -> str:
        return f"0x{int(x):02X}" if is_hex_key(key) else format_number(x)

    if lo is not None and hi is not None:
        return f"{what} from {n(lo)}{u} to {n(hi)}{u}"
    if lo is not None:
        return f"{what} of at least {n(lo)}{u}"
    return f"{what} of at most {n(hi)}{u}"  # type: ignore[arg-type]


def _suggest(cls: type, prefix: str, name: str) -> str:
    """'did you mean ...?' for an unknown key: a near name in the same table, else the same name elsewhere."""
    here = [f.name for f in fields(cls)]
    close = difflib.get_close_matches(name, here, n=1, cutoff=0.6)
    if close:
        return f"did you mean {prefix + '.' if prefix else ''}{close[0]}?"
    keys = [s.key for s in all_settings()] + [s.key for s in iter_sections() if s.key]
    same = [k for k in keys if k.rsplit(".", 1)[-1] == name]
    if same:
        return f"did you mean {same[0]}? (it belongs in [{same[0].rsplit('.', 1)[0]}])" \
            if "." in same[0] else f"did you mean {same[0]}?"
    leaves = {k.rsplit(".", 1)[-1]: k for k in keys}
    close = difflib.get_close_matches(name, list(leaves), n=1, cutoff=0.75)
    if close:
        return f"did you mean {leaves[close[0]]}?"
    where = f"[{prefix}]" if prefix else "the top level"
    return f"known keys of {where}: {', '.join(here)}"


def parse_section(cls: type, data: Mapping[str, Any], source: str, prefix: str = "") -> Any:
    """Validate one table against any Settings dataclass declared with `setting` (no cross-key rules).

    For files other than the main config that reuse the same key declarations (e.g. a stored
    calibration); ``prefix`` is the dotted path used in messages.
    """
    parser = _Parser(source)
    obj = parser.section(cls, data, prefix)
    if parser.problems or obj is _BAD:
        raise ConfigError(parser.problems)
    return obj
