"""Modbus RTU framing (Modbus over Serial Line V1.02, 2.5.1.1): frames end at a 3.5-character
silence and carry a CRC-16; this module is the codec, `rtu.py` the timing and the port.

The server collects bytes until the line has been silent for t3.5 (`silence_s`), then `split`s what
it collected. Normally that is one request: its CRC is checked over the whole burst, whatever its
function code. A burst may hold more (a slow reader under load reads two back-to-back frames at once,
or noise precedes a frame): then requests are taken by the length their function code defines and
their CRC, and a byte that starts no valid frame is noise, dropped one at a time, so one stray byte
never costs more than itself. A request whose announced length is not complete at the silence is
kept for `FRAGMENT_S` more (a USB adapter may deliver one frame in chunks) and then dropped as noise.
"""

from __future__ import annotations

FRAGMENT_S = 0.02  # an incomplete request waits this long for its rest after the silence
MAX_BUFFER = 300  # bytes kept without a frame end (a Modbus RTU frame is at most 256)


def _table() -> list[int]:
    out = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        out.append(crc)
    return out


_CRC = _table()


def crc16(data: bytes) -> int:
    """The Modbus CRC-16 (poly 0xA001 reflected, init 0xFFFF); sent low byte first."""
    crc = 0xFFFF
    for b in data:
        crc = (crc >> 8) ^ _CRC[(crc ^ b) & 0xFF]
    return crc


def with_crc(frame: bytes) -> bytes:
    return frame + crc16(frame).to_bytes(2, "little")


def crc_ok(frame: bytes) -> bool:
    return len(frame) >= 4 and crc16(frame[:-2]) == int.from_bytes(frame[-2:], "little")


def silence_s(baudrate: int) -> float:
    """t3.5: 3.5 characters of 11 bits; above 19200 bit/s the spec's fixed 1.75 ms."""
    return 0.00175 if baudrate > 19200 else 3.5 * 11 / baudrate


# request ADU length (address .. CRC) by function code; None: computed from a byte count
FIXED_LENGTH = {1: 8, 2: 8, 3: 8, 4: 8, 5: 8, 6: 8, 7: 4, 8: 8, 11: 4, 12: 4, 17: 4, 22: 10, 24: 6, 43: 7}
COUNTED = {15: 6, 16: 6, 20: 2, 21: 2, 23: 10}  # function code -> index of the byte count; + count + 3


def request_length(buf: bytes) -> int | None:
    """The length of the request starting at buf[0]; 0 = not enough bytes to tell; None = not a request
    this codec knows the length of."""
    if len(buf) < 2:
        return 0
    fc = buf[1]
    if fc in FIXED_LENGTH:
        return FIXED_LENGTH[fc]
    at = COUNTED.get(fc)
    if at is None:
        return None
    if len(buf) <= at:
        return 0
    return at + 1 + buf[at] + 2


def split(buf: bytes, final: bool) -> tuple[list[bytes], int, bytes]:
    """Frames (address + PDU, CRC removed), noise bytes dropped, and an incomplete tail kept for more
    data (always empty when ``final``)."""
    frames: list[bytes] = []
    noise = 0
    i = 0
    while i < len(buf):
        rest = buf[i:]
        if crc_ok(rest):  # the whole (rest of the) burst is one frame: any function code
            frames.append(rest[:-2])
            return frames, noise, b""
        n = request_length(rest)
        if n is not None and (n == 0 or n > len(rest)):
            if not final:
                return frames, noise, rest
        elif n is not None and crc_ok(rest[:n]):
            frames.append(rest[:n - 2])
            i += n
            continue
        i += 1
        noise += 1
    return frames, noise, b""


__all__ = ["FRAGMENT_S", "MAX_BUFFER", "crc16", "crc_ok", "request_length", "silence_s", "split", "with_crc"]
