"""The Modbus register map, defined once: addresses, types, scaling, meaning, and how each is encoded.

Everything that knows an address reads it from here: the server (`encode_inputs`, `decode_write`),
``gatewayd modbus-map`` (Markdown, CSV, JSON) and docs/modbus.md, which is generated from this module
and checked by a test. PLC programmers hard-code the core (input registers 0-4 and 100-103), so those
addresses never move; everything else is documented here and only ever added to.

Conventions (the complaints about vendor maps were word order, scaling and missing documentation):
protocol addresses are 0-based (PLC numbering 30001 + address for input registers, 40001 + address
for holding registers); bytes inside a register are big-endian (Modbus); the two registers of every
32-bit value follow ``word_order`` (default high word first); a scaled integer is value / resolution,
rounded; a value that does not exist (no sample yet, sensor fault: NaN) reads as the type's sentinel
(int16 -32768 = 0x8000, uint16 65535, int32 -2147483648, uint32 0xFFFFFFFF, float32 NaN), and a value
outside the type's range saturates at the type's limit short of the sentinel.
"""

from __future__ import annotations

import csv
import io
import json
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gatewayd.commands import GatewayStatus
    from gatewayd.config.schema import Config
    from gatewayd.estimators.result import TiltResult

INPUT = "input"  # FC 04
HOLDING = "holding"  # FC 03 read, FC 06 / FC 16 write

WIDTH = {"bits": 1, "enum": 1, "bool": 1, "uint16": 1, "int16": 1, "uint32": 2, "int32": 2, "float32": 2,
         "string3": 3, "string5": 5, "string8": 8, "string16": 16}  # strings: SunSpec, ASCII, NUL-padded
SENTINEL = {"int16": 0x8000, "uint16": 0xFFFF, "enum": 0xFFFF, "int32": 0x8000_0000, "uint32": 0xFFFF_FFFF}
LIMITS = {"int16": (-32767, 32767), "uint16": (0, 65534), "enum": (0, 65534), "bool": (0, 1),
          "bits": (0, 65535), "int32": (-(2**31) + 1, 2**31 - 1), "uint32": (0, 2**32 - 2)}

UNLOCK_KEY = 0x5AA5  # written to holding register 0 to open the write window
WORD_ORDER_PATTERN = 0x0102_0304  # input registers 30-31: read 0x0102, 0x0304 when words are high first


@dataclass(frozen=True, slots=True)
class Frame:
    """Everything one encoding of the map reads: one result, so a block read never mixes two samples."""

    result: TiltResult | None
    status: GatewayStatus | None
    config: Config | None
    stale: bool = False  # no new sample within the timeout (decided by the server at read time)
    unlocked: bool = False
    unlock_remaining_s: float = 0.0
    last_write_code: int = 0  # Modbus exception code of the last write or command, 0 = accepted


@dataclass(frozen=True, slots=True)
class Register:
    """One entry of the map (a 32-bit value is one entry spanning two addresses)."""

    table: str
    address: int
    name: str
    type: str  # bits | enum | bool | uint16 | int16 | uint32 | int32 | float32
    doc: str
    unit: str = ""
    resolution: float | None = None  # register = round(value / resolution)
    get: Callable[[Frame], Any] | None = None  # what a read returns (None: reserved, reads 0)
    key: str = ""  # holding: the config key a write sets (validated exactly like the config file)
    action: str = ""  # holding: unlock | command | preset:<axis>
    codes: tuple[str, ...] = ()  # enum: code -> value (the index)
    core: bool = False  # part of the fixed core PLC code hard-codes

    @property
    def width(self) -> int:
        return WIDTH[self.type]

    @property
    def plc(self) -> int:
        return (30001 if self.table == INPUT else 40001) + self.address

    @property
    def writable(self) -> bool:
        return self.table == HOLDING and bool(self.key or self.action)

    def scaling(self) -> str:
        if self.codes:
            return ", ".join(f"{i} = {c}" for i, c in enumerate(self.codes))
        if self.resolution is not None:
            return f"{_num(self.resolution)} {self.unit}".strip()
        return self.unit


def _num(x: float) -> str:
    return f"{x:g}"


# --- encoding -----------------------------------------------------------------------------------


def _finite(v: Any) -> bool:
    return v is not None and not (isinstance(v, float) and not math.isfinite(v))


def encode_value(reg: Register, value: Any, word_order: str = "big") -> list[int]:
    """The register words of one value (sentinel for None/NaN, saturated to the type's range)."""
    t = reg.type
    if t.startswith("string"):
        raw_text = ("" if value is None else str(value)).encode("ascii", "replace")[:2 * reg.width]
        b = raw_text.ljust(2 * reg.width, b"\0")
        return [int.from_bytes(b[i:i + 2], "big") for i in range(0, len(b), 2)]
    if t == "float32":
        v = math.nan if value is None else float(value)
        try:
            raw = struct.unpack(">I", struct.pack(">f", v))[0]
        except OverflowError:  # beyond float32: infinity of the same sign
            raw = struct.unpack(">I", struct.pack(">f", math.copysign(math.inf, v)))[0]
    elif not _finite(value):
        raw = SENTINEL.get(t, 0)
    elif reg.name == "sample_counter":
        raw = int(value) % 2**32  # a counter wraps; PLC code compares for change
    else:
        x = float(value) / reg.resolution if reg.resolution else float(value)
        lo, hi = LIMITS[t]
        raw = min(max(round(x), lo), hi)
    if reg.width == 1:
        return [raw & 0xFFFF]
    raw &= 0xFFFF_FFFF
    words = [raw >> 16, raw & 0xFFFF]
    return words[::-1] if word_order == "little" else words


def decode_words(reg: Register, words: Sequence[int], word_order: str = "big") -> int | float:
    """A written register value as a number (signed for int types), before scaling."""
    w = list(words)
    if reg.width == 2:
        if word_order == "little":
            w.reverse()
        raw = (w[0] << 16) | w[1]
        if reg.type == "float32":
            return float(struct.unpack(">f", struct.pack(">I", raw))[0])
        return raw - 2**32 if reg.type == "int32" and raw >= 2**31 else raw
    raw = w[0]
    return raw - 2**16 if reg.type == "int16" and raw >= 2**15 else raw


class DecodeError(ValueError):
    """A written register value that has no meaning (Modbus exception 03)."""


def decode_write(reg: Register, words: Sequence[int], word_order: str = "big") -> Any:
    """The value a write means: a config value for `key`, an angle for a preset, a code otherwise."""
    raw = decode_words(reg, words, word_order)
    where = f"holding register {reg.address} ({reg.name}) = {raw}"
    if reg.type == "int16" and raw == -32768:
        raise DecodeError(f"{where}: -32768 is the 'no value' sentinel")
    if reg.codes:
        if not 0 <= raw < len(reg.codes):
            raise DecodeError(f"{where}: expected one of {reg.scaling()}")
        return reg.codes[int(raw)]
    if reg.type == "bool":
        if raw not in (0, 1):
            raise DecodeError(f"{where}: expected 0 or 1")
        return bool(raw)
    if reg.resolution is not None:
        value = raw * reg.resolution
        return round(value) if reg.resolution >= 1 else round(value, 6)
    return int(raw)


# --- the input registers (FC 04) --------------------------------------------------------------

STATUS_BITS: tuple[tuple[int, str, str], ...] = (
    (0, "valid", "The angles are valid (a fresh sample, no invalidating flag)."),
    (1, "sensor_fault", "Sensor fault: no data from the chip (NACK, reset, wrong identity)."),
    (2, "calibration_in_progress", "A calibration procedure is running."),
    (3, "calibration_invalid", "The stored calibration is invalid (angles not to be trusted)."),
    (4, "dynamic_mode", "Dynamic (gyro-fused) tilt; 0 = static tilt."),
    (5, "alarm_active", "Any alarm at warn or trip ([profiles], input registers 10 and 200-)."),
    (6, "stale", "Output stale: no new sample within sensor.read_timeout_s."),
    (7, "settling", "Filter or estimator still settling after start or recovery."),
    (8, "saturated", "A raw axis hit full scale."),
    (9, "external_acceleration", "Not at rest: external acceleration disturbs the angles."),
    (10, "writes_unlocked", "The write window is open (holding register 0)."),
)

CAL_STATES = ("uncalibrated", "calibrated", "collecting", "invalid", "disabled", "no sensor", "error")
CAL_OTHER = 15  # a state this map does not know yet
CAL_QUALITY = ("UNKNOWN", "POOR", "OK", "GOOD")
MODES = ("static", "dynamic")


def _flags(f: Frame) -> int:
    return int(f.result.flags) if f.result is not None else 0


def _cal(f: Frame) -> Mapping[str, Any]:
    return (f.status.calibration if f.status is not None else None) or {}


def status_word(f: Frame) -> int:
    from gatewayd.estimators.result import ResultFlag as F

    r, flags, cal = f.result, _flags(f), _cal(f)
    state = str(cal.get("state", "")).lower()
    bits = {
        "valid": r is not None and r.valid and not f.stale,
        "sensor_fault": bool(flags & F.SENSOR_FAULT) or (f.status is not None and f.status.fault is not None),
        "calibration_in_progress": bool(flags & F.CALIBRATING) or state == "collecting",
        "calibration_invalid": bool(flags & F.CALIBRATION_INVALID) or state == "invalid",
        "dynamic_mode": r is not None and r.mode == "dynamic",
        "alarm_active": _profile(f) is not None and _profile(f).level >= 1,
        "stale": f.stale or bool(flags & F.STALE),
        "settling": bool(flags & F.SETTLING),
        "saturated": bool(flags & F.SATURATED),
        "external_acceleration": bool(flags & (F.NOT_AT_REST | F.EXTERNAL_ACCEL)),
        "writes_unlocked": f.unlocked,
    }
    return sum(1 << bit for bit, name, _ in STATUS_BITS if bits[name])


def _profile(f: Frame) -> Any:
    return None if f.result is None else getattr(f.result, "profile", None)


def _pbits(f: Frame, level: int) -> int:
    p = _profile(f)
    return 0 if p is None else p.bits(level)


def _res(attr: str) -> Callable[[Frame], Any]:
    return lambda f: None if f.result is None else getattr(f.result, attr)


def _vec(attr: str, i: int) -> Callable[[Frame], Any]:
    def get(f: Frame) -> Any:
        v = None if f.result is None else getattr(f.result, attr)
        return None if v is None else v[i]
    return get


def _version(i: int) -> Callable[[Frame], Any]:
    def get(f: Frame) -> Any:
        from gatewayd import __version__

        parts = ((f.status.firmware_version if f.status is not None else "") or __version__).split(".")
        try:
            return int(parts[i])
        except (IndexError, ValueError):
            return 0
    return get


def _cal_state(f: Frame) -> int | None:
    state = str(_cal(f).get("state", "no sensor")).lower()
    return CAL_STATES.index(state) if state in CAL_STATES else CAL_OTHER


def _cal_quality(f: Frame) -> int | None:
    q = str(_cal(f).get("quality", "UNKNOWN")).upper()
    return CAL_QUALITY.index(q) if q in CAL_QUALITY else 0


# (attribute, name, what) of every angle the map offers, in one order for every block
ANGLES: tuple[tuple[str, str, str], ...] = (
    ("inclination_deg", "inclination", "Inclination from vertical, acos(up_z) (AN5551 eq. 8), 0..180 deg."),
    ("theta_deg", "theta", "Dual-plane theta, asin(X) (AN5551 eq. 4)."),
    ("psi_deg", "psi", "Dual-plane psi, asin(Y) (AN5551 eq. 5)."),
    ("phi_deg", "phi", "Dual-plane phi, asin(sqrt(X^2 + Y^2)) (AN5551 eq. 6-7)."),
    ("tilt_asin_deg", "tilt_asin", "Single-plane tilt asin(X) (AN5551 eq. 3)."),
    ("tilt_acos_deg", "tilt_acos", "Single-plane tilt acos(Y) (AN5551 eq. 3)."),
    ("tilt_atan_deg", "tilt_atan", "Single-plane tilt atan2(X, Y), -180..180 deg (AN5551 eq. 3)."),
    ("pitch_deg", "pitch_raw", "AN5551 pitch asin(up_x) (eq. 8), before the [slope] stage."),
    ("roll_deg", "roll_raw", "AN5551 roll atan2(up_y, up_z) (eq. 8), before the [slope] stage."),
)

PITCH_DOC = ("Pitch = longitudinal slope: the [slope] stage's output (source angle theta or pitch, "
             "inversion, offset, differential offset; zero-set and preset act on it).")
ROLL_DOC = ("Roll = lateral slope: the [slope] stage's output (source psi or roll, inversion, offset, "
            "differential offset; zero-set and preset act on it).")


def _counter(key: str, sub: str = "") -> Callable[[Frame], Any]:
    """A daemon counter from GatewayStatus.counters; a per-output dict is summed."""
    def get(f: Frame) -> Any:
        value = None if f.status is None else f.status.counters.get(key)
        if isinstance(value, Mapping):
            value = value.get(sub) if sub else sum(value.values())
        return value
    return get


def _inputs() -> tuple[Register, ...]:
    r: list[Register] = [
        Register(INPUT, 0, "status", "bits", "Status bits (table below).", get=status_word, core=True),
        Register(INPUT, 1, "pitch", "int16", PITCH_DOC, "deg", 0.01, _res("slope_long_deg"), core=True),
        Register(INPUT, 2, "roll", "int16", ROLL_DOC, "deg", 0.01, _res("slope_lat_deg"), core=True),
        Register(INPUT, 3, "sample_counter", "uint32", "Samples since start, wraps at 2^32; a new value "
                 "means a new sample.", get=_res("sample_count"), core=True),
        Register(INPUT, 5, "result_flags", "bits", "The result's ResultFlag bits (low 16): SENSOR_FAULT 0x1, "
                 "SATURATED 0x2, FIFO_OVERRUN 0x4, SETTLING 0x8, STALE 0x10, NOT_AT_REST 0x20, CALIBRATING "
                 "0x40, CALIBRATION_INVALID 0x80, TEMPERATURE_RANGE 0x100, DYNAMIC 0x200, TIMESTAMP_GAP "
                 "0x400, STUCK 0x800, EXTERNAL_ACCEL 0x1000, AT_REST 0x2000.",
                 get=lambda f: _flags(f) & 0xFFFF),
        Register(INPUT, 6, "temperature", "int16", "Sensor die temperature.", "degC", 0.01,
                 _res("temperature_c")),
        Register(INPUT, 7, "error_estimate", "uint16", "Estimated 1-sigma angle error.", "deg", 0.001,
                 _res("error_deg")),
        Register(INPUT, 8, "calibration_state", "enum", "Calibration state (any other state reads 15).",
                 get=_cal_state, codes=CAL_STATES),
        Register(INPUT, 9, "calibration_quality", "enum", "Calibration quality.", get=_cal_quality,
                 codes=CAL_QUALITY),
        Register(INPUT, 10, "alarm_states", "bits", "One bit per alarm at warn or trip (bit order: input "
                 "register 200's table in docs/modbus.md).", get=lambda f: _pbits(f, 1)),
        Register(INPUT, 11, "fault_count", "uint16", "Sensor fault episodes since start.",
                 get=lambda f: None if f.status is None else f.status.faults),
        Register(INPUT, 12, "mode", "enum", "Estimator mode of this result.",
                 get=lambda f: None if f.result is None else MODES.index(f.result.mode)
                 if f.result.mode in MODES else None, codes=MODES),
        Register(INPUT, 13, "firmware_major", "uint16", "gatewayd version, major.", get=_version(0)),
        Register(INPUT, 14, "firmware_minor", "uint16", "gatewayd version, minor.", get=_version(1)),
        Register(INPUT, 15, "firmware_patch", "uint16", "gatewayd version, patch.", get=_version(2)),
        Register(INPUT, 16, "uptime", "uint32", "Seconds since the daemon started.", "s", 1.0,
                 lambda f: None if f.status is None else f.status.uptime_s),
        Register(INPUT, 18, "last_write_result", "uint16", "Modbus exception code of the last write or "
                 "command on this device: 0 = accepted (or none yet), 1 disabled, 2 address, 3 value, "
                 "4 locked or failed.", get=lambda f: f.last_write_code),
        Register(INPUT, 19, "unlock_remaining", "uint16", "Seconds left in the write window (0 = locked).",
                 "s", 1.0, lambda f: math.ceil(f.unlock_remaining_s) if f.unlocked else 0),
    ]
    for i, (attr, name, doc) in enumerate(ANGLES):
        r.append(Register(INPUT, 20 + i, f"{name}_i16", "int16", doc, "deg", 0.01, _res(attr)))
    r.append(Register(INPUT, 30, "word_order_check", "uint32", "Constant 0x01020304 (16909060): reads "
                      "0x0102, 0x0304 with word_order = big, 0x0304, 0x0102 with little.",
                      get=lambda f: WORD_ORDER_PATTERN))
    r.append(Register(INPUT, 40, "pitch_i32", "int32", PITCH_DOC, "deg", 0.001, _res("slope_long_deg")))
    r.append(Register(INPUT, 42, "roll_i32", "int32", ROLL_DOC, "deg", 0.001, _res("slope_lat_deg")))
    for i, (attr, name, doc) in enumerate(ANGLES):
        r.append(Register(INPUT, 44 + 2 * i, f"{name}_i32", "int32", doc, "deg", 0.001, _res(attr)))
    r.append(Register(INPUT, 100, "pitch_f32", "float32", PITCH_DOC, "deg", None, _res("slope_long_deg"),
                      core=True))
    r.append(Register(INPUT, 102, "roll_f32", "float32", ROLL_DOC, "deg", None, _res("slope_lat_deg"),
                      core=True))
    for i, (attr, name, doc) in enumerate(ANGLES):
        r.append(Register(INPUT, 104 + 2 * i, f"{name}_f32", "float32", doc, "deg", None, _res(attr)))
    a = 104 + 2 * len(ANGLES)  # 122
    r += [
        Register(INPUT, a, "temperature_f32", "float32", "Sensor die temperature.", "degC", None,
                 _res("temperature_c")),
        Register(INPUT, a + 2, "error_estimate_f32", "float32", "Estimated 1-sigma angle error.", "deg", None,
                 _res("error_deg")),
    ]
    a += 4
    for i, axis in enumerate("xyz"):
        r.append(Register(INPUT, a + 2 * i, f"gyro_bias_{axis}", "float32", f"Estimated gyro bias, {axis} "
                          "(dynamic mode; NaN in static mode).", "dps", None, _vec("gyro_bias_dps", i)))
    a += 6
    for i, comp in enumerate("wxyz"):
        r.append(Register(INPUT, a + 2 * i, f"quaternion_{comp}", "float32",
                          f"Orientation quaternion, {comp} (dynamic mode; NaN in static mode).", "", None,
                          _vec("quaternion", i)))
    a += 8
    for i, axis in enumerate("xyz"):
        r.append(Register(INPUT, a + 2 * i, f"up_{axis}", "float32", f"Unit up-vector in the sensor frame, "
                          f"{axis}.", "", None, _vec("up", i)))
    a += 6
    r.append(Register(INPUT, a, "sample_time", "uint32", "Sensor time of the sample, wraps at 2^32 ms.", "ms",
                      None, lambda f: None if f.result is None or not math.isfinite(f.result.t)
                      else int(f.result.t * 1000) % 2**32))
    r += [  # the daemon's counters (also in `gatewayd status` and on zenoh's status key)
        Register(INPUT, 150, "dropped_samples", "uint32", "Samples lost since start (FIFO overrun, "
                 "timestamp gaps; settling discards are not losses).", get=_counter("dropped_samples")),
        Register(INPUT, 152, "output_errors", "uint32", "Errors of all outputs since start (failed "
                 "publishes, CAN sends, ...).", get=_counter("output_errors")),
        Register(INPUT, 154, "recoveries", "uint16", "Sensor recoveries since start.",
                 get=_counter("recoveries")),
        Register(INPUT, 155, "loop_latency_max", "uint16", "Longest sensor-loop step since start (bus "
                 "read, pipeline, hand-off to the outputs).", "ms", 0.01, _counter("loop_latency_ms", "max")),
        Register(INPUT, 156, "loop_latency_mean", "uint16", "Mean sensor-loop step since start.", "ms", 0.01,
                 _counter("loop_latency_ms", "mean")),
    ]
    from gatewayd.profiles.modbus_block import profile_inputs

    r += profile_inputs(Register, INPUT)
    return tuple(r)


# --- the holding registers (FC 03 / 06 / 16) --------------------------------------------------

COMMAND_CODES: tuple[tuple[int, str, str, Mapping[str, Any]], ...] = (
    # (code, what, named command or special, arguments)
    (1, "save: make every change written over a protocol persistent (state_dir/parameters.toml)",
     "@save", {}),
    (2, "restore: drop saved and unsaved protocol changes, back to the config file", "@restore", {}),
    (3, "zero-set both axes (the current slopes read 0)", "zero_set", {"axis": "both"}),
    (4, "zero-set the longitudinal axis (pitch)", "zero_set", {"axis": "longitudinal"}),
    (5, "zero-set the lateral axis (roll)", "zero_set", {"axis": "lateral"}),
    (6, "start the runtime calibration", "calibration_start", {"method": "runtime"}),
    (7, "stop the calibration", "calibration_stop", {}),
    (8, "reset the calibration", "calibration_reset", {}),
    (9, "release every latched alarm ([profiles])", "alarm_reset", {}),
    (10, "clear the rollover event log and its latches", "rollover_clear", {}),
)
COMMANDS_BY_CODE = {c[0]: c for c in COMMAND_CODES}


def _cfg(key: str) -> Callable[[Frame], Any]:
    def get(f: Frame) -> Any:
        if f.config is None:
            return None
        from gatewayd.config.load import get_value

        return get_value(f.config, key)
    return get


def _cfg_code(key: str, codes: tuple[str, ...]) -> Callable[[Frame], Any]:
    def get(f: Frame) -> Any:
        v = _cfg(key)(f)
        return codes.index(v) if v in codes else None
    return get


def _axis(prefix: str, axis: str, base: int) -> list[Register]:
    name = "pitch (longitudinal)" if axis == "longitudinal" else "roll (lateral)"
    short = "long" if axis == "longitudinal" else "lat"
    return [
        Register(HOLDING, base, f"{short}_invert", "bool", f"Invert {name} (CiA 410 operating parameter "
                 "bit 0).", get=_cfg(f"{prefix}.invert"), key=f"{prefix}.invert"),
        Register(HOLDING, base + 1, f"{short}_offset", "int16",
                 f"Offset of {name} (what a preset or zero-set writes), +-327.67 deg over Modbus.",
                 "deg", 0.01,
                 _cfg(f"{prefix}.offset_deg"),
                 key=f"{prefix}.offset_deg"),
        Register(HOLDING, base + 2, f"{short}_differential_offset", "int16",
                 f"Differential offset of {name}, added after the offset.", "deg", 0.01,
                 _cfg(f"{prefix}.differential_offset_deg"),
                 key=f"{prefix}.differential_offset_deg"),
        Register(HOLDING, base + 3, f"{short}_preset", "int16", f"Preset: write the angle {name} should read "
                 "now (CiA 410 6012h/6022h; sets the offset). Reads the current slope.", "deg", 0.01,
                 _res("slope_long_deg" if axis == "longitudinal" else "slope_lat_deg"),
                 action=f"preset:{axis}"),
    ]


def _holdings() -> tuple[Register, ...]:
    m = "outputs.modbus"
    r = [
        Register(HOLDING, 0, "unlock", "uint16", f"Write the key 0x{UNLOCK_KEY:04X} ({UNLOCK_KEY}) to open "
                 "the write window (outputs.modbus.unlock_window_s); any other value closes it. Reads the "
                 "seconds left (0 = locked).", "s", get=lambda f: math.ceil(f.unlock_remaining_s)
                 if f.unlocked else 0, action="unlock"),
        Register(HOLDING, 1, "command", "uint16", "Write a command code (table below). Reads 0.",
                 get=lambda f: 0, action="command"),
        Register(HOLDING, 10, "mode", "enum", "Estimator mode (dynamic needs the ISM330DHCX).",
                 get=_cfg_code("estimator.mode", MODES), key="estimator.mode", codes=MODES),
        Register(HOLDING, 11, "average_samples", "uint16", "Moving average over n samples (1-4096).",
                 get=_cfg("estimator.average_samples"), key="estimator.average_samples"),
        Register(HOLDING, 12, "lowpass", "uint16", "Low-pass cut-off, 0 = off (at most 655.34 Hz over "
                 "Modbus).", "Hz", 0.01, _cfg("estimator.lowpass_hz"), key="estimator.lowpass_hz"),
        Register(HOLDING, 13, "slope_source", "enum", "Angles feeding the slope axes.",
                 get=_cfg_code("slope.source", ("dual_plane", "pitch_roll")), key="slope.source",
                 codes=("dual_plane", "pitch_roll")),
        *_axis("slope.longitudinal", "longitudinal", 20),
        *_axis("slope.lateral", "lateral", 30),
    ]
    # 40-49: alarm limits and profile inputs (gatewayd/profiles/modbus_block.py)
    from gatewayd.profiles.modbus_block import profile_holdings, sunspec_holdings

    r += profile_holdings(Register, HOLDING, _cfg, _cfg_code)
    r += sunspec_holdings(Register, HOLDING, _cfg)  # 40000-40121: SunSpec 1 + 601 (read-only)
    r += [
        Register(HOLDING, 50, "tcp_unit_id", "uint16", "Modbus TCP unit id (1-247). The server restarts "
                 "(connections close) after the reply.", get=_cfg(f"{m}.tcp.unit_id"),
                 key=f"{m}.tcp.unit_id"),
        Register(HOLDING, 51, "rtu_unit_id", "uint16", "Modbus RTU slave address (1-247); RTU restarts after "
                 "the reply.", get=_cfg(f"{m}.rtu.unit_id"), key=f"{m}.rtu.unit_id"),
        Register(HOLDING, 52, "rtu_baud", "uint16", "RTU bit rate / 100 (12, 24, 48, 96, 192, 384, 576, "
                 "1152).", "bit/s", 100, _cfg(f"{m}.rtu.baudrate"), key=f"{m}.rtu.baudrate"),
        Register(HOLDING, 53, "rtu_parity", "enum", "RTU parity.", get=_cfg_code(f"{m}.rtu.parity",
                 ("none", "even", "odd")), key=f"{m}.rtu.parity", codes=("none", "even", "odd")),
        Register(HOLDING, 54, "rtu_stop_bits", "uint16", "RTU stop bits (1 or 2).",
                 get=_cfg(f"{m}.rtu.stop_bits"), key=f"{m}.rtu.stop_bits"),
        Register(HOLDING, 55, "word_order", "enum", "Word order of every 32-bit value (the servers restart "
                 "after the reply).", get=_cfg_code(f"{m}.word_order", ("big", "little")),
                 key=f"{m}.word_order", codes=("big", "little")),
    ]
    return tuple(r)


INPUT_REGISTERS: tuple[Register, ...] = _inputs()
HOLDING_REGISTERS: tuple[Register, ...] = _holdings()
RESERVED_HOLDING = (40, 49)  # alarm limits and profile inputs (historical name: no longer reserved)


def _layout(regs: tuple[Register, ...]) -> tuple[int, dict[int, Register]]:
    """Size of the table and address -> register for every address a register covers (checked)."""
    at: dict[int, Register] = {}
    for reg in regs:
        for a in range(reg.address, reg.address + reg.width):
            if a in at:
                raise AssertionError(f"modbus map: {reg.table} {a} is both {at[a].name} and {reg.name}")
            at[a] = reg
    return max(at) + 1, at


INPUT_SIZE, INPUT_AT = _layout(INPUT_REGISTERS)
HOLDING_SIZE, HOLDING_AT = _layout(HOLDING_REGISTERS)
BY_NAME = {(r.table, r.name): r for r in (*INPUT_REGISTERS, *HOLDING_REGISTERS)}


def encode_table(regs: tuple[Register, ...], size: int, frame: Frame, word_order: str = "big") -> list[int]:
    """Every register of a table from one frame (reserved addresses read 0)."""
    out = [0] * size
    for reg in regs:
        if reg.get is None:
            continue
        wo = "big" if reg.name.startswith("sunspec_") else word_order  # SunSpec is big-endian, always
        out[reg.address:reg.address + reg.width] = encode_value(reg, reg.get(frame), wo)
    return out


def encode_inputs(frame: Frame, word_order: str = "big") -> list[int]:
    return encode_table(INPUT_REGISTERS, INPUT_SIZE, frame, word_order)


def encode_holdings(frame: Frame, word_order: str = "big") -> list[int]:
    return encode_table(HOLDING_REGISTERS, HOLDING_SIZE, frame, word_order)


# --- rendering (gatewayd modbus-map, docs/modbus.md) -------------------------------------------

MARKDOWN_COMMAND = "gatewayd modbus-map --format md --output docs/modbus.md"
COLUMNS = ("table", "address", "plc", "name", "type", "registers", "scaling", "core", "config_key", "doc")


def rows() -> list[dict[str, Any]]:
    """One dict per register, both tables: the CSV and JSON formats and the Markdown tables."""
    out = []
    for reg in (*INPUT_REGISTERS, *HOLDING_REGISTERS):
        out.append({"table": reg.table, "address": reg.address, "plc": reg.plc, "name": reg.name,
                    "type": reg.type, "registers": reg.width, "scaling": reg.scaling(), "core": reg.core,
                    "config_key": reg.key, "doc": reg.doc})
    return out


def render_csv() -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for row in rows():
        w.writerow(row)
    return buf.getvalue()


def render_json() -> str:
    doc = {
        "word_order_default": "big", "unlock_key": UNLOCK_KEY,
        "sentinels": {k: v for k, v in SENTINEL.items() if k != "enum"} | {"float32": "NaN"},
        "status_bits": [{"bit": b, "name": n, "doc": d} for b, n, d in STATUS_BITS],
        "commands": [{"code": c, "doc": d} for c, d, _, _ in COMMAND_CODES],
        "reserved_holding": list(RESERVED_HOLDING),
        "registers": rows(),
    }
    return json.dumps(doc, indent=2) + "\n"


def _md_table(regs: tuple[Register, ...]) -> list[str]:
    lines = ["| address | PLC | name | type | scaling / unit | config key | meaning |",
             "|---|---|---|---|---|---|---|"]
    for reg in regs:
        span = f"{reg.address}-{reg.address + 1}" if reg.width == 2 else str(reg.address)
        plc = f"{reg.plc}-{reg.plc + 1}" if reg.width == 2 else str(reg.plc)
        name = f"**{reg.name}**" if reg.core else reg.name
        key = f"`{reg.key}`" if reg.key else ""
        lines.append(f"| {span} | {plc} | {name} | {reg.type} | {reg.scaling()} | {key} | {reg.doc} |")
    return lines


def render_markdown() -> str:
    core = [r for r in INPUT_REGISTERS if r.core]
    core_text = ", ".join(f"{r.address}{'-' + str(r.address + 1) if r.width == 2 else ''} {r.name}"
                          for r in core)
    lines = [
        "# Modbus register map",
        "",
        f"<!-- Generated by `{MARKDOWN_COMMAND}` from gatewayd/outputs/modbus/map.py; do not edit. -->",
        "",
        "gatewayd serves one live register map over Modbus TCP and Modbus RTU at the same time "
        "(`[outputs.modbus]`, see [config.md](config.md)). `gatewayd modbus-map --format md|csv|json` "
        "prints this map.",
        "",
        "## Conventions",
        "",
        "- **Addresses** are the 0-based protocol addresses. The PLC column shows the 1-based "
        "numbering many PLCs use: 30001 + address for input registers (FC 04), 40001 + address for "
        "holding registers (FC 03 read, FC 06 / FC 16 write). mbpoll's `-r` is 1-based too: "
        "`-r 1` is address 0.",
        "- **Bytes** inside a register are big-endian (Modbus). **Words**: the two registers of every "
        "32-bit value (int32, uint32, float32, the sample counter too) follow "
        "`outputs.modbus.word_order`: `big` (default) = high word first at the lower address, "
        "`little` = low word first. Input registers 30-31 hold the constant 0x01020304 to check it.",
        "- **Scaling**: an integer register holds value / resolution, rounded (int16 pitch 1234 = "
        "12.34 deg). float32 registers hold degrees (or the unit given) unscaled.",
        "- **No value** (no sample yet, sensor fault: NaN angles) reads as a sentinel: int16 -32768 "
        "(0x8000), uint16 65535, int32 -2147483648 (0x80000000), uint32 0xFFFFFFFF, float32 NaN. A "
        "value outside the type's range saturates (int16 +-32767). Check status bit 0 (valid) first.",
        "- **Reserved** addresses inside a table read 0, so a block read across them works; writing "
        "them gives exception 02. Reading past the end of a table gives exception 02.",
        "- **Consistency**: every read is served from one result: a block read (the whole core, a "
        "float pair) never mixes two samples. Each new sample (see the sample counter) replaces the "
        "whole map at once.",
        "",
        "## The fixed core",
        "",
        f"Input registers {core_text} never move; PLC code may hard-code them. Pitch and roll are the "
        "CiA 410 slope axes of the `[slope]` stage (longitudinal, lateral): with `slope.source = "
        "\"pitch_roll\"` exactly AN5551 pitch and roll plus offsets; with the default `dual_plane` the "
        "longitudinal axis is theta (= pitch, asin(X)) and the lateral axis psi (asin(Y)). Zero-set, "
        "preset, inversion and offsets act on them. The raw AN5551 angles are at 27-28, 58-61, 118-121.",
        "",
        "One request reads the whole core: FC 04, address 0, count 104 (or 0-4 for the 16-bit part).",
        "",
        "## Status bits (input register 0)",
        "",
        "| bit | mask | name | meaning |",
        "|---|---|---|---|",
        *[f"| {b} | 0x{1 << b:04X} | {n} | {d} |" for b, n, d in STATUS_BITS],
        "",
        "Bits 11-15 are reserved (0). \"Any alarm active\" (bit 5), input register 10 (warn-or-trip "
        "bits) and the block from input register 200 come from `[profiles]` (docs/profiles.md); "
        "holding registers 40-49 set alarm limits and profile inputs.",
        "",
        "## Input registers (FC 04)",
        "",
        *_md_table(INPUT_REGISTERS),
        "",
        f"The input table is {INPUT_SIZE} registers long (0-{INPUT_SIZE - 1}).",
        "",
        "## Holding registers (FC 03 / FC 06 / FC 16)",
        "",
        *_md_table(HOLDING_REGISTERS),
        "",
        f"The holding table is {HOLDING_SIZE} registers long (0-{HOLDING_SIZE - 1}); "
        f"{RESERVED_HOLDING[0]}-{RESERVED_HOLDING[1]} hold alarm limits and profile inputs.",
        "",
        "## Commands (holding register 1)",
        "",
        "| code | command |",
        "|---|---|",
        *[f"| {c} | {d} |" for c, d, _, _ in COMMAND_CODES],
        "",
        "A command whose function is not available in this build (e.g. calibration before the "
        "calibration feature) gets exception 02; one refused in the current state gets 04.",
        "",
        "## Writing",
        "",
        "1. Writes are off unless `outputs.modbus.writes_enabled = true`; until then every write gets "
        "exception **01** (illegal function).",
        f"2. Write the key 0x{UNLOCK_KEY:04X} ({UNLOCK_KEY}) to holding register 0: the write window "
        "opens for `outputs.modbus.unlock_window_s` (default 10 s; one window for the device, TCP and "
        "RTU alike). A write while locked gets exception **04**; a wrong key gets **03** and locks.",
        "3. Write the change (FC 06 for one register, FC 16 for several: a block is applied as one "
        "change, all or nothing; the key may be the first register of the same block). Every value is "
        "validated exactly like the config file (type, range, cross-key rules): a bad value gets "
        "exception **03** and changes nothing; an address that is not writable gets **02**. Input "
        "register 18 holds the code of the last write.",
        "4. Write command 1 (save) to make the changes persistent across restarts; command 2 "
        "(restore) returns to the config file.",
        "",
        "Changes to `outputs.modbus.*` (unit ids, RTU line settings, word order) restart the servers "
        "after the reply is sent: TCP clients reconnect, and the write window closes.",
        "",
        "Example (mbpoll, TCP; `-r` is 1-based): unlock, set a 10-sample average, save:",
        "",
        "```sh",
        f"mbpoll -m tcp -a 1 -p 5020 -t 4 -r 1 -1 127.0.0.1 {UNLOCK_KEY}",
        "mbpoll -m tcp -a 1 -p 5020 -t 4 -r 12 -1 127.0.0.1 10",
        "mbpoll -m tcp -a 1 -p 5020 -t 4 -r 2 -1 127.0.0.1 1",
        "```",
        "",
        "## Transports",
        "",
        "- **TCP**: `outputs.modbus.tcp` host, port (embedded default 127.0.0.1:5020; production "
        "0.0.0.0:502, see config/examples/modbus-plc.toml), unit id (default 1; 0 and 255 are "
        "answered too, another id gets exception 0x0B). Any number of clients; a client that sends "
        "garbage or drops mid-frame loses only its own connection.",
        "- **RTU**: `outputs.modbus.rtu` port, baud rate, parity, stop bits, unit id. A request for "
        "another unit id (or a broadcast, id 0) gets no answer, as on a multi-drop line. RS-485 "
        "direction control is optional (`rs485 = \"kernel\"` uses the serial driver's RS-485 mode); "
        "leave it `off` for an auto-direction transceiver or a pty.",
        "- Reading all of the core over TCP: `mbpoll -m tcp -a 1 -p 5020 -t 3 -r 1 -c 5 -1 127.0.0.1`; "
        "over RTU: `mbpoll -m rtu -a 1 -b 19200 -P even -t 3 -r 1 -c 5 -1 /dev/ttyUSB0` "
        "(`-t 3` is FC 04; float pairs: `-t 3:float -B`, mbpoll's `-B` = high word first, as the "
        "default word_order; without `-B` mbpoll expects low word first).",
        "",
        "## Device identification (FC 43 / 14)",
        "",
        "Basic and regular objects: VendorName `gatewayd`, ProductCode `gatewayd-<chip>`, "
        "MajorMinorRevision the gatewayd version, VendorUrl, ProductName, ModelName (the chip), "
        "UserApplicationName (gateway.id).",
        "",
        "## Exception codes",
        "",
        "| code | when |",
        "|---|---|",
        "| 01 | function not supported (coils, discrete inputs), or writes disabled |",
        "| 02 | address outside the table, a reserved or read-only address written, a function not "
        "available (unknown command) |",
        "| 03 | a value the config file would refuse, a wrong unlock key, a code with no meaning |",
        "| 04 | write while locked, a command refused in the current state or failed (save I/O) |",
        "| 0B | TCP: request for another unit id |",
        "",
    ]
    return "\n".join(lines)


__all__ = [
    "COMMAND_CODES", "HOLDING", "HOLDING_AT", "HOLDING_REGISTERS", "HOLDING_SIZE", "INPUT", "INPUT_AT",
    "INPUT_REGISTERS", "INPUT_SIZE", "STATUS_BITS", "UNLOCK_KEY", "DecodeError", "Frame", "Register",
    "decode_write", "encode_holdings", "encode_inputs", "encode_value", "render_csv", "render_json",
    "render_markdown", "rows",
]
