"""The profile objects of the CANopen device (2400h measured, 2401h settings); od.py adds them in one line.

2400h entries are PDO-mappable and refreshed for every result; 2401h entries are config keys written
through the command layer (validated like the file). EMCY 5030h is raised while any profile alarm
is at trip (and cleared with it), beside the device's own 5010h/5020h limits.
"""

from __future__ import annotations

import math
from typing import Any

from gatewayd.codes import SOLAR_MODE_CODES
from gatewayd.outputs.canopen.entries import TYPES_BY_NAME, Entry, Obj, count

EMCY_PROFILE_TRIP = 0x5030
INT16_NA, INT32_NA = -0x8000, -0x8000_0000

# (sub, name, type name, source attribute path on the ProfileReport, scale, doc)
MEASURED: tuple[tuple[int, str, str, str, float, str], ...] = (
    (1, "Warn bits", "UNSIGNED16", "@warn", 1, "bit per alarm at warn or trip (docs/profiles.md order)"),
    (2, "Trip bits", "UNSIGNED16", "@trip", 1, "bit per alarm at trip"),
    (3, "Alarm level", "UNSIGNED8", "@level", 1, "0 ok, 1 warn, 2 trip"),
    (4, "Level reached", "UNSIGNED8", "leveling.level_reached", 1, "leveling: 1 = inside the deadband"),
    (5, "Leveling error long", "INTEGER32", "leveling.error_long_deg", 1000, "0.001 deg"),
    (6, "Leveling error lat", "INTEGER32", "leveling.error_lat_deg", 1000, "0.001 deg"),
    (7, "Stability margin", "INTEGER16", "rollover.margin_pct", 10, "rollover: 0.1 %"),
    (8, "Roll rate", "INTEGER16", "rollover.roll_rate_dps", 100, "rollover: 0.01 dps (dynamic mode)"),
    (9, "Lateral load angle", "INTEGER32", "rollover.lateral_deg", 1000, "rollover: 0.001 deg"),
    (10, "Rollover events", "UNSIGNED16", "rollover.event_count", 1, "events in the log"),
    (11, "Tracker rotation", "INTEGER32", "solar.rotation_deg", 1000, "solar: 0.001 deg, + = west-facing"),
    (12, "Tracker target", "INTEGER32", "solar.target_deg", 1000, "solar: 0.001 deg"),
    (13, "Tracking error", "INTEGER32", "solar.tracking_error_deg", 1000, "solar: 0.001 deg"),
    (14, "Tracker mode", "UNSIGNED8", "solar.mode", 1, "0 night, 1 tracking, 2 backtracking, 3 wind stow"),
)

# (sub, name, type name, config key, scale, doc)
SETTINGS: tuple[tuple[int, str, str, str, float, str], ...] = (
    (1, "Slope long warn", "INTEGER32", "profiles.alarms.slope_long.warn", 100, "0.01 deg"),
    (2, "Slope long trip", "INTEGER32", "profiles.alarms.slope_long.trip", 100, "0.01 deg"),
    (3, "Slope lat warn", "INTEGER32", "profiles.alarms.slope_lat.warn", 100, "0.01 deg"),
    (4, "Slope lat trip", "INTEGER32", "profiles.alarms.slope_lat.trip", 100, "0.01 deg"),
    (5, "Rollover margin warn", "UNSIGNED16", "profiles.rollover.margin.warn", 10, "0.1 %"),
    (6, "Rollover margin trip", "UNSIGNED16", "profiles.rollover.margin.trip", 10, "0.1 %"),
    (7, "Leveling state", "UNSIGNED8", "profiles.leveling.state", 1, "0 deployed, 1 stowed"),
    (8, "Wind stow", "UNSIGNED8", "profiles.solar.wind_stow", 1, "1 = stow"),
)

_NA = {"INTEGER16": INT16_NA, "INTEGER32": INT32_NA, "UNSIGNED8": 0xFF, "UNSIGNED16": 0xFFFF}
_LIMIT = {"INTEGER16": (-0x7FFF, 0x7FFF), "INTEGER32": (-0x7FFF_FFFF, 0x7FFF_FFFF), "UNSIGNED8": (0, 0xFE),
          "UNSIGNED16": (0, 0xFFFE)}


def objects() -> list[Obj]:
    """The two records 2400h and 2401h."""
    m = Obj(0x2400, "Profile alarms and quantities", "RECORD", (
        count(len(MEASURED)),
        *(Entry(sub, name, TYPES_BY_NAME[t], "ro", 0, pdo=True, source=f"profile:{sub}", doc=doc)
          for sub, name, t, _, _, doc in MEASURED)), group="manufacturer")
    s = Obj(0x2401, "Profile settings", "RECORD", (
        count(len(SETTINGS)),
        *(Entry(sub, name, TYPES_BY_NAME[t], "rw", 0, key=key, scale=float(scale), doc=doc)
          for sub, name, t, key, scale, doc in SETTINGS)), group="manufacturer")
    return [m, s]


def _value(p: Any, path: str) -> Any:
    if path == "@warn":
        return p.bits(1)
    if path == "@trip":
        return p.bits(2)
    if path == "@level":
        return int(p.level)
    v = p
    for part in path.split("."):
        v = getattr(v, part, None)
        if v is None:
            return None
    if path == "solar.mode":
        return SOLAR_MODE_CODES.index(v)
    return v


def profile_raw(result: Any) -> dict[tuple[int, int], int]:
    """2400h raw values for one result (not-available sentinels when a profile is off)."""
    p = getattr(result, "profile", None)
    out: dict[tuple[int, int], int] = {}
    for sub, _, t, path, scale, _ in MEASURED:
        v = None if p is None else _value(p, path)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            out[(0x2400, sub)] = 0 if p is None and path.startswith("@") else _NA[t]
            continue
        lo, hi = _LIMIT[t]
        out[(0x2400, sub)] = min(max(round(float(v) * scale), lo), hi)
    return out


def profile_trip(result: Any) -> bool:
    p = getattr(result, "profile", None)
    return p is not None and int(p.level) >= 2
