"""The schema, walked: every table and key of `Config` with its metadata, and how docs name types.

The docs (`gatewayd.config.doc`), the parser and the command layer see the schema through these.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Iterator
from dataclasses import MISSING, dataclass, fields, is_dataclass
from enum import Enum
from typing import Any, Union, get_args, get_origin, get_type_hints

from gatewayd.config.schema import Config
from gatewayd.config.toml import format_choices, format_number, is_hex_key


class _NoValue:
    def __repr__(self) -> str:
        return "NO_VALUE"


NO_VALUE: Any = _NoValue()



@functools.cache
def hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def strip_optional(tp: Any) -> tuple[Any, bool]:
    """(T, True) for ``T | None``; (tp, False) otherwise."""
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def array_of(tp: Any) -> Any | None:
    """The element type of ``tuple[T, ...]`` / ``list[T]``; None if tp is not a homogeneous array."""
    origin = get_origin(tp)
    args = get_args(tp)
    if origin is list and len(args) == 1:
        return args[0]
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def is_section_type(tp: Any) -> bool:
    return isinstance(tp, type) and is_dataclass(tp)


@dataclass(frozen=True, slots=True)
class SettingInfo:
    """One key of the schema with its metadata, as the docs, the dump and the command layer see it."""

    key: str  # dotted path, e.g. "sensor.bus.kind"
    name: str
    owner: type  # the section dataclass declaring it
    type: Any  # resolved type hint
    default: Any
    doc: str
    unit: str
    min: float | None
    max: float | None
    choices: tuple[Any, ...] | None
    example: str


@dataclass(frozen=True, slots=True)
class SectionInfo:
    """One table of the schema. ``array`` marks ``[[key]]`` (a tuple of sections)."""

    key: str  # "" for the top level
    cls: type
    doc: str  # the one-liner from section(...)
    array: bool = False


def field_default(f: Any) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return NO_VALUE


def iter_sections(cls: type = Config, prefix: str = "", doc: str = "",
                  array: bool = False) -> Iterator[SectionInfo]:
    """Every table, parents before children, in schema order."""
    yield SectionInfo(prefix, cls, doc or ((cls.__doc__ or "").strip().splitlines() or [""])[0], array)
    for f in fields(cls):
        tp, _ = strip_optional(hints(cls)[f.name])
        key = f"{prefix}.{f.name}" if prefix else f.name
        elem = array_of(tp)
        if is_section_type(tp):
            yield from iter_sections(tp, key, f.metadata.get("doc", ""))
        elif elem is not None and is_section_type(elem):
            yield from iter_sections(elem, key, f.metadata.get("doc", ""), array=True)


def iter_settings(cls: type = Config, prefix: str = "") -> Iterator[SettingInfo]:
    """The keys declared directly in one table (not its sub-tables), in schema order."""
    for f in fields(cls):
        tp = hints(cls)[f.name]
        base, _ = strip_optional(tp)
        elem = array_of(base)
        if is_section_type(base) or (elem is not None and is_section_type(elem)):
            continue
        m = f.metadata
        yield SettingInfo(f"{prefix}.{f.name}" if prefix else f.name, f.name, cls, tp, field_default(f),
                          m.get("doc", ""), m.get("unit", ""), m.get("min"), m.get("max"),
                          m.get("choices"), m.get("example", ""))


def all_settings() -> Iterator[SettingInfo]:
    """Every key of the whole schema (outside arrays of tables), in schema order."""
    for sec in iter_sections():
        if not sec.array and not any(a.array and sec.key.startswith(a.key + ".")
                                     for a in iter_sections() if a.array):
            yield from iter_settings(sec.cls, sec.key)


def type_name(tp: Any) -> str:
    """How the docs and messages name a type."""
    base, optional = strip_optional(tp)
    elem = array_of(base)
    if base is bool:
        name = "boolean"
    elif base is int:
        name = "integer"
    elif base is float:
        name = "float"
    elif base is str:
        name = "string"
    elif isinstance(base, type) and issubclass(base, Enum):
        name = "string" if all(isinstance(m.value, str) for m in base) else "integer"
    elif elem is not None:
        name = "array of tables" if is_section_type(elem) else f"array of {type_name(elem)}"
    elif get_origin(base) is tuple:
        name = f"array [{', '.join(type_name(a) for a in get_args(base))}]"
    elif get_origin(base) is dict:
        name = f"table of {type_name(get_args(base)[1])}"
    elif is_section_type(base):
        name = "table"
    else:
        name = getattr(base, "__name__", str(base))
    return f"{name} (optional)" if optional else name



def range_text(info: SettingInfo) -> str:
    """Allowed values of a key for the docs (units have their own column); "" when any value goes."""
    if info.choices is not None:
        return format_choices(tuple(info.choices), info.key)

    def n(x: float) -> str:
        return f"0x{int(x):02X}" if is_hex_key(info.key) else format_number(x)

    if info.min is not None and info.max is not None:
        return f"{n(info.min)} … {n(info.max)}"
    if info.min is not None:
        return f"≥ {n(info.min)}"
    if info.max is not None:
        return f"≤ {n(info.max)}"
    return ""
