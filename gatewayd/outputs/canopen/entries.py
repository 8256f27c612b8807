"""The records of the object dictionary: `Entry` (one sub-index), `Obj` (one index) and the data types.

Kept apart from the table (`od.py`) so the blocks the table is built from (`profile_objects.py`)
use the same records without importing the table itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from canopen.objectdictionary import (
    INTEGER16,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    VISIBLE_STRING,
)

RES = "resolution"  # scale marker: the value is in units of 6000h

TYPE_NAMES = {INTEGER16: "INTEGER16", INTEGER32: "INTEGER32", UNSIGNED8: "UNSIGNED8",
              UNSIGNED16: "UNSIGNED16", UNSIGNED32: "UNSIGNED32", VISIBLE_STRING: "VISIBLE_STRING"}
TYPES_BY_NAME = {v: k for k, v in TYPE_NAMES.items()}
TYPE_BITS = {INTEGER16: 16, INTEGER32: 32, UNSIGNED8: 8, UNSIGNED16: 16, UNSIGNED32: 32}
TYPE_RANGE = {INTEGER16: (-2**15, 2**15 - 1), INTEGER32: (-2**31, 2**31 - 1), UNSIGNED8: (0, 255),
              UNSIGNED16: (0, 65535), UNSIGNED32: (0, 2**32 - 1)}


@dataclass(frozen=True, slots=True)
class Entry:
    """One sub-index (sub 0 of a VAR)."""

    sub: int
    name: str
    type: int
    access: str  # "ro", "rw", "wo", "const"
    default: int | str = 0  # a str for strings, or "$NODEID+0x..." for node-ID relative COB-IDs
    pdo: bool = False
    low: int | None = None
    high: int | None = None
    key: str = ""  # config key shown by this entry
    scale: float | str = 1.0  # raw = config value * scale; RES = in 6000h units
    source: str = ""  # measured value written into the data store
    comm: str = ""  # communication parameter of the running node
    doc: str = ""
    choices: tuple[int, ...] = ()  # raw values allowed (in addition to low/high)


@dataclass(frozen=True, slots=True)
class Obj:
    index: int
    name: str
    kind: str  # "VAR", "RECORD", "ARRAY"
    entries: tuple[Entry, ...]
    doc: str = ""
    group: str = field(default="")

    def entry(self, sub: int) -> Entry | None:
        for e in self.entries:
            if e.sub == sub:
                return e
        return None


def var(index: int, name: str, typ: int, access: str, default: int | str = 0, doc: str = "",
         **kw: object) -> Obj:
    return Obj(index, name, "VAR", (Entry(0, name, typ, access, default, doc=doc, **kw),), doc)  # type: ignore[arg-type]


def count(n: int, access: str = "ro") -> Entry:
    return Entry(0, "Highest sub-index supported", UNSIGNED8, access, n)
