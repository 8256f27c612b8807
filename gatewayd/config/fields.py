"""`setting` and `section`: how a config key is declared, with its doc, unit and allowed values.

Kept apart from the schema so that any component can declare its Settings dataclass with the same
metadata (the schema then nests it as a section) without import cycles.
"""

from __future__ import annotations

from dataclasses import MISSING, field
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
