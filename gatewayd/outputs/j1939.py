"""SAE J1939 slope sensor node: SSI2 (PGN 61481) and SSI (PGN 61459), with address claiming.

The messages are defined once in `MESSAGES`: the encoder packs frames from it and `dbc_text`
writes docs/gatewayd-j1939.dbc from it (a test decodes our frames with cantools and that file).

- Angles: the slope axes every output reports (``slope_long_deg`` as pitch, ``slope_lat_deg`` as
  roll; set ``[slope] source = "pitch_roll"`` for Euler pitch/roll, as the SICK/Axiomatic devices).
- Figure of merit (SPN 4979/4981, 3323/3324): 00 fully functional when the result is valid, 01
  degraded when valid but disturbed (NOT_AT_REST, EXTERNAL_ACCEL, CALIBRATING), 10 error when
  invalid (the angle then carries the J1939 error indicator 0xFE0000 / 0xFE00).
- Compensation (SPN 4978/4980, 3326): 01 "on" in dynamic mode (gyro fusion compensates
  accelerations), 00 "off" in static mode: the common J1939 2-bit coding (sources disagree, see
  docs/canopen.md).
- Latency (SPN 4982/3327): time the result waited in this output before the frame, 0.5 ms/bit.
- Address claim (J1939-81): NAME with the arbitrary-address-capable bit; on a lost contention the
  node takes the next free address in ``[address_min, address_max]`` or, if not capable, sends
  "cannot claim" (source address 254) and goes silent. It answers requests for PGN 60928.

Why no J1939 library: ``can-j1939`` 2.0.12 (2022) opens its own bus and Notifier, which cannot share
the wire with the CANopen node (python-can allows one Notifier per bus); address claiming and two
broadcast PGNs are a page of code.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import zlib
from dataclasses import dataclass
from typing import Any

from gatewayd.config.fields import Rule, setting
from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.outputs.can_bus import BITRATES

log = logging.getLogger("gatewayd.j1939")

PGN_SSI2 = 61481  # 0xF029
PGN_SSI = 61459  # 0xF013
PGN_ADDRESS_CLAIMED = 60928  # 0xEE00
PGN_REQUEST = 59904  # 0xEA00
ADDRESS_NULL = 254  # "cannot claim"
ADDRESS_GLOBAL = 255
CLAIM_WAIT_S = 0.25  # J1939-81: wait after the claim before other traffic (addresses 128-247)


@dataclass(frozen=True, slots=True)
class J1939Settings:
    """SAE J1939 slope sensor messages (SSI2/SSI) with a claimed address."""

    enabled: bool = setting(True, doc="Run the J1939 node (the embedded default: on a python-can "
                            "`virtual` channel).")
    interface: str = setting("virtual", doc="python-can interface (`socketcan`, `slcan`, `pcan`, ...); "
                             "the same interface and channel as [outputs.canopen] shares one bus.",
                             example="socketcan")
    channel: str = setting("gatewayd", doc="python-can channel (`can0`, a serial port, ...).",
                           example="can0")
    bitrate: int = setting(250_000, doc="Bit rate (J1939-11: 250 kbit/s; ignored by `virtual`).",
                           unit="bit/s", choices=BITRATES)
    open_delay_s: float = setting(0.0, doc="slcan only: wait after opening the serial port.", unit="s",
                                  min=0.0, max=10.0)
    rate_hz: float = setting(200.0, doc="Results per second handed to the node (the frames have their "
                             "own periods); 0 = every sample.", unit="Hz", min=0.0, max=10000.0)
    source_address: int = setting(128, doc="Preferred source address (claimed at start).", min=0, max=253)
    arbitrary_address_capable: bool = setting(True, doc="On a lost address contention take a free address "
                                              "in address_min..address_max (NAME bit 63).")
    address_min: int = setting(128, doc="Lowest address taken after a lost contention.", min=0, max=253)
    address_max: int = setting(247, doc="Highest address taken after a lost contention.", min=0, max=253)
    identity_number: int = setting(0, doc="NAME identity number (21 bit); 0 = derived from gateway.id.",
                                   min=0, max=2**21 - 1)
    manufacturer_code: int = setting(0, doc="NAME manufacturer code (11 bit, assigned by SAE).", min=0,
                                     max=2**11 - 1)
    function: int = setting(145, doc="NAME function (145 = inertial sensor, as SICK TMS/TMM88).", min=0,
                            max=255)
    function_instance: int = setting(0, doc="NAME function instance.", min=0, max=31)
    ecu_instance: int = setting(0, doc="NAME ECU instance.", min=0, max=7)
    vehicle_system: int = setting(0, doc="NAME vehicle system.", min=0, max=127)
    vehicle_system_instance: int = setting(0, doc="NAME vehicle system instance.", min=0, max=15)
    industry_group: int = setting(0, doc="NAME industry group (0 global, 2 agriculture, 3 construction, "
                                  "...).", min=0, max=7)
    priority: int = setting(3, doc="Priority of SSI2/SSI (J1939 default 3).", min=0, max=7)
    ssi2_period_ms: int = setting(10, doc="SSI2 (PGN 61481) period; 0 = not sent.", unit="ms", min=0,
                                  max=60000)
    ssi_period_ms: int = setting(0, doc="SSI (PGN 61459, +-64 deg at 0.002 deg) period; 0 = not sent.",
                                 unit="ms", min=0, max=60000)


# --- the message table (one definition: encoder and DBC) ------------------------------------------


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


_FOM = "00 fully functional, 01 degraded, 10 error, 11 not available"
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


def dbc_text(source_address: int = 0xFE) -> str:
    """docs/gatewayd-j1939.dbc: our messages, frame IDs with the given source address."""
    lines = ['VERSION "gatewayd"', "", "NS_ :", "", "BS_:", "", "BU_: gatewayd", ""]
    attrs = []
    for m in MESSAGES:
        fid = frame_id(3, m.pgn, source_address) | 0x80000000  # DBC: bit 31 = extended frame
        lines.append(f"BO_ {fid} {m.name}: 8 gatewayd")
        for s in m.signals:
            lines.append(f' SG_ {s.name} : {s.start}|{s.length}@1+ ({s.scale:.10g},{s.offset:.10g}) '
                         f'[{s.minimum:.10g}|{s.maximum:.10g}] "{s.unit}" Vector__XXX')
        lines.append("")
        attrs.append(f'CM_ BO_ {fid} "{m.comment} (PGN {m.pgn}), priority 3 default";')
        attrs += [f'CM_ SG_ {fid} {s.name} "SPN {s.spn}: {s.comment}";' for s in m.signals]
        attrs.append(f"BA_ \"VFrameFormat\" BO_ {fid} 3;")
    lines += [*attrs, "",
              'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG";',
              'BA_DEF_ "ProtocolType" STRING;',
              'BA_DEF_DEF_ "VFrameFormat" "J1939PG";',
              'BA_DEF_DEF_ "ProtocolType" "J1939";',
              'BA_ "ProtocolType" "J1939";', ""]
    return "\n".join(lines)


# --- the node -------------------------------------------------------------------------------------


class J1939Node:
    """Address claim and periodic SSI2/SSI on a `SharedBus` (own thread; `update` from the loop)."""

    def __init__(self, settings: J1939Settings, shared: object, gateway_id: str = "gw1") -> None:
        from gatewayd.outputs import can_bus

        self.s = settings
        self.shared: can_bus.SharedBus = shared  # type: ignore[assignment]
        self.stats = can_bus.SendStats()
        self.name = make_name(settings, gateway_id)
        self.address = settings.source_address
        self.claimed_at = math.inf
        self.others: dict[int, int] = {}  # address -> NAME of other claimants
        self.lost = False  # cannot claim: silent
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._closing = False
        self._result: TiltResult | None = None
        self._arrived = 0.0
        self.sent = {"SSI2": 0, "SSI": 0}
        self._listener = _Listener(self)
        self.shared.add_listener(self._listener)
        self._claim()
        self._thread = threading.Thread(target=self._run, name="j1939", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing = True
        self._wake.set()
        self.shared.remove_listener(self._listener)
        self._thread.join(1.0)

    def update(self, result: TiltResult) -> None:
        with self._lock:
            self._result = result
            self._arrived = time.monotonic()

    # address claim ---------------------------------------------------------------------------------
    def _send(self, can_id: int, data: bytes) -> bool:
        import can

        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=True, check=True)
        return self.shared.send(msg, self.stats)

    def _claim(self) -> None:
        with self._lock:
            self._send(frame_id(6, PGN_ADDRESS_CLAIMED, self.address), self.name.to_bytes(8, "little"))
            self.claimed_at = time.monotonic()
            log.info("J1939: claiming address %d (NAME 0x%016X)", self.address, self.name)

    def _cannot_claim(self) -> None:
        self.lost = True
        self.address = ADDRESS_NULL
        self._send(frame_id(6, PGN_ADDRESS_CLAIMED, ADDRESS_NULL), self.name.to_bytes(8, "little"))
        log.error("J1939: no address could be claimed; sent cannot-claim and stopped sending")

    def on_frame(self, arbitration_id: int, data: bytes) -> None:
        pf = (arbitration_id >> 16) & 0xFF
        ps = (arbitration_id >> 8) & 0xFF
        sa = arbitration_id & 0xFF
        with self._lock:
            if self._closing:
                return
            if pf == 0xEE and len(data) == 8:
                other = int.from_bytes(data, "little")
                if other == self.name:
                    return
                if sa != ADDRESS_NULL:
                    self.others[sa] = other
                if sa == self.address and not self.lost:
                    if self.name < other:
                        self._claim()  # we win: defend the address
                    else:
                        self._lose()
            elif pf == 0xEA and len(data) >= 3 and ps in (ADDRESS_GLOBAL, self.address) \
                    and int.from_bytes(data[:3], "little") == PGN_ADDRESS_CLAIMED:
                if self.lost:
                    name = self.name.to_bytes(8, "little")
                    self._send(frame_id(6, PGN_ADDRESS_CLAIMED, ADDRESS_NULL), name)
                else:
                    self._claim()

    def _lose(self) -> None:
        if not self.s.arbitrary_address_capable:
            self._cannot_claim()
            return
        lo, hi = self.s.address_min, self.s.address_max
        candidates = [a for a in range(lo, hi + 1) if a not in self.others and a != self.address]
        if not candidates:
            self._cannot_claim()
            return
        old, self.address = self.address, candidates[0]
        log.warning("J1939: address %d lost to a higher-priority NAME; claiming %d", old, self.address)
        self._claim()

    # sending ---------------------------------------------------------------------------------------
    def _run(self) -> None:
        due = {"SSI2": 0.0, "SSI": 0.0}
        periods = {"SSI2": self.s.ssi2_period_ms / 1000, "SSI": self.s.ssi_period_ms / 1000}
        while not self._closing:
            now = time.monotonic()
            with self._lock:
                may_send = not self.lost and (now - self.claimed_at >= CLAIM_WAIT_S or self.address < 128
                                              or self.address > 247)
                result, arrived, sa = self._result, self._arrived, self.address
            nxt = now + 0.5
            for name, period in periods.items():
                if period <= 0:
                    continue
                if now >= due[name]:
                    if may_send and result is not None:
                        latency = (time.monotonic() - arrived) * 1000
                        pgn, enc = (PGN_SSI2, encode_ssi2) if name == "SSI2" else (PGN_SSI, encode_ssi)
                        if self._send(frame_id(self.s.priority, pgn, sa), enc(result, latency)):
                            self.sent[name] += 1
                    due[name] = due[name] + period if now - due[name] < period else now + period
                nxt = min(nxt, due[name])
            if not may_send:
                nxt = min(nxt, now + 0.01)
            self._wake.wait(max(0.0, nxt - time.monotonic()))


class _Listener:
    """python-can listener: extended frames to the J1939 node."""

    def __init__(self, node: J1939Node) -> None:
        self.node = node

    def on_message_received(self, msg: object) -> None:
        if getattr(msg, "is_extended_id", False) and not getattr(msg, "is_error_frame", False):
            self.node.on_frame(msg.arbitration_id, bytes(msg.data))  # type: ignore[attr-defined]

    def on_error(self, exc: Exception) -> None:
        log.error("J1939: receive error: %r", exc)

    def stop(self) -> None:
        pass

    def __call__(self, msg: object) -> None:
        self.on_message_received(msg)


class J1939Output(Output):
    """``[outputs.j1939]``: the daemon's handle on one `J1939Node`."""

    name = "j1939"

    def __init__(self, settings: J1939Settings) -> None:
        super().__init__()
        self.settings = settings
        self.shared: object | None = None
        self.node: J1939Node | None = None

    async def start(self) -> None:
        from gatewayd.outputs import can_bus

        s = self.settings
        shared = can_bus.acquire(s.interface, s.channel, s.bitrate, s.open_delay_s)
        gw_id = self.gateway.config().gateway.id if self.gateway is not None else "gw1"
        try:
            self.node = J1939Node(s, shared, gw_id)
        except Exception:
            can_bus.release(shared, linger_s=0)
            raise
        self.shared = shared
        if self.last_snapshot is not None:  # a rebuild keeps sending the newest result at once
            self.node.update(self.last_snapshot.result)
        self._health.ok = True

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        if self.node is None:
            return
        self.node.update(snapshot.result)
        h = self._health
        h.errors = self.node.stats.errors
        h.ok = not self.node.stats.failing and not self.node.lost
        if self.node.stats.failing:
            h.last_error = self.node.stats.last_error
        elif self.node.lost:
            h.last_error = "J1939: no source address could be claimed"

    async def stop(self) -> None:
        from gatewayd.outputs import can_bus

        if self.node is not None:
            self.node.close()
            self.node = None
        if self.shared is not None:
            can_bus.release(self.shared)  # type: ignore[arg-type]
            self.shared = None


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


# --- cross-key rules of [outputs.j1939] (collected by gatewayd.config.rules) ----------------------


def _j1939_range_rule(c: Any) -> str | None:
    j = c.outputs.j1939
    return None if j.address_min <= j.address_max else \
        f"at most outputs.j1939.address_max = {j.address_max}"


def _can_bitrate_rule(c: Any) -> str | None:
    co, j = c.outputs.canopen, c.outputs.j1939
    if not (co.enabled and j.enabled) or (co.interface, co.channel) != (j.interface, j.channel) \
            or co.bitrate == j.bitrate:
        return None
    return (f"{co.bitrate} as outputs.canopen.bitrate: both use {co.interface} {co.channel!r}, "
            "one bus has one bit rate")


def rules() -> list[Rule]:
    """Cross-key rules of [outputs.j1939] (the bit rate it shares with CANopen on one bus)."""
    return [
        Rule("outputs.j1939.address_min", ("outputs.j1939.address_max",),
             "At most outputs.j1939.address_max.", _j1939_range_rule),
        Rule("outputs.j1939.bitrate", ("outputs.j1939.interface", "outputs.j1939.channel",
                                       "outputs.canopen.bitrate", "outputs.canopen.interface",
                                       "outputs.canopen.channel"),
             "The same as outputs.canopen.bitrate when both use the same interface and channel.",
             _can_bitrate_rule),
    ]
