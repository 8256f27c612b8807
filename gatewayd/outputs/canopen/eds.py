"""The EDS (CiA 306) and the Markdown object table, both generated from `od.OBJECTS`.

Deterministic text, so a test can check that the committed docs/gatewayd.eds and docs/canopen.md
are current: the FileInfo creation and modification stamps are constants here (CiA 306 formats
hh:mm(AM|PM) and mm-dd-yyyy), moved by hand when the object dictionary changes. ``$NODEID`` stays
symbolic in the EDS, as CiA 306 allows, so one file serves every node-ID.
"""

from __future__ import annotations

from gatewayd import __version__
from gatewayd.outputs.can_settings import BITRATES
from gatewayd.outputs.canopen.doc_text import INTRO, OUTRO
from gatewayd.outputs.canopen.entries import TYPE_NAMES, Entry, Obj
from gatewayd.outputs.canopen.od import OBJECTS, group_of

_OBJECT_TYPE = {"VAR": 0x7, "ARRAY": 0x8, "RECORD": 0x9}
CREATED = ("09:00AM", "01-15-2025")  # (time, date) of the first EDS
MODIFIED = ("10:00AM", "06-02-2025")  # the last change of the object dictionary (1016h, 2100h.8, 2500h)
_BAUD_KEYS = {10_000: 10, 20_000: 20, 50_000: 50, 125_000: 125, 250_000: 250, 500_000: 500, 800_000: 800,
              1_000_000: 1000}


def _value(v: int | str, typ: int) -> str:
    """Unsigned values in hex, signed ones in decimal (both are valid CiA 306 numbers)."""
    if isinstance(v, str):
        return v
    name = TYPE_NAMES.get(typ, "")
    if name.startswith("INTEGER"):
        return str(v)
    return f"0x{v:08X}" if name == "UNSIGNED32" else f"0x{v:X}"  # full width: what CiA 306 tools expect


def _entry_lines(e: Entry, name: str) -> list[str]:
    lines = [f"ParameterName={name}", "ObjectType=0x7", f"DataType=0x{e.type:04X}",
             f"AccessType={e.access}", f"DefaultValue={_value(e.default, e.type)}",
             f"PDOMapping={int(e.pdo)}"]
    if e.low is not None:
        lines.append(f"LowLimit={_value(e.low, e.type)}")
    if e.high is not None:
        lines.append(f"HighLimit={_value(e.high, e.type)}")
    return lines


def _object_lines(obj: Obj) -> list[str]:
    idx = f"{obj.index:04X}"
    if obj.kind == "VAR":
        return [f"[{idx}]", *_entry_lines(obj.entries[0], obj.name), ""]
    out = [f"[{idx}]", f"ParameterName={obj.name}", f"ObjectType=0x{_OBJECT_TYPE[obj.kind]:X}",
           f"SubNumber={len(obj.entries)}", ""]
    for e in obj.entries:
        out += [f"[{idx}sub{e.sub:X}]", *_entry_lines(e, e.name), ""]
    return out


def generate_eds() -> str:
    """The EDS text of the gatewayd node."""
    lines = [
        "[FileInfo]", "FileName=gatewayd.eds", "FileVersion=1", "FileRevision=1", "EDSVersion=4.0",
        "Description=gatewayd tilt gateway: CiA 410 inclinometer (generated from "
        "gatewayd/outputs/canopen/od.py; do not edit)",
        f"CreationTime={CREATED[0]}", f"CreationDate={CREATED[1]}", "CreatedBy=gatewayd",
        f"ModificationTime={MODIFIED[0]}", f"ModificationDate={MODIFIED[1]}", "ModifiedBy=gatewayd", "",
        "[DeviceInfo]", "VendorName=gatewayd", "VendorNumber=0x0", "ProductName=gatewayd tilt gateway",
        "ProductNumber=0x410", f"RevisionNumber=0x{_revision():X}", f"OrderCode=gatewayd-{__version__}",
    ]
    for rate in BITRATES:
        if rate in _BAUD_KEYS:
            lines.append(f"BaudRate_{_BAUD_KEYS[rate]}=1")
    lines += ["SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
              "DynamicChannelsSupported=0", "GroupMessaging=0", "NrOfRXPDO=0", "NrOfTXPDO=4",
              "LSS_Supported=1", "",
              "[DummyUsage]", *(f"Dummy000{i}=0" for i in range(1, 8)), "",
              "[Comments]", "Lines=0", ""]
    mandatory = [o for o in OBJECTS if o.index in (0x1000, 0x1001, 0x1018)]
    optional = [o for o in OBJECTS if o not in mandatory and group_of(o.index) != "manufacturer"]
    manufacturer = [o for o in OBJECTS if group_of(o.index) == "manufacturer"]
    for title, objs in (("MandatoryObjects", mandatory), ("OptionalObjects", optional),
                        ("ManufacturerObjects", manufacturer)):
        lines += [f"[{title}]", f"SupportedObjects={len(objs)}",
                  *(f"{i}=0x{o.index:04X}" for i, o in enumerate(objs, 1)), ""]
        for o in objs:
            lines += _object_lines(o)
    return "\n".join(lines).rstrip("\n") + "\n"


def _revision() -> int:
    parts = [*(int(p) for p in __version__.split(".")[:2] if p.isdigit()), 0, 0]
    return (parts[0] << 16) | parts[1]


def generate_markdown() -> str:
    """docs/canopen.md: the object table and the device behaviour, for PLC programmers."""
    rows = ["| Index | Sub | Name | Type | Access | PDO | Default | Meaning |",
            "|---|---|---|---|---|---|---|---|"]
    for obj in OBJECTS:
        for e in obj.entries:
            name = obj.name if obj.kind == "VAR" else f"{obj.name}: {e.name}"
            link = f" (config `{e.key}`)" if e.key else ""
            rows.append(f"| {obj.index:04X}h | {e.sub} | {name} | {TYPE_NAMES[e.type]} | {e.access} | "
                        f"{'yes' if e.pdo else ''} | {_value(e.default, e.type)} | {e.doc}{link} |")
    return INTRO + "\n".join(rows) + "\n" + OUTRO
