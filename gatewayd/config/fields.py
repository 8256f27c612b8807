"""`setting`, `section` and `Rule`: how a config key and a cross-key rule are declared.

Kept apart from the schema so that any component can declare its Settings dataclass with the same
metadata (the schema then nests it as a section), and the rules that tie its keys together beside it
(a module-level ``rules()`` returning `Rule` objects; `gatewayd.config.rules` collects them), without
import cycles: this module imports nothing of gatewayd.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field
from typing import Any


def setting(default: Any = MISSING, *, doc: str, unit: str = "", min: float | None = None,
            max: float | None = None, choices: tuple[Any, ...] | None = None,
            default_factory: Any = MISSING, example: str = "") -> Any:
    """A config key. ``min``/``max`` are inclusive; ``choices`` lists every allowed value."""
    meta = {"doc": doc, "unit": unit, "min": min, "max": max, "choices": choices, "example": example}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def section(cls: type, doc: str) -> Any:
    """A nested table. The section's own docstring documents it; ``doc`` is the one-liner in the index."""
    return field(default_factory=cls, metadata={"doc": doc, "section": True})


@dataclass(frozen=True, slots=True)
class Rule:
    """A constraint between keys. ``check`` returns what was expected when the config breaks it, else None.

    ``check`` receives the whole Config (dotted keys are absolute: "sensor.odr_hz"). The problem is
    reported on ``key``; the rule is skipped when ``key`` or any key in ``reads`` already has a
    problem of its own (its value was replaced by the default and would mislead).
    """

    key: str
    reads: tuple[str, ...]
    doc: str
    check: Callable[[Any], str | None]


def get_value(cfg: Any, key: str) -> Any:
    """The value of a dotted key in a Config (or any section object)."""
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


IDENTIFIER = re.compile(r"[A-Za-z0-9_-]+")


def identifier_problem(text: str) -> str | None:
    """Ids that become parts of zenoh keys and log names: letters, digits, '-' and '_' only."""
    return None if IDENTIFIER.fullmatch(text) else \
        "letters, digits, '-' and '_' only (it is part of zenoh keys and log names)"
