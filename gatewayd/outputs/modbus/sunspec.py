"""SunSpec on the Modbus map: common model 1 + model 601 (tracker controller) at holding register 40000.

Read-only and always big-endian (SunSpec), whatever ``outputs.modbus.word_order`` says; `map.py`
adds the block with one call and checks that nothing overlaps.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Callable
from typing import Any

from gatewayd import __version__
from gatewayd.outputs.modbus.profile_block import _get
from gatewayd.outputs.modbus.registers import HOLDING, Frame, Register, cfg

SUNSPEC_BASE = 40000
SUNSPEC_DGR_SF = -3  # model 601 angles in 0.001 deg


def _solar(f: Frame) -> Any:
    return _get("solar")(f)


def _utc(fmt: str) -> Callable[[Any], Any]:
    def get(f: Any) -> Any:
        s = _solar(f)
        if s is None or not math.isfinite(s.solar_time_unix):
            return None
        t = dt.datetime.fromtimestamp(s.solar_time_unix, dt.UTC)
        return t.strftime(fmt) if fmt != "doy" else t.timetuple().tm_yday

    return get


def _tracker_alarm(f: Any) -> Any:
    s = _solar(f)
    return None if s is None else (1 if int(s.alarm.level) >= 1 else 0)  # SetPoint: off its target


def sunspec_holdings() -> list[Register]:
    """Read-only SunSpec registers: "SunS", model 1 (common), model 601 with one tracker, end marker.

    601 is for trackers with elevation/azimuth drives; a horizontal single-axis tracker uses the
    elevation points for its rotation (pvlib sign: + = west-facing), azimuth reads "unimplemented".
    Dates and times are UTC (the gateway has no time zone). Always big-endian (SunSpec).
    """
    b = SUNSPEC_BASE
    unimpl = "SunSpec: not implemented (0x80000000)."
    r = [
        Register(
            HOLDING, b, "sunspec_id", "uint32", 'SunSpec marker "SunS" (0x53756E53).',
            get=lambda f: 0x53756E53,
        ),
        Register(
            HOLDING, b + 2, "sunspec_common_id", "uint16", "SunSpec model 1 (common).", get=lambda f: 1),
        Register(
            HOLDING, b + 3, "sunspec_common_length", "uint16", "Model 1 length.", get=lambda f: 66),
        Register(
            HOLDING, b + 4, "sunspec_mn", "string16", "Manufacturer.", get=lambda f: "gatewayd"),
        Register(
            HOLDING,
            b + 20,
            "sunspec_md",
            "string16",
            "Model (gatewayd-<chip>).",
            get=lambda f: None if f.config is None else f"gatewayd-{f.config.sensor.chip}",
        ),
        Register(
            HOLDING, b + 36, "sunspec_opt", "string8", "Options.", get=lambda f: "tilt"),
        Register(
            HOLDING, b + 44, "sunspec_vr", "string8", "Version.", get=lambda f: __version__),
        Register(
            HOLDING,
            b + 52,
            "sunspec_sn",
            "string16",
            "Serial number (gateway.id/sensor.id).",
            get=lambda f: None if f.config is None else f"{f.config.gateway.id}/{f.config.sensor.id}",
        ),
        Register(
            HOLDING,
            b + 68,
            "sunspec_da",
            "uint16",
            "Device address (Modbus TCP unit id).",
            get=cfg("outputs.modbus.tcp.unit_id"),
        ),
        Register(
            HOLDING, b + 69, "sunspec_pad", "bits", "Pad (0x8000).", get=lambda f: 0x8000),
    ]
    m = b + 70
    r += [
        Register(
            HOLDING, m, "sunspec_601_id", "uint16", "SunSpec model 601 (tracker controller).",
            get=lambda f: 601,
        ),
        Register(
            HOLDING,
            m + 1,
            "sunspec_601_length",
            "uint16",
            "Model 601 length (26 + 22 per tracker).",
            get=lambda f: 48,
        ),
        Register(
            HOLDING,
            m + 2,
            "sunspec_601_nam",
            "string8",
            "Controller name (gateway.id).",
            get=lambda f: None if f.config is None else f.config.gateway.id,
        ),
        Register(
            HOLDING,
            m + 10,
            "sunspec_601_typ",
            "enum",
            "Tracker type: 2 horizontal, 3 tilted single axis.",
            get=lambda f: (
                None if f.config is None else (3 if f.config.profiles.solar.axis_tilt_deg > 0 else 2)
            ),
        ),
        Register(
            HOLDING,
            m + 11,
            "sunspec_601_dtloc",
            "string5",
            "Date of the solar clock, YYYYMMDD (UTC).",
            get=_utc("%Y%m%d"),
        ),
        Register(
            HOLDING,
            m + 16,
            "sunspec_601_tmloc",
            "string3",
            "Time of the solar clock, hhmmss (UTC).",
            get=_utc("%H%M%S"),
        ),
        Register(
            HOLDING, m + 19, "sunspec_601_day", "uint16", "Day of the year (1-366).", get=_utc("doy")),
        Register(
            HOLDING, m + 20, "sunspec_601_glblelctl", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING, m + 22, "sunspec_601_glblazctl", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING,
            m + 24,
            "sunspec_601_glblctl",
            "enum",
            "Global mode: 0 automatic.",
            get=lambda f: None if _solar(f) is None else 0,
        ),
        Register(
            HOLDING,
            m + 25,
            "sunspec_601_glblalm",
            "bits",
            "Global alarm: bit 0 SetPoint (tracking error alarm at warn or trip).",
            get=_tracker_alarm,
        ),
        Register(
            HOLDING,
            m + 26,
            "sunspec_601_dgr_sf",
            "int16",
            "Scale factor of the angles (-3: 0.001 deg).",
            get=lambda f: SUNSPEC_DGR_SF,
        ),
        Register(
            HOLDING, m + 27, "sunspec_601_n", "uint16", "Trackers in the repeating block.", get=lambda f: 1),
    ]
    t = m + 28
    r += [
        Register(
            HOLDING,
            t,
            "sunspec_601_id_1",
            "string8",
            "Tracker name (sensor.id).",
            get=lambda f: None if f.config is None else f.config.sensor.id,
        ),
        Register(
            HOLDING,
            t + 8,
            "sunspec_601_eltrgt_1",
            "int32",
            "Target rotation (profiles.solar; + = west-facing).",
            "deg",
            0.001,
            _get("solar.target_deg"),
        ),
        Register(
            HOLDING, t + 10, "sunspec_601_aztrgt_1", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING,
            t + 12,
            "sunspec_601_elpos_1",
            "int32",
            "Measured rotation (+ = west-facing).",
            "deg",
            0.001,
            _get("solar.rotation_deg"),
        ),
        Register(
            HOLDING, t + 14, "sunspec_601_azpos_1", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING, t + 16, "sunspec_601_elctl_1", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING, t + 18, "sunspec_601_azctl_1", "int32", unimpl, get=lambda f: None),
        Register(
            HOLDING,
            t + 20,
            "sunspec_601_ctl_1",
            "enum",
            "Mode: 0 automatic.",
            get=lambda f: None if _solar(f) is None else 0,
        ),
        Register(
            HOLDING, t + 21, "sunspec_601_alm_1", "bits", "Alarm: bit 0 SetPoint.", get=_tracker_alarm),
        Register(
            HOLDING, t + 22, "sunspec_end_id", "bits", "SunSpec end marker (0xFFFF).", get=lambda f: 0xFFFF),
        Register(
            HOLDING, t + 23, "sunspec_end_length", "uint16", "End marker length (0).", get=lambda f: 0),
    ]
    return r
