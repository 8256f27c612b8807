"""TOML text of config values: literals for messages and docs, and the dump of a whole Config.

Knows TOML, not the schema: messages, docs and ``check-config --print`` all show values the way a
file writes them (0x6A for addresses, 26 rather than 26.0 in expectations).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import fields, is_dataclass
from enum import Enum
from typing import Any

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def is_hex_key(key: str) -> bool:
    """Bus addresses read best in hex (0x6A), in messages, dumps and docs alike."""
    return key.rsplit(".", 1)[-1].endswith("address")


def format_number(x: float | int) -> str:
    """A number as people write it in expectations: 26 rather than 26.0, 0.5, 1e-06."""
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def toml_string(s: str) -> str:
    """A TOML basic string literal."""
    out = ['"']
    for ch in s:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_key(name: str) -> str:
    return name if _BARE_KEY.fullmatch(name) else toml_string(name)


def format_value(value: Any, key: str = "") -> str:
    """A value as a TOML literal (so messages show what the file says): "i2c", 1666.0, 0x6C, true."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Enum):
        return format_value(value.value, key)
    if isinstance(value, int):
        return f"0x{value:02X}" if is_hex_key(key) and value >= 0 else str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v, key) for v in value) + "]"
    if isinstance(value, Mapping):
        text = "{ " + ", ".join(f"{toml_key(str(k))} = {format_value(v, f'{key}.{k}')}"
                                for k, v in value.items()) + " }"
        return text if len(text) <= 60 else "{ ... }"
    if is_dataclass(value) and not isinstance(value, type):
        return format_value(config_to_dict(value), key)
    return str(value)  # TOML dates and times


def _format_choice(value: Any, key: str) -> str:
    if isinstance(value, float | int) and not isinstance(value, bool) and not is_hex_key(key):
        return format_number(value)
    return format_value(value, key)


def format_choices(choices: tuple[Any, ...], key: str = "") -> str:
    return ", ".join(_format_choice(c, key) for c in choices)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dicts/lists/scalars (TOML and JSON types) of a Config or section; None values left out."""

    def conv(v: Any) -> Any:
        if is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in fields(v) if getattr(v, f.name) is not None}
        if isinstance(v, Enum):
            return v.value
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def _is_table(v: Any) -> bool:
    return isinstance(v, Mapping)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list | tuple) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def dumps_toml(data: Mapping[str, Any] | Any, _path: tuple[str, ...] = ()) -> str:
    """TOML text of a Config (or nested dict): what ``check-config --print`` shows; loads back equal."""
    if not isinstance(data, Mapping):
        data = config_to_dict(data)
    lines: list[str] = []
    dotted = ".".join(toml_key(p) for p in _path)
    scalars = [(k, v) for k, v in data.items() if not _is_table(v) and not _is_table_array(v)]
    tables = [(k, v) for k, v in data.items() if _is_table(v)]
    arrays = [(k, v) for k, v in data.items() if _is_table_array(v)]
    if _path and (scalars or not (tables or arrays)):
        lines.append(f"[{dotted}]")
    for k, v in scalars:
        lines.append(f"{toml_key(k)} = {format_value(v, '.'.join((*_path, k)))}")
    for k, v in tables:
        sub = dumps_toml(v, (*_path, k))
        if sub:
            lines.extend(["", sub] if lines else [sub])
    for k, items in arrays:
        for item in items:
            head = f"[[{'.'.join(toml_key(p) for p in (*_path, k))}]]"
            body = dumps_toml(item, (*_path, k)).split("\n")
            body = [ln for ln in body if ln != f"[{'.'.join(toml_key(p) for p in (*_path, k))}]"]
            lines.extend(["", head, *body])
    return "\n".join(lines).strip("\n") + ("\n" if not _path else "")
