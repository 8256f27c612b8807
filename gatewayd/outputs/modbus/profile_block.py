"""The profile block of the Modbus map (input registers 200-, holding registers 40-49).

The alarm and profile layout is its own block (docs/profiles.md); `map.py` adds it with one call per
table and stays the one place that lays out every address (and checks that nothing overlaps).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gatewayd.codes import ENUM_CODES, SOLAR_MODE_CODES
from gatewayd.outputs.modbus.registers import HOLDING, INPUT, Frame, Register, cfg, cfg_code
from gatewayd.outputs.modbus.registers import profile as _p
from gatewayd.profiles.leveling import MACHINE_STATES
from gatewayd.profiles.stage import ALARM_NAMES

MAX_SUPPORTS = 8  # height corrections on Modbus (zenoh carries all)
LEVELS = ("ok", "warn", "trip")


def _get(path: str) -> Callable[[Frame], Any]:
    """A getter: a dotted attribute path on the frame's ProfileReport."""

    def get(f: Frame) -> Any:
        v = _p(f)
        for part in path.split("."):
            if v is None:
                return None
            v = getattr(v, part, None)
        return v

    return get


def _alarm_level(name: str) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
        p = _p(f)
        a = None if p is None else p.alarm(name)
        return None if a is None else int(a.level)

    return get


def _bits(level: int) -> Callable[[Any], Any]:
    return lambda f: 0 if _p(f) is None else _p(f).bits(level)


def _fault_bits(f: Any) -> int:
    p = _p(f)
    return 0 if p is None else sum(1 << ALARM_NAMES.index(n) for n, a in p.alarms if a.fault)


def _correction(i: int) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
        lv = _get("leveling")(f)
        return lv.corrections_m[i][1] if lv is not None and i < len(lv.corrections_m) else None

    return get


def _event(key: str) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
        ev = _get("rollover.last_event")(f)
        return None if not ev else ev.get(key)

    return get


def profile_inputs() -> list[Register]:
    """Input registers 200-: alarm words, then leveling, rollover, solar (NaN / sentinel when off)."""
    r = [
        Register(
            INPUT,
            200,
            "alarm_trip_bits",
            "bits",
            "One bit per alarm at trip: " + ", ".join(f"{i} {n}" for i, n in enumerate(ALARM_NAMES)) + ".",
            get=_bits(2),
        ),
        Register(
            INPUT,
            201,
            "alarm_level",
            "enum",
            "Highest alarm level.",
            get=lambda f: None if _p(f) is None else int(_p(f).level),
            codes=LEVELS,
        ),
        Register(
            INPUT,
            202,
            "alarm_fault_bits",
            "bits",
            "Alarms whose input is invalid (sensor fault).",
            get=_fault_bits,
        ),
    ]
    for i, n in enumerate(ALARM_NAMES):
        r.append(
            Register(
            INPUT,
                203 + i,
                f"alarm_{n}",
                "enum",
                f"Level of alarm {n} (65535: not enabled).",
                get=_alarm_level(n),
                codes=LEVELS,
            )
        )
    a = 220
    r += [
        Register(
            INPUT,
            a,
            "level_reached",
            "bool",
            "Leveling: both axes inside the deadband (settled).",
            get=_get("leveling.level_reached"),
        ),
        Register(
            INPUT,
            a + 1,
            "leveling_state",
            "enum",
            "Leveling: the machine state selecting the window.",
            get=lambda f: (
                None if _get("leveling.state")(f) is None else MACHINE_STATES.index(_get("leveling.state")(f))
            ),
            codes=MACHINE_STATES,
        ),
        Register(
            INPUT,
            a + 2,
            "leveling_error_long",
            "float32",
            "Leveling: longitudinal slope - set-point.",
            "deg",
            None,
            _get("leveling.error_long_deg"),
        ),
        Register(
            INPUT,
            a + 4,
            "leveling_error_lat",
            "float32",
            "Leveling: lateral slope - set-point.",
            "deg",
            None,
            _get("leveling.error_lat_deg"),
        ),
    ]
    for i in range(MAX_SUPPORTS):
        r.append(
            Register(
            INPUT,
                a + 6 + 2 * i,
                f"support_{i + 1}_correction",
                "float32",
                f"Leveling: height to add at support {i + 1} (config order).",
                "m",
                None,
                _correction(i),
            )
        )
    a = 250
    for j, (k, doc, unit) in enumerate(
        (
            ("margin_pct", "Rollover: stability margin (100 level, 0 tipping).", "%"),
            ("lateral_deg", "Rollover: lateral load angle (slope + lateral acceleration).", "deg"),
            ("longitudinal_deg", "Rollover: longitudinal load angle.", "deg"),
            ("roll_rate_dps", "Rollover: roll rate (dynamic mode).", "dps"),
            ("lateral_accel_g", "Rollover: lateral linear acceleration (dynamic mode).", "g"),
        )
    ):
        r.append(
            Register(
            INPUT,
                a + 2 * j,
                f"rollover_{k.rsplit('_', 1)[0]}",
                "float32",
                doc,
                unit,
                None,
                _get(f"rollover.{k}"),
            )
        )
    a += 10
    r += [
        Register(
            INPUT,
            a,
            "rollover_events",
            "uint16",
            "Rollover: events in the log (state_dir).",
            get=_get("rollover.event_count"),
        ),
        Register(
            INPUT,
            a + 1,
            "rollover_last_event_time",
            "float32",
            "Rollover: sensor time of the last event.",
            "s",
            None,
            _event("t"),
        ),
        Register(
            INPUT,
            a + 3,
            "rollover_last_event_lateral",
            "float32",
            "Rollover: lateral load angle of the last event.",
            "deg",
            None,
            _event("lateral_deg"),
        ),
        Register(
            INPUT,
            a + 5,
            "rollover_last_event_margin",
            "float32",
            "Rollover: margin of the last event.",
            "%",
            None,
            _event("margin_pct"),
        ),
    ]
    a = 270
    for j, (k, doc) in enumerate(
        (
            ("rotation_deg", "Solar: measured rotation (+ = west-facing)."),
            ("target_deg", "Solar: target angle (backtracking, limits, stow)."),
            ("tracking_error_deg", "Solar: rotation - target."),
            ("ideal_deg", "Solar: true-tracking angle (no backtracking)."),
            ("sun_zenith_deg", "Solar: apparent sun zenith."),
            ("sun_azimuth_deg", "Solar: sun azimuth from north."),
        )
    ):
        r.append(
            Register(
            INPUT,
                a + 2 * j,
                f"solar_{k.rsplit('_', 1)[0]}",
                "float32",
                doc,
                "deg",
                None,
                _get(f"solar.{k}"),
            )
        )
    r.append(
        Register(
            INPUT,
            a + 12,
            "solar_mode",
            "enum",
            "Solar: tracker mode.",
            get=lambda f: (
                None if _get("solar.mode")(f) is None else SOLAR_MODE_CODES.index(_get("solar.mode")(f))
            ),
            codes=SOLAR_MODE_CODES,
        )
    )
    return r


def profile_holdings() -> list[Register]:
    """Holding registers 40-49: the limits a PLC most often sets, and the two profile inputs."""
    al = "profiles.alarms"
    out = []
    for i, (name, what) in enumerate((("slope_long", "longitudinal slope"), ("slope_lat", "lateral slope"))):
        for j, level in enumerate(("warn", "trip")):
            key = f"{al}.{name}.{level}"
            out.append(
                Register(
                HOLDING,
                    40 + 2 * i + j,
                    f"{name}_{level}",
                    "int16",
                    f"Alarm limit: {what} {level} threshold.",
                    "deg",
                    0.01,
                    cfg(key),
                    key=key,
                )
            )
    for j, level in enumerate(("warn", "trip")):
        key = f"profiles.rollover.margin.{level}"
        out.append(
            Register(
                HOLDING,
                44 + j,
                f"rollover_margin_{level}",
                "uint16",
                f"Rollover: margin {level} threshold.",
                "%",
                0.1,
                cfg(key),
                key=key,
            )
        )
    out += [
        Register(
                HOLDING,
            46,
            "leveling_state",
            "enum",
            "Leveling machine state (selects the window): the PLC's outrigger input.",
            get=cfg_code("profiles.leveling.state", ENUM_CODES["profiles.leveling.state"]),
            key="profiles.leveling.state",
            codes=MACHINE_STATES,
        ),
        Register(
                HOLDING,
            47,
            "wind_stow",
            "bool",
            "Solar: wind-stow input (1 = stow).",
            get=cfg("profiles.solar.wind_stow"),
            key="profiles.solar.wind_stow",
        ),
    ]
    for j, level in enumerate(("warn", "trip")):
        key = f"{al}.inclination.{level}"
        out.append(
            Register(
                HOLDING,
                48 + j,
                f"inclination_{level}",
                "int16",
                f"Alarm limit: inclination {level} threshold.",
                "deg",
                0.01,
                cfg(key),
                key=key,
            )
        )
    return out
