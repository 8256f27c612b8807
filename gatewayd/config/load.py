"""Loading a TOML config file into the schema, collecting every problem with file, key, value and expectation.

The schema (`gatewayd.config.schema`) says what each key is; this module checks a file against it:
unknown keys (with the closest known key), wrong types, out-of-range values, values outside their
choices, TOML syntax errors and the rules that tie keys together (`RULES`, the one list of them).
Every problem is collected before anything is raised, so one `check-config` run shows them all.
A key with a bad value keeps its default while the rest is checked, and a cross-key rule is skipped
when a key it reads was already reported, so one mistake gives one message.

The same validation serves the command layer: `apply_overrides` checks a set of changed keys exactly
like a file, so a write over Modbus, CANopen or zenoh cannot create a config a file could not.
"""

from __future__ import annotations

import difflib
import functools
import math
import os
import re
import tomllib
import types
from collections.abc import Callable, Iterator, Mapping
from dataclasses import MISSING, dataclass, fields, is_dataclass
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from gatewayd.config.schema import Config
from gatewayd.profiles.rules import profile_rules
from gatewayd.sensors import registers as regs
from gatewayd.sensors.datasheet import GYRO_CHIPS, accel_axes, has_gyro

SYSTEM_CONFIG_PATH = Path("/etc/gatewayd/gatewayd.toml")
CONFIG_ENV = "GATEWAYD_CONFIG"  # replaces SYSTEM_CONFIG_PATH (tests, non-standard installs)


class ProblemKind(StrEnum):
    """What is wrong; the message wording depends on it."""

    FILE = "file"  # missing or unreadable file
    SYNTAX = "syntax"  # not valid TOML
    UNKNOWN_KEY = "unknown key"
    MISSING_KEY = "missing key"
    TYPE = "wrong type"
    RANGE = "out of range"
    CHOICE = "not allowed"
    RULE = "rule"  # a cross-key rule (RULES) or a component's own __post_init__ check


class _NoValue:
    def __repr__(self) -> str:
        return "NO_VALUE"


NO_VALUE: Any = _NoValue()


@dataclass(frozen=True, slots=True)
class ConfigProblem:
    """One thing wrong with a config: where (file, dotted key), what (value) and what was expected."""

    file: str
    key: str
    value: Any
    expected: str
    kind: ProblemKind = ProblemKind.RULE
    line: int | None = None
    column: int | None = None

    def __str__(self) -> str:
        if self.kind is ProblemKind.SYNTAX:
            where = f"line {self.line}, column {self.column}" if self.line else "end of file"
            return f"{self.file}: {where}: invalid TOML: {self.expected}"
        if self.kind is ProblemKind.FILE:
            return f"{self.file}: {self.expected}"
        head = f"{self.file}: {self.key}" if self.value is NO_VALUE else \
            f"{self.file}: {self.key} = {format_value(self.value, self.key)}"
        if self.kind is ProblemKind.UNKNOWN_KEY:
            what = "table" if isinstance(self.value, Mapping) else "key"
            return f"{head}: unknown {what}; {self.expected}"
        return f"{head}: expected {self.expected}"


class ConfigError(ValueError):
    """A config that cannot be used; `problems` lists everything found, one message line each."""

    def __init__(self, problems: list[ConfigProblem] | tuple[ConfigProblem, ...]) -> None:
        self.problems: tuple[ConfigProblem, ...] = tuple(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


# --- formatting ------------------------------------------------------------------------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _is_hex_key(key: str) -> bool:
    """Bus addresses read best in hex (0x6A), in messages, dumps and docs alike."""
    return key.rsplit(".", 1)[-1].endswith("address")


def format_number(x: float | int) -> str:
    """A number as people write it in expectations: 26 rather than 26.0, 0.5, 1e-06."""
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch in ('"', "\\"):
            out.append("\\" + ch)
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_key(name: str) -> str:
    return name if _BARE_KEY.fullmatch(name) else _toml_string(name)


def format_value(value: Any, key: str = "") -> str:
    """A value as a TOML literal (so messages show what the file says): "i2c", 1666.0, 0x6C, true."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Enum):
        return format_value(value.value, key)
    if isinstance(value, int):
        return f"0x{value:02X}" if _is_hex_key(key) and value >= 0 else str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v, key) for v in value) + "]"
    if isinstance(value, Mapping):
        text = "{ " + ", ".join(f"{toml_key(str(k))} = {format_value(v, f'{key}.{k}')}"
                                for k, v in value.items()) + " }"
        return text if len(text) <= 60 else "{ ... }"
    if is_dataclass(value) and not isinstance(value, type):
        return format_value(config_to_dict(value), key)
    return str(value)  # TOML dates and times


def _format_choice(value: Any, key: str) -> str:
    if isinstance(value, float | int) and not isinstance(value, bool) and not _is_hex_key(key):
        return format_number(value)
    return format_value(value, key)


def format_choices(choices: tuple[Any, ...], key: str = "") -> str:
    return ", ".join(_format_choice(c, key) for c in choices)


# --- the schema, walked ----------------------------------------------------------------------------


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    """(T, True) for ``T | None``; (tp, False) otherwise."""
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _array_of(tp: Any) -> Any | None:
    """The element type of ``tuple[T, ...]`` / ``list[T]``; None if tp is not a homogeneous array."""
    origin = get_origin(tp)
    args = get_args(tp)
    if origin is list and len(args) == 1:
        return args[0]
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def _is_section_type(tp: Any) -> bool:
    return isinstance(tp, type) and is_dataclass(tp)


@dataclass(frozen=True, slots=True)
class SettingInfo:
    """One key of the schema with its metadata, as the docs, the dump and the command layer see it."""

    key: str  # dotted path, e.g. "sensor.bus.kind"
    name: str
    owner: type  # the section dataclass declaring it
    type: Any  # resolved type hint
    default: Any
    doc: str
    unit: str
    min: float | None
    max: float | None
    choices: tuple[Any, ...] | None
    example: str


@dataclass(frozen=True, slots=True)
class SectionInfo:
    """One table of the schema. ``array`` marks ``[[key]]`` (a tuple of sections)."""

    key: str  # "" for the top level
    cls: type
    doc: str  # the one-liner from section(...)
    array: bool = False


def _field_default(f: Any) -> Any:
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:
        return f.default_factory()
    return NO_VALUE


def iter_sections(cls: type = Config, prefix: str = "", doc: str = "",
                  array: bool = False) -> Iterator[SectionInfo]:
    """Every table, parents before children, in schema order."""
    yield SectionInfo(prefix, cls, doc or ((cls.__doc__ or "").strip().splitlines() or [""])[0], array)
    for f in fields(cls):
        tp, _ = _strip_optional(_hints(cls)[f.name])
        key = f"{prefix}.{f.name}" if prefix else f.name
        elem = _array_of(tp)
        if _is_section_type(tp):
            yield from iter_sections(tp, key, f.metadata.get("doc", ""))
        elif elem is not None and _is_section_type(elem):
            yield from iter_sections(elem, key, f.metadata.get("doc", ""), array=True)


def iter_settings(cls: type = Config, prefix: str = "") -> Iterator[SettingInfo]:
    """The keys declared directly in one table (not its sub-tables), in schema order."""
    for f in fields(cls):
        tp = _hints(cls)[f.name]
        base, _ = _strip_optional(tp)
        elem = _array_of(base)
        if _is_section_type(base) or (elem is not None and _is_section_type(elem)):
            continue
        m = f.metadata
        yield SettingInfo(f"{prefix}.{f.name}" if prefix else f.name, f.name, cls, tp, _field_default(f),
                          m.get("doc", ""), m.get("unit", ""), m.get("min"), m.get("max"),
                          m.get("choices"), m.get("example", ""))


def all_settings() -> Iterator[SettingInfo]:
    """Every key of the whole schema (outside arrays of tables), in schema order."""
    for sec in iter_sections():
        if not sec.array and not any(a.array and sec.key.startswith(a.key + ".")
                                     for a in iter_sections() if a.array):
            yield from iter_settings(sec.cls, sec.key)


def setting_info(key: str) -> SettingInfo:
    """The schema entry of a dotted key; KeyError if there is none."""
    for info in all_settings():
        if info.key == key:
            return info
    raise KeyError(key)


def get_value(cfg: Any, key: str) -> Any:
    """The value of a dotted key in a Config (or any section object)."""
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


# --- conversion and checks -------------------------------------------------------------------------

_BAD: Any = object()


def type_name(tp: Any) -> str:
    """How the docs and messages name a type."""
    base, optional = _strip_optional(tp)
    elem = _array_of(base)
    if base is bool:
        name = "boolean"
    elif base is int:
        name = "integer"
    elif base is float:
        name = "float"
    elif base is str:
        name = "string"
    elif isinstance(base, type) and issubclass(base, Enum):
        name = "string" if all(isinstance(m.value, str) for m in base) else "integer"
    elif elem is not None:
        name = "array of tables" if _is_section_type(elem) else f"array of {type_name(elem)}"
    elif get_origin(base) is tuple:
        name = f"array [{', '.join(type_name(a) for a in get_args(base))}]"
    elif get_origin(base) is dict:
        name = f"table of {type_name(get_args(base)[1])}"
    elif _is_section_type(base):
        name = "table"
    else:
        name = getattr(base, "__name__", str(base))
    return f"{name} (optional)" if optional else name


_EXPECT_TYPE = {"boolean": "true or false", "integer": "an integer", "float": "a number",
                "string": "a string", "table": "a table"}


def _expect_type(tp: Any) -> str:
    name = type_name(_strip_optional(tp)[0])
    return _EXPECT_TYPE.get(name, "an " + name if name[0] in "aeiou" else "a " + name)


def _looks_numeric(s: str) -> bool:
    try:
        int(s, 0)
        return True
    except ValueError:
        pass
    try:
        float(s)
        return True
    except ValueError:
        return False


class _Parser:
    """One pass over a file's data: converts values to the schema's types and records every problem."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.problems: list[ConfigProblem] = []
        self.bad_keys: set[str] = set()

    def problem(self, key: str, value: Any, expected: str, kind: ProblemKind) -> Any:
        self.problems.append(ConfigProblem(self.source, key, value, expected, kind))
        self.bad_keys.add(key)
        return _BAD

    # sections ------------------------------------------------------------------------------------
    def section(self, cls: type, data: Any, prefix: str) -> Any:
        if not isinstance(data, Mapping):
            return self.problem(prefix, data, f"a table [{prefix}]", ProblemKind.TYPE)
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for name, value in data.items():
            key = f"{prefix}.{name}" if prefix else name
            f = known.get(name)
            if f is None:
                self.problem(key, value, _suggest(cls, prefix, name), ProblemKind.UNKNOWN_KEY)
                continue
            converted = self.value(value, _hints(cls)[name], f.metadata, key)
            if converted is not _BAD:
                kwargs[name] = converted
        for name, f in known.items():
            key = f"{prefix}.{name}" if prefix else name
            if name not in data and _field_default(f) is NO_VALUE:
                self.problem(key, NO_VALUE, f"a value ({type_name(_hints(cls)[name])}): the key is required",
                             ProblemKind.MISSING_KEY)
        try:
            return cls(**kwargs)
        except (TypeError, ValueError) as exc:  # a component's own __post_init__ check
            self.problem(prefix or "(top level)", NO_VALUE, str(exc), ProblemKind.RULE)
            try:
                return cls()
            except (TypeError, ValueError):
                return _BAD

    # values --------------------------------------------------------------------------------------
    def value(self, value: Any, tp: Any, meta: Mapping[str, Any], key: str) -> Any:
        base, _ = _strip_optional(tp)
        elem = _array_of(base)
        if _is_section_type(base):
            return self.section(base, value, key)
        if elem is not None:
            if not isinstance(value, list):
                return self.problem(key, value, _expect_type(base), ProblemKind.TYPE)
            items = [self.value(v, elem, meta, f"{key}[{i}]") for i, v in enumerate(value)]
            if any(v is _BAD for v in items):
                self.bad_keys.add(key)
                return _BAD
            return tuple(items) if get_origin(base) is tuple else items
        if get_origin(base) is tuple:  # fixed-length tuple[A, B, C]
            args = get_args(base)
            if not isinstance(value, list) or len(value) != len(args):
                return self.problem(key, value, f"an array of {len(args)} values ({type_name(base)})",
                                    ProblemKind.TYPE)
            items = [self.value(v, a, meta, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args,
                                                                                          strict=True))]
            if any(v is _BAD for v in items):
                self.bad_keys.add(key)
                return _BAD
            return tuple(items)
        if get_origin(base) is dict:
            if not isinstance(value, Mapping):
                return self.problem(key, value, "a table", ProblemKind.TYPE)
            vt = get_args(base)[1]
            out = {str(k): self.value(v, vt, meta, f"{key}.{k}") for k, v in value.items()}
            return _BAD if any(v is _BAD for v in out.values()) else out
        converted = self.scalar(value, base, key)
        if converted is _BAD:
            return _BAD
        return self.check_meta(converted, meta, key, value)

    def scalar(self, value: Any, tp: Any, key: str) -> Any:
        expected = _expect_type(tp)
        hint = " (without quotes)" if isinstance(value, str) and _looks_numeric(value) else ""
        if tp is bool:
            if isinstance(value, bool):
                return value
            return self.problem(key, value, expected, ProblemKind.TYPE)
        if tp is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return value
            if hint and value.strip().lower().startswith(("0x", "0o", "0b")):
                hint = f" (write {value.strip()} without quotes: TOML reads hex, octal and binary integers)"
            return self.problem(key, value, expected + hint, ProblemKind.TYPE)
        if tp is float:
            if isinstance(value, int | float) and not isinstance(value, bool):
                if isinstance(value, float) and math.isnan(value):
                    return self.problem(key, value, "a number, not nan", ProblemKind.TYPE)
                return float(value)
            return self.problem(key, value, expected + hint, ProblemKind.TYPE)
        if tp is str:
            if isinstance(value, str):
                return value
            return self.problem(key, value, expected, ProblemKind.TYPE)
        if isinstance(tp, type) and issubclass(tp, Enum):
            try:
                return tp(value)
            except ValueError:
                return self.problem(key, value, "one of " + format_choices(tuple(m.value for m in tp), key),
                                    ProblemKind.CHOICE)
        if tp is Any:
            return value
        return self.problem(key, value, expected, ProblemKind.TYPE)

    def check_meta(self, value: Any, meta: Mapping[str, Any], key: str, raw: Any = NO_VALUE) -> Any:
        """Choices and range of a converted value; messages show ``raw``, the value as the file wrote it."""
        shown = value if raw is NO_VALUE else raw
        choices = meta.get("choices")
        unit = meta.get("unit") or ""
        if choices is not None and value not in choices:
            u = f" ({unit})" if unit else ""
            return self.problem(key, shown, f"one of {format_choices(tuple(choices), key)}{u}",
                                ProblemKind.CHOICE)
        lo, hi = meta.get("min"), meta.get("max")
        if isinstance(value, int | float) and not isinstance(value, bool) and (
                (lo is not None and value < lo) or (hi is not None and value > hi)):
            return self.problem(key, shown, _range_text(value, lo, hi, unit, key), ProblemKind.RANGE)
        return value


def _range_text(value: Any, lo: float | None, hi: float | None, unit: str, key: str = "") -> str:
    what = "an integer" if isinstance(value, int) else "a number"
    u = f" {unit}" if unit else ""

    def n(x: float) -> str:
        return f"0x{int(x):02X}" if _is_hex_key(key) else format_number(x)

    if lo is not None and hi is not None:
        return f"{what} from {n(lo)}{u} to {n(hi)}{u}"
    if lo is not None:
        return f"{what} of at least {n(lo)}{u}"
    return f"{what} of at most {n(hi)}{u}"  # type: ignore[arg-type]


def range_text(info: SettingInfo) -> str:
    """Allowed values of a key for the docs (units have their own column); "" when any value goes."""
    if info.choices is not None:
        return format_choices(tuple(info.choices), info.key)

    def n(x: float) -> str:
        return f"0x{int(x):02X}" if _is_hex_key(info.key) else format_number(x)

    if info.min is not None and info.max is not None:
        return f"{n(info.min)} … {n(info.max)}"
    if info.min is not None:
        return f"≥ {n(info.min)}"
    if info.max is not None:
        return f"≤ {n(info.max)}"
    return ""


def _suggest(cls: type, prefix: str, name: str) -> str:
    """'did you mean ...?' for an unknown key: a near name in the same table, else the same name elsewhere."""
    here = [f.name for f in fields(cls)]
    close = difflib.get_close_matches(name, here, n=1, cutoff=0.6)
    if close:
        return f"did you mean {prefix + '.' if prefix else ''}{close[0]}?"
    keys = [s.key for s in all_settings()] + [s.key for s in iter_sections() if s.key]
    same = [k for k in keys if k.rsplit(".", 1)[-1] == name]
    if same:
        return f"did you mean {same[0]}? (it belongs in [{same[0].rsplit('.', 1)[0]}])" \
            if "." in same[0] else f"did you mean {same[0]}?"
    leaves = {k.rsplit(".", 1)[-1]: k for k in keys}
    close = difflib.get_close_matches(name, list(leaves), n=1, cutoff=0.75)
    if close:
        return f"did you mean {leaves[close[0]]}?"
    where = f"[{prefix}]" if prefix else "the top level"
    return f"known keys of {where}: {', '.join(here)}"


# --- cross-key rules: the one place they are declared ----------------------------------------------


@dataclass(frozen=True, slots=True)
class Rule:
    """A constraint between keys. ``check`` returns what was expected when the config breaks it, else None.

    The problem is reported on ``key``; the rule is skipped when ``key`` or any key in ``reads``
    already has a problem of its own (its value was replaced by the default and would mislead).
    """

    key: str
    reads: tuple[str, ...]
    doc: str
    check: Callable[[Config], str | None]


GYRO_KEYS = ("sensor.gyro_full_scale_dps",)  # settings with no effect on a chip without a gyro

_ID = re.compile(r"[A-Za-z0-9_-]+")
_FACTORY = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


def _odr_rule(c: Config) -> str | None:
    allowed = regs.supported_odrs(c.sensor.chip)
    if c.sensor.odr_hz in allowed:
        return None
    return f"one of {format_choices(allowed)} for chip {c.sensor.chip}"


def _accel_fs_rule(c: Config) -> str | None:
    allowed = tuple(sorted(fs for fs, _ in regs.ACCEL_FS[c.sensor.chip].values()))
    if c.sensor.accel_full_scale_g in allowed:
        return None
    return f"one of {format_choices(allowed)} for chip {c.sensor.chip}"


def _gyro_rule(key: str) -> Callable[[Config], str | None]:
    default = get_value(Config(), key)

    def check(c: Config) -> str | None:
        if has_gyro(c.sensor.chip) or get_value(c, key) == default:
            return None
        return (f"no gyro setting (leave it out or at {format_value(default, key)}): chip {c.sensor.chip} "
                f"has no gyro; gyro settings apply to {', '.join(GYRO_CHIPS)} only")
    return check


def _mode_rule(c: Config) -> str | None:
    if c.estimator.mode != "dynamic" or has_gyro(c.sensor.chip):
        return None
    return (f'"static" for chip {c.sensor.chip}: dynamic tilt fuses the gyro '
            f"(sensor.chip = {', '.join(_toml_string(g) for g in GYRO_CHIPS)})")


def _factory_rule(c: Config) -> str | None:
    f = c.sensor.bus.factory
    if _FACTORY.fullmatch(f) or (f == "" and c.sensor.bus.kind != "factory"):
        return None
    return '"module:callable" (e.g. "mypkg.bridge:open_bus")' + (
        ' for sensor.bus.kind = "factory"' if c.sensor.bus.kind == "factory" else "")


def _replay_rule(c: Config) -> str | None:
    if c.sensor.emulator.scenario != "replay" or c.sensor.emulator.replay_file.strip():
        return None
    return 'the path of a motion CSV for sensor.emulator.scenario = "replay"'


def _backoff_rule(c: Config) -> str | None:
    d = c.daemon
    if d.recovery_backoff_s <= d.recovery_backoff_max_s:
        return None
    return f"at most daemon.recovery_backoff_max_s = {format_value(d.recovery_backoff_max_s)}"


def _lowpass_rule(c: Config) -> str | None:
    lp, odr = c.estimator.lowpass_hz, c.sensor.odr_hz
    if lp == 0.0 or lp < odr / 2:
        return None
    return (f"0 (off) or below {format_number(odr / 2)} Hz, half of sensor.odr_hz = {format_number(odr)} "
            "(a low-pass above the Nyquist frequency does nothing)")


def _timeout_rule(c: Config) -> str | None:
    period = c.sensor.fifo_watermark / c.sensor.odr_hz
    if c.sensor.read_timeout_s > period:
        return None
    return (f"more than {format_number(round(period, 3))} s = sensor.fifo_watermark / sensor.odr_hz "
            f"({c.sensor.fifo_watermark} / {format_number(c.sensor.odr_hz)} Hz, the time one FIFO batch "
            "takes to fill); 2 to 3 times that leaves room for jitter")


def _watermark_rule(c: Config) -> str | None:
    """The driver's own register arithmetic decides (words per sample differ by chip): one definition."""
    from gatewayd.sensors.open import driver_class

    try:
        driver_class(c.sensor.chip).build_config(c.sensor)
    except ValueError as exc:
        key, _, why = str(exc).partition(": ")
        if key.startswith("sensor.fifo_watermark"):
            return why
    return None


def _id_rule(key: str) -> Callable[[Config], str | None]:
    def check(c: Config) -> str | None:
        return None if _ID.fullmatch(get_value(c, key)) else \
            "letters, digits, '-' and '_' only (it is part of zenoh keys and log names)"
    return check


def _zenoh_rule(key: str) -> Callable[[Config], str | None]:
    """[outputs.zenoh]: key templates, endpoints, a client's router (in gatewayd.outputs.zenoh_settings)."""
    from gatewayd.outputs import zenoh_settings as zs

    def check(c: Config) -> str | None:
        z = c.outputs.zenoh
        if key.endswith((".key_prefix", ".alive_key")):
            return zs.key_template_problem(get_value(c, key))
        if key.endswith((".listen", ".connect")):
            return zs.endpoints_problem(get_value(c, key))
        return zs.client_problem(z)
    return check


def _mounting_rule(c: Config) -> str | None:
    from gatewayd.calibration.mounting import mounting_matrix

    try:
        mounting_matrix(c.calibration.mounting, accel_axes(c.sensor.chip))
    except ValueError as exc:
        return str(exc).partition(": ")[2]
    return None


def _modbus_rtu_rule(c: Config) -> str | None:
    from gatewayd.outputs.modbus.settings import rtu_port_problem

    return rtu_port_problem(c.outputs.modbus)


def _tpdo_rule(n: int) -> Callable[[Config], str | None]:
    def check(c: Config) -> str | None:
        from gatewayd.outputs.canopen.node import check_tpdo_settings

        return check_tpdo_settings(n, c.outputs.canopen.tpdos()[n])
    return check


def _j1939_range_rule(c: Config) -> str | None:
    j = c.outputs.j1939
    return None if j.address_min <= j.address_max else \
        f"at most outputs.j1939.address_max = {j.address_max}"


def _can_bitrate_rule(c: Config) -> str | None:
    co, j = c.outputs.canopen, c.outputs.j1939
    if not (co.enabled and j.enabled) or (co.interface, co.channel) != (j.interface, j.channel) \
            or co.bitrate == j.bitrate:
        return None
    return (f"{co.bitrate} as outputs.canopen.bitrate: both use {co.interface} {co.channel!r}, "
            "one bus has one bit rate")


RULES: tuple[Rule, ...] = (
    Rule("sensor.odr_hz", ("sensor.chip",), "Must be a rate the chip has: IIS2ICLX 12.5-833 Hz, "
         "ISM330DHCX 12.5-6667 Hz.", _odr_rule),
    Rule("sensor.accel_full_scale_g", ("sensor.chip",), "Must be a full scale the chip has: IIS2ICLX "
         "0.5/1/2/3 g, ISM330DHCX 2/4/8/16 g.", _accel_fs_rule),
    *(Rule(k, ("sensor.chip",), f"Only for {', '.join(GYRO_CHIPS)}; must stay at its default on a chip "
           "without a gyro.", _gyro_rule(k)) for k in GYRO_KEYS),
    Rule("estimator.mode", ("sensor.chip",), f'"dynamic" needs a gyro: sensor.chip = '
         f'{", ".join(_toml_string(g) for g in GYRO_CHIPS)}.', _mode_rule),
    Rule("sensor.bus.factory", ("sensor.bus.kind",), 'Required as "module:callable" when '
         'sensor.bus.kind = "factory".', _factory_rule),
    Rule("sensor.emulator.replay_file", ("sensor.emulator.scenario",), 'Required when '
         'sensor.emulator.scenario = "replay".', _replay_rule),
    Rule("daemon.recovery_backoff_s", ("daemon.recovery_backoff_max_s",), "At most "
         "daemon.recovery_backoff_max_s.", _backoff_rule),
    Rule("sensor.read_timeout_s", ("sensor.fifo_watermark", "sensor.odr_hz"), "More than "
         "sensor.fifo_watermark / sensor.odr_hz (one FIFO batch), or every batch would look late.",
         _timeout_rule),
    Rule("estimator.lowpass_hz", ("sensor.odr_hz",), "0 (off) or below half of sensor.odr_hz.",
         _lowpass_rule),
    Rule("sensor.fifo_watermark", ("sensor.chip", "sensor.odr_hz"), "The FIFO words it takes must fit in "
         "half the FIFO (IIS2ICLX at most 184 samples, ISM330DHCX 97).", _watermark_rule),
    Rule("gateway.id", (), "Letters, digits, '-' and '_' only.", _id_rule("gateway.id")),
    *(Rule(f"outputs.canopen.tpdo{n + 1}.mapping", (), "Existing PDO-mappable objects (docs/canopen.md), "
           "at most 8 and 64 bits.", _tpdo_rule(n)) for n in range(4)),
    Rule("outputs.j1939.address_min", ("outputs.j1939.address_max",), "At most outputs.j1939.address_max.",
         _j1939_range_rule),
    Rule("outputs.j1939.bitrate", ("outputs.j1939.interface", "outputs.j1939.channel",
                                   "outputs.canopen.bitrate", "outputs.canopen.interface",
                                   "outputs.canopen.channel"),
         "The same as outputs.canopen.bitrate when both use the same interface and channel.",
         _can_bitrate_rule),
    Rule("sensor.id", (), "Letters, digits, '-' and '_' only.", _id_rule("sensor.id")),
    *(Rule(f"outputs.zenoh.{k}", (), "A literal zenoh key expression; placeholders {gateway_id} and "
           "{sensor_id} only.", _zenoh_rule(f"outputs.zenoh.{k}")) for k in ("key_prefix", "alive_key")),
    *(Rule(f"outputs.zenoh.{k}", (), 'zenoh locators such as "tcp/127.0.0.1:7447".',
           _zenoh_rule(f"outputs.zenoh.{k}")) for k in ("listen", "connect")),
    Rule("outputs.zenoh.connect", ("outputs.zenoh.mode",), 'At least one endpoint (the router) when mode = '
         '"client".', _zenoh_rule("outputs.zenoh.mode")),
    Rule("calibration.mounting.x", ("calibration.mounting.y", "calibration.mounting.z", "sensor.chip"),
         "With y and z: a right-handed axis remap; on a 2-axis chip only x/y remaps and yaw alignment.",
         _mounting_rule),
    Rule("outputs.modbus.rtu.port", ("outputs.modbus.rtu.enabled", "outputs.modbus.enabled"), "Required when "
         "outputs.modbus.rtu.enabled = true.", _modbus_rtu_rule),
    *profile_rules(Rule, get_value),
)


def check_rules(cfg: Config, source: str = "<config>", skip: set[str] | frozenset[str] = frozenset()
                ) -> list[ConfigProblem]:
    """The cross-key problems of a Config; rules touching a key in ``skip`` are not evaluated."""
    out = []
    skip = set(skip)
    for rule in RULES:
        if rule.key in skip or any(k in skip for k in rule.reads):
            continue
        expected = rule.check(cfg)
        if expected is not None:
            skip.add(rule.key)  # later rules reading this key would only repeat the problem
            out.append(ConfigProblem(source, rule.key, get_value(cfg, rule.key), expected, ProblemKind.RULE))
    return out


# --- public entry points ---------------------------------------------------------------------------


def parse_config(data: Mapping[str, Any], source: str) -> Config:
    """Validate parsed TOML (a dict) against the schema; ConfigError lists every problem found."""
    parser = _Parser(source)
    cfg = parser.section(Config, data, "")
    if cfg is _BAD:  # only a broken component __post_init__ can get here
        raise ConfigError(parser.problems)
    problems = parser.problems + check_rules(cfg, source, parser.bad_keys)
    if problems:
        raise ConfigError(problems)
    return cfg


def parse_section(cls: type, data: Mapping[str, Any], source: str, prefix: str = "") -> Any:
    """Validate one table against any Settings dataclass declared with `setting` (no cross-key rules).

    For files other than the main config that reuse the same key declarations (e.g. a stored
    calibration); ``prefix`` is the dotted path used in messages.
    """
    parser = _Parser(source)
    obj = parser.section(cls, data, prefix)
    if parser.problems or obj is _BAD:
        raise ConfigError(parser.problems)
    return obj


_TOML_POS = re.compile(r"\s*\(at line (\d+), column (\d+)\)\s*$")


def loads_config(text: str, source: str) -> Config:
    """Parse TOML text; a syntax error becomes a ConfigProblem with line and column."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = _TOML_POS.search(msg)
        line, col = (int(m.group(1)), int(m.group(2))) if m else (None, None)
        detail = _TOML_POS.sub("", msg).replace(" (at end of document)", "")
        raise ConfigError([ConfigProblem(source, "", NO_VALUE, detail, ProblemKind.SYNTAX, line, col)]
                          ) from None
    return parse_config(data, source)


def load_config(path: str | os.PathLike[str]) -> Config:
    """Read and validate one TOML file; ConfigError (never OSError) when it is missing or wrong."""
    source = os.fspath(path)
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        reason = "no such file"
    except IsADirectoryError:
        reason = "is a directory, not a file"
    except PermissionError:
        reason = "permission denied"
    except OSError as exc:
        reason = exc.strerror or str(exc)
    else:
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError([ConfigProblem(source, "", NO_VALUE, f"cannot read config file: not UTF-8 "
                                             f"text (byte {exc.start})", ProblemKind.FILE)]) from None
        return loads_config(text, source)
    raise ConfigError([ConfigProblem(source, "", NO_VALUE, f"cannot read config file: {reason}",
                                     ProblemKind.FILE)])


def default_config_path() -> Path:
    """Where `run` looks without --config: $GATEWAYD_CONFIG if set, else /etc/gatewayd/gatewayd.toml."""
    env = os.environ.get(CONFIG_ENV)
    return Path(env) if env else SYSTEM_CONFIG_PATH


def resolve_config(cli_path: str | os.PathLike[str] | None) -> tuple[Config, Path | None]:
    """The config to run with and the file it came from (None = the embedded default `Config()`).

    An explicit --config must exist; the system path (or $GATEWAYD_CONFIG) is used only when present,
    so a fresh install runs the emulator out of the box.
    """
    if cli_path is not None:
        return load_config(cli_path), Path(cli_path)
    path = default_config_path()
    if path.exists():
        return load_config(path), path
    return Config(), None


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dicts/lists/scalars (TOML and JSON types) of a Config or section; None values left out."""

    def conv(v: Any) -> Any:
        if is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in fields(v) if getattr(v, f.name) is not None}
        if isinstance(v, Enum):
            return v.value
        if isinstance(v, list | tuple):
            return [conv(x) for x in v]
        if isinstance(v, Mapping):
            return {str(k): conv(x) for k, x in v.items()}
        return v

    return conv(cfg)


def apply_overrides(cfg: Config, changes: Mapping[str, Any], source: str = "<override>") -> Config:
    """A copy of ``cfg`` with dotted keys changed, validated exactly like a file (all rules included).

    For the CLI (--log-level, --mode) and the command layer (config writes over a protocol).
    """
    data = config_to_dict(cfg)
    bad = []
    for key, value in changes.items():
        node: Any = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {}) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node[leaf] = value
        else:
            bad.append(ConfigProblem(source, key, value, "a key inside a table", ProblemKind.UNKNOWN_KEY))
    if bad:
        raise ConfigError(bad)
    return parse_config(data, source)


def _is_table(v: Any) -> bool:
    return isinstance(v, Mapping)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list | tuple) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def dumps_toml(data: Mapping[str, Any] | Config, _path: tuple[str, ...] = ()) -> str:
    """TOML text of a Config (or nested dict): what ``check-config --print`` shows; loads back equal."""
    if not isinstance(data, Mapping):
        data = config_to_dict(data)
    lines: list[str] = []
    dotted = ".".join(toml_key(p) for p in _path)
    scalars = [(k, v) for k, v in data.items() if not _is_table(v) and not _is_table_array(v)]
    tables = [(k, v) for k, v in data.items() if _is_table(v)]
    arrays = [(k, v) for k, v in data.items() if _is_table_array(v)]
    if _path and (scalars or not (tables or arrays)):
        lines.append(f"[{dotted}]")
    for k, v in scalars:
        lines.append(f"{toml_key(k)} = {format_value(v, '.'.join((*_path, k)))}")
    for k, v in tables:
        sub = dumps_toml(v, (*_path, k))
        if sub:
            lines.extend(["", sub] if lines else [sub])
    for k, items in arrays:
        for item in items:
            head = f"[[{'.'.join(toml_key(p) for p in (*_path, k))}]]"
            body = dumps_toml(item, (*_path, k)).split("\n")
            body = [ln for ln in body if ln != f"[{'.'.join(toml_key(p) for p in (*_path, k))}]"]
            lines.extend(["", head, *body])
    return "\n".join(lines).strip("\n") + ("\n" if not _path else "")
