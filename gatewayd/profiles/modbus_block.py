"""The profile registers of the Modbus map (input 200-, holding 40-49); map.py adds them with one call each.

Kept here so the alarm/profile layout is defined next to the profiles; the map module stays the one
place that lays out and encodes every address (and checks that nothing overlaps).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gatewayd.profiles.leveling import MACHINE_STATES
from gatewayd.profiles.solar import MODES as SOLAR_MODES
from gatewayd.profiles.stage import ALARM_NAMES

MAX_SUPPORTS = 8  # height corrections on Modbus (zenoh carries all)
LEVELS = ("ok", "warn", "trip")


def _p(f: Any) -> Any:
    return None if f.result is None else getattr(f.result, "profile", None)


def _get(path: str) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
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


def profile_inputs(reg: Any, table: str) -> list[Any]:
    """Input registers 200-: alarm words, then leveling, rollover, solar (NaN / sentinel when off)."""
    r = [
        reg(
            table,
            200,
            "alarm_trip_bits",
            "bits",
            "One bit per alarm at trip: " + ", ".join(f"{i} {n}" for i, n in enumerate(ALARM_NAMES)) + ".",
            get=_bits(2),
        ),
        reg(
            table,
            201,
            "alarm_level",
            "enum",
            "Highest alarm level.",
            get=lambda f: None if _p(f) is None else int(_p(f).level),
            codes=LEVELS,
        ),
        reg(
            table,
            202,
            "alarm_fault_bits",
            "bits",
            "Alarms whose input is invalid (sensor fault).",
            get=_fault_bits,
        ),
    ]
    for i, n in enumerate(ALARM_NAMES):
        r.append(
            reg(
                table,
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
        reg(
            table,
            a,
            "level_reached",
            "bool",
            "Leveling: both axes inside the deadband (settled).",
            get=_get("leveling.level_reached"),
        ),
        reg(
            table,
            a + 1,
            "leveling_state",
            "enum",
            "Leveling: the machine state selecting the window.",
            get=lambda f: (
                None if _get("leveling.state")(f) is None else MACHINE_STATES.index(_get("leveling.state")(f))
            ),
            codes=MACHINE_STATES,
        ),
        reg(
            table,
            a + 2,
            "leveling_error_long",
            "float32",
            "Leveling: longitudinal slope - set-point.",
            "deg",
            None,
            _get("leveling.error_long_deg"),
        ),
        reg(
            table,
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
            reg(
                table,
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
            reg(
                table,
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
        reg(
            table,
            a,
            "rollover_events",
            "uint16",
            "Rollover: events in the log (state_dir).",
            get=_get("rollover.event_count"),
        ),
        reg(
            table,
            a + 1,
            "rollover_last_event_time",
            "float32",
            "Rollover: sensor time of the last event.",
            "s",
            None,
            _event("t"),
        ),
        reg(
            table,
            a + 3,
            "rollover_last_event_lateral",
            "float32",
            "Rollover: lateral load angle of the last event.",
            "deg",
            None,
            _event("lateral_deg"),
        ),
        reg(
            table,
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
            reg(
                table,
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
        reg(
            table,
            a + 12,
            "solar_mode",
            "enum",
            "Solar: tracker mode.",
            get=lambda f: None if _get("solar.mode")(f) is None else SOLAR_MODES.index(_get("solar.mode")(f)),
            codes=SOLAR_MODES,
        )
    )
    return r


def profile_holdings(
    reg: Any, table: str, cfg: Callable[[str], Any], cfg_code: Callable[..., Any]
) -> list[Any]:
    """Holding registers 40-49: the limits a PLC most often sets, and the two profile inputs."""
    al = "profiles.alarms"
    out = []
    for i, (name, what) in enumerate((("slope_long", "longitudinal slope"), ("slope_lat", "lateral slope"))):
        for j, level in enumerate(("warn", "trip")):
            key = f"{al}.{name}.{level}"
            out.append(
                reg(
                    table,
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
            reg(
                table,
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
        reg(
            table,
            46,
            "leveling_state",
            "enum",
            "Leveling machine state (selects the window): the PLC's outrigger input.",
            get=cfg_code("profiles.leveling.state", MACHINE_STATES),
            key="profiles.leveling.state",
            codes=MACHINE_STATES,
        ),
        reg(
            table,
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
            reg(
                table,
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


# --- SunSpec: common model 1 + model 601 (tracker controller) at holding 40000 ----------------------

SUNSPEC_BASE = 40000
SUNSPEC_DGR_SF = -3  # model 601 angles in 0.001 deg


def _solar(f: Any) -> Any:
    return _get("solar")(f)


def _utc(fmt: str) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
        import datetime as dt
        import math

        s = _solar(f)
        if s is None or not math.isfinite(s.solar_time_unix):
            return None
        t = dt.datetime.fromtimestamp(s.solar_time_unix, dt.UTC)
        return t.strftime(fmt) if fmt != "doy" else t.timetuple().tm_yday

    return get


def _tracker_alarm(f: Any) -> Any:
    s = _solar(f)
    return None if s is None else (1 if int(s.alarm.level) >= 1 else 0)  # SetPoint: off its target


def sunspec_holdings(reg: Any, table: str, cfg: Callable[[str], Any]) -> list[Any]:
    """Read-only SunSpec registers: "SunS", model 1 (common), model 601 with one tracker, end marker.

    601 is for trackers with elevation/azimuth drives; a horizontal single-axis tracker uses the
    elevation points for its rotation (pvlib sign: + = west-facing), azimuth reads "unimplemented".
    Dates and times are UTC (the gateway has no time zone). Always big-endian (SunSpec).
    """
    from gatewayd import __version__

    b = SUNSPEC_BASE
    unimpl = "SunSpec: not implemented (0x80000000)."
    r = [
        reg(
            table, b, "sunspec_id", "uint32", 'SunSpec marker "SunS" (0x53756E53).', get=lambda f: 0x53756E53
        ),
        reg(table, b + 2, "sunspec_common_id", "uint16", "SunSpec model 1 (common).", get=lambda f: 1),
        reg(table, b + 3, "sunspec_common_length", "uint16", "Model 1 length.", get=lambda f: 66),
        reg(table, b + 4, "sunspec_mn", "string16", "Manufacturer.", get=lambda f: "gatewayd"),
        reg(
            table,
            b + 20,
            "sunspec_md",
            "string16",
            "Model (gatewayd-<chip>).",
            get=lambda f: None if f.config is None else f"gatewayd-{f.config.sensor.chip}",
        ),
        reg(table, b + 36, "sunspec_opt", "string8", "Options.", get=lambda f: "tilt"),
        reg(table, b + 44, "sunspec_vr", "string8", "Version.", get=lambda f: __version__),
        reg(
            table,
            b + 52,
            "sunspec_sn",
            "string16",
            "Serial number (gateway.id/sensor.id).",
            get=lambda f: None if f.config is None else f"{f.config.gateway.id}/{f.config.sensor.id}",
        ),
        reg(
            table,
            b + 68,
            "sunspec_da",
            "uint16",
            "Device address (Modbus TCP unit id).",
            get=cfg("outputs.modbus.tcp.unit_id"),
        ),
        reg(table, b + 69, "sunspec_pad", "bits", "Pad (0x8000).", get=lambda f: 0x8000),
    ]
    m = b + 70
    r += [
        reg(
            table, m, "sunspec_601_id", "uint16", "SunSpec model 601 (tracker controller).", get=lambda f: 601
        ),
        reg(
            table,
            m + 1,
            "sunspec_601_length",
            "uint16",
            "Model 601 length (26 + 22 per tracker).",
            get=lambda f: 48,
        ),
        reg(
            table,
            m + 2,
            "sunspec_601_nam",
            "string8",
            "Controller name (gateway.id).",
            get=lambda f: None if f.config is None else f.config.gateway.id,
        ),
        reg(
            table,
            m + 10,
            "sunspec_601_typ",
            "enum",
            "Tracker type: 2 horizontal, 3 tilted single axis.",
            get=lambda f: (
                None if f.config is None else (3 if f.config.profiles.solar.axis_tilt_deg > 0 else 2)
            ),
        ),
        reg(
            table,
            m + 11,
            "sunspec_601_dtloc",
            "string5",
            "Date of the solar clock, YYYYMMDD (UTC).",
            get=_utc("%Y%m%d"),
        ),
        reg(
            table,
            m + 16,
            "sunspec_601_tmloc",
            "string3",
            "Time of the solar clock, hhmmss (UTC).",
            get=_utc("%H%M%S"),
        ),
        reg(table, m + 19, "sunspec_601_day", "uint16", "Day of the year (1-366).", get=_utc("doy")),
        reg(table, m + 20, "sunspec_601_glblelctl", "int32", unimpl, get=lambda f: None),
        reg(table, m + 22, "sunspec_601_glblazctl", "int32", unimpl, get=lambda f: None),
        reg(
            table,
            m + 24,
            "sunspec_601_glblctl",
            "enum",
            "Global mode: 0 automatic.",
            get=lambda f: None if _solar(f) is None else 0,
        ),
        reg(
            table,
            m + 25,
            "sunspec_601_glblalm",
            "bits",
            "Global alarm: bit 0 SetPoint (tracking error alarm at warn or trip).",
            get=_tracker_alarm,
        ),
        reg(
            table,
            m + 26,
            "sunspec_601_dgr_sf",
            "int16",
            "Scale factor of the angles (-3: 0.001 deg).",
            get=lambda f: SUNSPEC_DGR_SF,
        ),
        reg(table, m + 27, "sunspec_601_n", "uint16", "Trackers in the repeating block.", get=lambda f: 1),
    ]
    t = m + 28
    r += [
        reg(
            table,
            t,
            "sunspec_601_id_1",
            "string8",
            "Tracker name (sensor.id).",
            get=lambda f: None if f.config is None else f.config.sensor.id,
        ),
        reg(
            table,
            t + 8,
            "sunspec_601_eltrgt_1",
            "int32",
            "Target rotation (profiles.solar; + = west-facing).",
            "deg",
            0.001,
            _get("solar.target_deg"),
        ),
        reg(table, t + 10, "sunspec_601_aztrgt_1", "int32", unimpl, get=lambda f: None),
        reg(
            table,
            t + 12,
            "sunspec_601_elpos_1",
            "int32",
            "Measured rotation (+ = west-facing).",
            "deg",
            0.001,
            _get("solar.rotation_deg"),
        ),
        reg(table, t + 14, "sunspec_601_azpos_1", "int32", unimpl, get=lambda f: None),
        reg(table, t + 16, "sunspec_601_elctl_1", "int32", unimpl, get=lambda f: None),
        reg(table, t + 18, "sunspec_601_azctl_1", "int32", unimpl, get=lambda f: None),
        reg(
            table,
            t + 20,
            "sunspec_601_ctl_1",
            "enum",
            "Mode: 0 automatic.",
            get=lambda f: None if _solar(f) is None else 0,
        ),
        reg(table, t + 21, "sunspec_601_alm_1", "bits", "Alarm: bit 0 SetPoint.", get=_tracker_alarm),
        reg(table, t + 22, "sunspec_end_id", "bits", "SunSpec end marker (0xFFFF).", get=lambda f: 0xFFFF),
        reg(table, t + 23, "sunspec_end_length", "uint16", "End marker length (0).", get=lambda f: 0),
    ]
    return r
