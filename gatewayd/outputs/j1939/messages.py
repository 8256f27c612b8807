"""The J1939 messages, defined once (`MESSAGES`): the encoder packs frames from the table and
`dbc_text` writes docs/gatewayd-j1939.dbc from it (`gatewayd j1939-dbc`); the NAME layout."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs.j1939.settings import J1939Settings

PGN_SSI2 = 61481  # 0xF029
PGN_SSI = 61459  # 0xF013
PGN_ADDRESS_CLAIMED = 60928  # 0xEE00
PGN_REQUEST = 59904  # 0xEA00
PGN_ACKNOWLEDGMENT = 59392  # 0xE800: ACK (control 0) / NACK (control 1)
PGN_TP_CM = 60416  # 0xEC00: transport protocol connection management (BAM, RTS/CTS)
PGN_TP_DT = 60160  # 0xEB00: transport protocol data transfer
PGN_DM1 = 65226  # 0xFECA: active diagnostic trouble codes
PGN_DM2 = 65227  # 0xFECB: previously active diagnostic trouble codes
PGN_DM3 = 65228  # 0xFECC: clear previously active DTCs (requested)
PGN_DM11 = 65235  # 0xFED3: clear active DTCs (requested)
PGN_COMMANDED_ADDRESS = 65240  # 0xFED8: NAME + new address, 9 bytes (always by transport protocol)
PGN_SOFTWARE_ID = 65242  # 0xFEDA
PGN_COMPONENT_ID = 65259  # 0xFEEB
ADDRESS_NULL = 254  # "cannot claim"
ADDRESS_GLOBAL = 255
DBC_SOURCE_ADDRESS = 128  # J1939Settings().source_address: the frame IDs of docs/gatewayd-j1939.dbc


@dataclass(frozen=True, slots=True)
class Signal:
    name: str
    start: int  # bit position, little-endian (Intel) numbering
    length: int
    scale: float = 1.0
    offset: float = 0.0
    minimum: float = 0.0
    maximum: float = 0.0
    unit: str = ""
    spn: int = 0
    comment: str = ""


@dataclass(frozen=True, slots=True)
class Message:
    name: str
    pgn: int
    signals: tuple[Signal, ...]
    comment: str
    priority: int = 3  # the default priority (the DBC's frame ID carries it)


_FOM = "00 fully functional, 01 degraded, 10 error, 11 not available"
_LAMP = "00 off, 01 on, 11 not available"
_COMP = "00 off (static mode), 01 on (dynamic mode), 10 error, 11 not available"
MESSAGES: tuple[Message, ...] = (
    Message("SSI2", PGN_SSI2, (
        Signal("PitchAngleExtRange", 0, 24, 1 / 32768, -250.0, -250.0, 252.0, "deg", 4976,
               "Longitudinal slope (pitch)"),
        Signal("RollAngleExtRange", 24, 24, 1 / 32768, -250.0, -250.0, 252.0, "deg", 4977,
               "Lateral slope (roll)"),
        Signal("PitchAngleExtRangeComp", 48, 2, maximum=3, spn=4978, comment=_COMP),
        Signal("PitchAngleExtRangeFom", 50, 2, maximum=3, spn=4979, comment=_FOM),
        Signal("RollAngleExtRangeComp", 52, 2, maximum=3, spn=4980, comment=_COMP),
        Signal("RollAngleExtRangeFom", 54, 2, maximum=3, spn=4981, comment=_FOM),
        Signal("PitchRollExtRangeLatency", 56, 8, 0.5, 0.0, 0.0, 125.0, "ms", 4982,
               "Age of the angles when sent"),
    ), "Slope Sensor Information 2"),
    Message("SSI", PGN_SSI, (
        Signal("PitchAngle", 0, 16, 0.002, -64.0, -64.0, 64.51, "deg", 3318, "Longitudinal slope (pitch)"),
        Signal("RollAngle", 16, 16, 0.002, -64.0, -64.0, 64.51, "deg", 3319, "Lateral slope (roll)"),
        Signal("PitchRate", 32, 16, 0.002, -64.0, -64.0, 64.51, "deg/s", 3322, "Not available (0xFFFF)"),
        Signal("PitchAngleFom", 48, 2, maximum=3, spn=3323, comment=_FOM),
        Signal("RollAngleFom", 50, 2, maximum=3, spn=3324, comment=_FOM),
        Signal("PitchRateFom", 52, 2, maximum=3, spn=3325, comment=_FOM),
        Signal("PitchRollCompensated", 54, 2, maximum=3, spn=3326, comment=_COMP),
        Signal("PitchRollLatency", 56, 8, 0.5, 0.0, 0.0, 125.0, "ms", 3327, "Age of the angles when sent"),
    ), "Slope Sensor Information"),
    # DM1 as its single-frame form (no or one active DTC); with more DTCs it is sent by BAM
    # (TP.CM/TP.DT, see dm.py and docs/j1939.md) and the DTCs repeat every 4 bytes after byte 2.
    Message("DM1", PGN_DM1, (
        Signal("ProtectLampStatus", 0, 2, maximum=3, spn=987, comment=_LAMP),
        Signal("AmberWarningLampStatus", 2, 2, maximum=3, spn=624, comment=_LAMP),
        Signal("RedStopLampStatus", 4, 2, maximum=3, spn=623, comment=_LAMP),
        Signal("MalfunctionIndicatorLampStatus", 6, 2, maximum=3, spn=1213, comment=_LAMP),
        Signal("FlashLamps", 8, 8, maximum=255, spn=3038,
               comment="Lamp flash states: 0xFF (not used, no flashing)"),
        Signal("DTC1_SPN", 16, 16, maximum=65535, spn=1214,
               comment="Low 16 bits of the SPN of the first active DTC (0 = none; ours are 520192 + n)"),
        Signal("DTC1_FMI", 32, 5, maximum=31, spn=1215, comment="Failure mode identifier"),
        Signal("DTC1_SPN_High", 37, 3, maximum=7, spn=1214,
               comment="High 3 bits of the SPN (SPN = DTC1_SPN + 65536 * DTC1_SPN_High)"),
        Signal("DTC1_OccurrenceCount", 48, 7, maximum=127, spn=1216,
               comment="Activations since the last clear (DM3/DM11), 127 = not available"),
        Signal("DTC1_ConversionMethod", 55, 1, maximum=1, spn=1706,
               comment="0: J1939-73 version 4 SPN layout"),
    ), "Active Diagnostic Trouble Codes", priority=6),
)
BY_NAME = {m.name: m for m in MESSAGES}
DEGRADING = ResultFlag.NOT_AT_REST | ResultFlag.EXTERNAL_ACCEL | ResultFlag.CALIBRATING


def frame_id(priority: int, pgn: int, source: int, dest: int = ADDRESS_GLOBAL) -> int:
    """29-bit J1939 identifier; PDU1 PGNs (PF < 240) carry the destination in PS."""
    pf = (pgn >> 8) & 0xFF
    if pf < 240:
        pgn = (pgn & 0x3FF00) | dest
    return (priority & 7) << 26 | (pgn & 0x3FFFF) << 8 | (source & 0xFF)


def pack(message: Message, raw: dict[str, int]) -> bytes:
    """Pack raw signal values (unset bits = 1, 'not available')."""
    word = (1 << 64) - 1
    for s in message.signals:
        mask = (1 << s.length) - 1
        word &= ~(mask << s.start)
        word |= (raw.get(s.name, mask) & mask) << s.start
    return word.to_bytes(8, "little")


def _angle_raw(deg: float, s: Signal, ok: bool) -> tuple[int, bool]:
    """(raw, in range): the J1939 error indicator (0xFE.. in the top byte) when not ok or out of range."""
    error = 0xFE << (s.length - 8)
    if not ok or not math.isfinite(deg):
        return error, False
    raw = round((deg - s.offset) / s.scale)
    limit = round((s.maximum - s.offset) / s.scale)
    if raw < 0 or raw > limit:
        return error, False
    return raw, True


def fom(result: TiltResult) -> int:
    if not result.valid:
        return 0b10
    return 0b01 if result.flags & DEGRADING else 0b00


def encode_ssi2(result: TiltResult, latency_ms: float) -> bytes:
    m = BY_NAME["SSI2"]
    sig = {s.name: s for s in m.signals}
    f = fom(result)
    comp = 0b01 if result.mode == "dynamic" else 0b00
    pitch, ok_p = _angle_raw(result.slope_long_deg, sig["PitchAngleExtRange"], result.valid)
    roll, ok_r = _angle_raw(result.slope_lat_deg, sig["RollAngleExtRange"], result.valid)
    return pack(m, {
        "PitchAngleExtRange": pitch, "RollAngleExtRange": roll,
        "PitchAngleExtRangeComp": comp, "RollAngleExtRangeComp": comp,
        "PitchAngleExtRangeFom": f if ok_p else 0b10, "RollAngleExtRangeFom": f if ok_r else 0b10,
        "PitchRollExtRangeLatency": min(250, max(0, round(latency_ms / 0.5))),
    })


def encode_ssi(result: TiltResult, latency_ms: float) -> bytes:
    m = BY_NAME["SSI"]
    sig = {s.name: s for s in m.signals}
    f = fom(result)
    pitch, ok_p = _angle_raw(result.slope_long_deg, sig["PitchAngle"], result.valid)
    roll, ok_r = _angle_raw(result.slope_lat_deg, sig["RollAngle"], result.valid)
    return pack(m, {
        "PitchAngle": pitch, "RollAngle": roll, "PitchRate": 0xFFFF,
        "PitchAngleFom": f if ok_p else 0b10, "RollAngleFom": f if ok_r else 0b10, "PitchRateFom": 0b11,
        "PitchRollCompensated": 0b01 if result.mode == "dynamic" else 0b00,
        "PitchRollLatency": min(250, max(0, round(latency_ms / 0.5))),
    })


def make_name(s: J1939Settings, gateway_id: str = "gw1") -> int:
    """The 64-bit J1939 NAME (J1939-81 field layout)."""
    identity = s.identity_number or (zlib.crc32(gateway_id.encode()) & 0x1FFFFF)
    return (identity | s.manufacturer_code << 21 | s.ecu_instance << 32 | s.function_instance << 35
            | s.function << 40 | s.vehicle_system << 49 | s.vehicle_system_instance << 56
            | s.industry_group << 60 | int(s.arbitrary_address_capable) << 63)


def dbc_text(source_address: int = DBC_SOURCE_ADDRESS) -> str:
    """docs/gatewayd-j1939.dbc: our messages. J1939 DBC convention: 29-bit IDs with the default
    priority, the PGN and the source address the node claims by default (so ``decode_message(0x0CF02980)``
    finds SSI2), ``VFrameFormat`` J1939PG, ``ProtocolType`` J1939. A node on another address:
    load with ``frame_id_mask=0x03FFFF00`` and look up with ``get_message_by_frame_id``."""
    lines = ['VERSION "gatewayd"', "", "NS_ :", "", "BS_:", "", "BU_: gatewayd", ""]
    attrs = []
    for m in MESSAGES:
        fid = frame_id(m.priority, m.pgn, source_address) | 0x80000000  # DBC: bit 31 = extended frame
        lines.append(f"BO_ {fid} {m.name}: 8 gatewayd")
        for s in m.signals:
            lines.append(f' SG_ {s.name} : {s.start}|{s.length}@1+ ({s.scale:.10g},{s.offset:.10g}) '
                         f'[{s.minimum:.10g}|{s.maximum:.10g}] "{s.unit}" Vector__XXX')
        lines.append("")
        attrs.append(f'CM_ BO_ {fid} "{m.comment} (PGN {m.pgn}), priority {m.priority} default";')
        attrs += [f'CM_ SG_ {fid} {s.name} "SPN {s.spn}: {s.comment}";' for s in m.signals]
        attrs.append(f"BA_ \"VFrameFormat\" BO_ {fid} 3;")
    lines += [*attrs, "",
              'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";',
              'BA_DEF_ "ProtocolType" STRING;',
              'BA_DEF_DEF_ "VFrameFormat" "J1939PG";',
              'BA_DEF_DEF_ "ProtocolType" "J1939";',
              'BA_ "ProtocolType" "J1939";', ""]
    return "\n".join(lines)


def add_arguments(parser: object) -> None:
    parser.add_argument("--output", "-o", default="-", help="file to write (default: stdout)")  # type: ignore[attr-defined]


def main(args: object) -> int:
    """``gatewayd j1939-dbc``: print or write the DBC of our messages."""
    text = dbc_text()
    out = getattr(args, "output", "-")
    if out == "-":
        print(text, end="")
    else:
        with open(out, "w", encoding="utf-8") as f:
            f.write(text)
    return 0
