"""The Modbus application layer: one request PDU in, one response PDU out (MODBUS Application Protocol
Specification V1.1b3). The transports (`tcp.py`, `rtu.py`) only frame; everything a function code
means is here, once, so TCP and RTU answer the same bytes.

Supported: FC 03 / 04 (read holding / input registers), FC 06 / 16 (write single / multiple
holding registers), FC 23 (read/write multiple registers: the write is done first), FC 43 / 14
(read device identification). Anything else, coils and discrete inputs included, is exception 01.

The order of the checks is the spec's (figures 9-20): function code (01), then quantity and the
byte count against the PDU length (03), then the address range (02), then execution (03 for a value
the configuration refuses, 01 when the server is in the wrong state: writes disabled, write window
not open, a command refused now; 04 only for a real failure such as a save that could not write).
"""

from __future__ import annotations

import enum
import logging
import struct
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gatewayd.outputs.modbus.live import LiveRegisters, Session


log = logging.getLogger("gatewayd.modbus")


class Exc(enum.IntEnum):
    """Modbus exception codes this server sends."""

    ILLEGAL_FUNCTION = 0x01
    ILLEGAL_ADDRESS = 0x02
    ILLEGAL_VALUE = 0x03
    DEVICE_FAILURE = 0x04
    GATEWAY_NO_RESPONSE = 0x0B


MAX_READ = 125  # FC 03 / 04 / 23 read quantity (0x7D)
MAX_WRITE = 123  # FC 16 quantity (0x7B)
MAX_RW_WRITE = 121  # FC 23 write quantity (0x79)
MAX_PDU = 253
WRITE_FCS = (6, 16)  # executed on an RTU broadcast (unit 0), without a reply
MEI_DEVICE_ID = 0x0E
CONFORMITY = 0x82  # regular identification, stream and individual access
ID_CATEGORY_END = {1: 0x02, 2: 0x7F, 3: 0xFF}  # read device id code -> last object id of the stream


def exception(fc: int, code: int) -> bytes:
    return bytes(((fc | 0x80) & 0xFF, int(code)))


class RequestCounts:
    """Requests answered, by function code and exception code (`handle` counts every one, TCP and RTU
    alike): ``by_function`` is ``{"3": {"ok": n, "02": n}}``, kept up to date in place, so the output's
    health counters hold it once and ``gatewayd_modbus_requests_total{function, exception}`` reads it.
    Exception codes in two hex digits as the spec writes them ("0B"); ``ok`` = a normal response (or
    an RTU broadcast executed)."""

    def __init__(self) -> None:
        self.by_function: dict[str, dict[str, int]] = {}

    def count(self, fc: int, reply: bytes) -> None:
        code = f"{reply[1]:02X}" if len(reply) >= 2 and reply[0] & 0x80 else "ok"
        by_code = self.by_function.setdefault(str(fc), {})
        by_code[code] = by_code.get(code, 0) + 1


def identity_objects(config: Any, version: str) -> dict[int, bytes]:
    """FC 43 objects 0-6 (basic 0-2, regular 3-6)."""
    chip = config.sensor.chip if config is not None else "unknown"
    gw_id = config.gateway.id if config is not None else ""
    texts = ("gatewayd", f"gatewayd-{chip}", version, "https://github.com/gatewayd", "gatewayd tilt gateway",
             chip.upper(), gw_id)
    return {i: t.encode("ascii", "replace")[:240] for i, t in enumerate(texts)}


def device_identification(pdu: bytes, objects: dict[int, bytes]) -> bytes:
    """FC 43 / MEI 14. A stream whose first object id is not one of its category restarts at 0 (spec
    6.21); individual access (code 4) to an object this device does not have is exception 02."""
    if len(pdu) < 2 or pdu[1] != MEI_DEVICE_ID:
        return exception(0x2B, Exc.ILLEGAL_FUNCTION)
    if len(pdu) != 4 or pdu[2] not in (1, 2, 3, 4):
        return exception(0x2B, Exc.ILLEGAL_VALUE)
    code, first = pdu[2], pdu[3]
    if code == 4:
        if first not in objects:
            return exception(0x2B, Exc.ILLEGAL_ADDRESS)
        ids = [first]
    else:
        end = ID_CATEGORY_END[code]
        if first not in objects or first > end:
            first = 0
        ids = [i for i in sorted(objects) if first <= i <= end]
    body = b""
    more, next_id, n = 0, 0, 0
    for i in ids:
        item = bytes((i, len(objects[i]))) + objects[i]
        if 7 + len(body) + len(item) > MAX_PDU:
            more, next_id = 0xFF, i
            break
        body += item
        n += 1
    return bytes((0x2B, MEI_DEVICE_ID, code, CONFORMITY, more, next_id, n)) + body


async def handle(pdu: bytes, regs: LiveRegisters, session: Session, objects: dict[int, bytes]) -> bytes:
    """The response PDU to one request PDU (never raises for any input: a bug is exception 04, logged).
    Every request is counted in ``regs.requests`` by function and exception code."""
    try:
        reply = await _handle(pdu, regs, session, objects)
    except Exception:
        log.exception("%s: request %s failed", session.name, pdu[:16].hex())
        reply = exception(pdu[0] if pdu else 0, Exc.DEVICE_FAILURE)
    regs.requests.count(pdu[0] if pdu else 0, reply)
    return reply


async def _handle(pdu: bytes, regs: LiveRegisters, session: Session, objects: dict[int, bytes]) -> bytes:
    if not pdu:
        return exception(0, Exc.ILLEGAL_FUNCTION)
    fc = pdu[0]
    if fc in (3, 4):
        if len(pdu) != 5:
            return exception(fc, Exc.ILLEGAL_VALUE)
        address, count = struct.unpack(">HH", pdu[1:5])
        if not 1 <= count <= MAX_READ:
            return exception(fc, Exc.ILLEGAL_VALUE)
        words = regs.read(fc, address, count, session)
        if isinstance(words, int):
            return exception(fc, words)
        return bytes((fc, 2 * count)) + struct.pack(f">{count}H", *words)
    if fc == 6:
        if len(pdu) != 5:
            return exception(fc, Exc.ILLEGAL_VALUE)
        address, value = struct.unpack(">HH", pdu[1:5])
        code = await regs.write(address, [value], session)
        return pdu if code is None else exception(fc, code)
    if fc == 16:
        if len(pdu) < 6:
            return exception(fc, Exc.ILLEGAL_VALUE)
        address, count, nbytes = struct.unpack(">HHB", pdu[1:6])
        if not 1 <= count <= MAX_WRITE or nbytes != 2 * count or len(pdu) != 6 + nbytes:
            return exception(fc, Exc.ILLEGAL_VALUE)
        code = await regs.write(address, struct.unpack(f">{count}H", pdu[6:]), session)
        return pdu[:5] if code is None else exception(fc, code)
    if fc == 23:
        if len(pdu) < 10:
            return exception(fc, Exc.ILLEGAL_VALUE)
        raddr, rcount, waddr, wcount, nbytes = struct.unpack(">HHHHB", pdu[1:10])
        if (not 1 <= rcount <= MAX_READ or not 1 <= wcount <= MAX_RW_WRITE or nbytes != 2 * wcount
                or len(pdu) != 10 + nbytes):
            return exception(fc, Exc.ILLEGAL_VALUE)
        if raddr + rcount > regs.holding_size:
            return exception(fc, Exc.ILLEGAL_ADDRESS)
        code = await regs.write(waddr, struct.unpack(f">{wcount}H", pdu[10:]), session)
        if code is not None:
            return exception(fc, code)
        words = regs.read(3, raddr, rcount, session)
        if isinstance(words, int):
            return exception(fc, words)
        return bytes((fc, 2 * rcount)) + struct.pack(f">{rcount}H", *words)
    if fc == 0x2B:
        return device_identification(pdu, objects)
    return exception(fc, Exc.ILLEGAL_FUNCTION)


__all__ = ["MAX_READ", "MAX_RW_WRITE", "MAX_WRITE", "WRITE_FCS", "Exc", "RequestCounts",
           "device_identification", "exception", "handle", "identity_objects"]
