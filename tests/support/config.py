"""Config text for tests built over the schema instead of hand-written TOML.

``build_config`` takes nested and/or dotted overrides (``{"sensor.odr_hz": 104}`` or
``{"sensor": {"odr_hz": 104}}``) plus optional raw TOML ``extra`` merged into the same tables,
and returns TOML text that ``loads_config`` accepted: a key the schema does not know, or a value it
refuses, fails where the test builds its config, with the config error naming the key.
Only the overrides are written; every other setting keeps the schema's default.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from os import PathLike
from pathlib import PurePath
from typing import Any

from gatewayd.config.load import loads_config
from gatewayd.config.toml import dumps_toml

# the outputs a test that is not about them switches off (each needs a port, a bus or stdout)
ALL_OUTPUTS_OFF: dict[str, Any] = {f"outputs.{name}.enabled": False
                                   for name in ("jsonlines", "zenoh", "modbus", "canopen", "j1939", "web")}


def _plain(value: Any) -> Any:
    if isinstance(value, PurePath | PathLike):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def merge(into: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge ``overrides`` (nested tables, dotted keys or both) into ``into``; returns ``into``."""
    for key, value in overrides.items():
        *parents, leaf = str(key).split(".")
        node = into
        for p in parents:
            node = node.setdefault(p, {})
        if isinstance(value, Mapping) and isinstance(node.get(leaf), dict):
            merge(node[leaf], value)
        elif isinstance(value, Mapping):
            node[leaf] = merge({}, value)
        else:
            node[leaf] = _plain(value)
    return into


def build_config(*overrides: Mapping[str, Any], extra: str = "", validate: bool = True) -> str:
    """Valid gatewayd TOML text of the schema's defaults with ``overrides`` (later ones win) and the
    raw TOML ``extra`` applied; raises ``ConfigError`` when the schema refuses the result.

    ``validate=False`` is for the shared ``config_text`` helpers, whose callers load the text
    themselves and sometimes build a refused config on purpose (a SIGHUP with a bad file)."""
    data: dict[str, Any] = {}
    for o in overrides:
        merge(data, o)
    if extra.strip():
        merge(data, tomllib.loads(extra))
    text = dumps_toml(data) if data else ""
    if validate:
        loads_config(text, "<build_config>")  # the schema's checks, every rule included
    return text
