"""Configuration: the schema (`schema`), loading with file:key errors (`load`) and the generated docs (`doc`).

Names are imported lazily: components import `gatewayd.config.fields` to declare their Settings, and
the schema imports those components, so this package must not import the schema when it is loaded.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Config": "gatewayd.config.schema",
    "ConfigError": "gatewayd.config.load",
    "ConfigProblem": "gatewayd.config.load",
    "ProblemKind": "gatewayd.config.load",
    "load_config": "gatewayd.config.load",
    "loads_config": "gatewayd.config.load",
    "parse_config": "gatewayd.config.load",
    "resolve_config": "gatewayd.config.load",
    "apply_overrides": "gatewayd.config.load",
    "config_to_dict": "gatewayd.config.load",
    "dumps_toml": "gatewayd.config.load",
    "render_markdown": "gatewayd.config.doc",
    "render_default_toml": "gatewayd.config.doc",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'gatewayd.config' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
