"""The Modbus register record and its codec: what one entry is, and how a value becomes words and back.

The map (`map.py`) lists the entries; this module knows nothing of addresses, only of types:
protocol addresses are 0-based; bytes inside a register are big-endian (Modbus); the two registers
of every 32-bit value follow ``word_order`` (default high word first); a scaled integer is value /
resolution, rounded; a value that does not exist (no sample yet, sensor fault: NaN) reads as the
type's sentinel (int16 -32768 = 0x8000, uint16 65535, int32 -2147483648, uint32 0xFFFFFFFF, float32
NaN), and a value outside the type's range saturates at the type's limit short of the sentinel.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from gatewayd.config.load import get_value

if TYPE_CHECKING:
    from gatewayd.config.schema import Config
    from gatewayd.estimators.result import TiltResult
    from gatewayd.outputs.snapshot import GatewayStatus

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


# --- getters shared by every block of the map -----------------------------------------------------


def res(attr: str) -> Callable[[Frame], Any]:
    """A getter: an attribute of the frame's result (None without a result)."""
    return lambda f: None if f.result is None else getattr(f.result, attr)


def angle(attr: str) -> Callable[[Frame], Any]:
    """A getter for an angle: None (the type's sentinel, e.g. int16 0x8000) unless the result is valid
    and fresh, so a PLC that reads only the angle registers never sees a clipped or stale angle that looks
    good (the same rule as the CANopen 6010h/6020h error value and the J1939 error indicator)."""
    def get(f: Frame) -> Any:
        r = f.result
        if r is None or not r.valid or f.stale:
            return None
        return getattr(r, attr)
    return get


def cfg(key: str) -> Callable[[Frame], Any]:
    """A getter: a config value (dotted key) of the frame's config."""
    return lambda f: None if f.config is None else get_value(f.config, key)


def cfg_code(key: str, codes: tuple[Any, ...]) -> Callable[[Frame], Any]:
    """A getter: the code (position in ``codes``) of a config value."""
    def get(f: Frame) -> Any:
        v = cfg(key)(f)
        return codes.index(v) if v in codes else None
    return get


def profile(f: Frame) -> Any:
    """The frame's ProfileReport (None without a result or with profiles off)."""
    return None if f.result is None else getattr(f.result, "profile", None)


__all__ = [
    "HOLDING", "INPUT", "LIMITS", "SENTINEL", "UNLOCK_KEY", "WIDTH", "WORD_ORDER_PATTERN", "DecodeError",
    "Frame", "Register", "cfg", "cfg_code", "decode_words", "decode_write", "encode_value", "profile", "res",
]
