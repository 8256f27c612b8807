"""J1939-21 transport protocol for parameter groups over 8 bytes: BAM out (TP.CM control 32 to
global, then TP.DT packets 50 ms apart), BAM and RTS/CTS in (what a service tool uses to send the
9-byte commanded address).

Why BAM for our own long messages (DM1 with several DTCs, software and component identification)
even when a request was destination-specific: J1939-21 allows a broadcast answer, every receiver on
the bus gets it, and a node needs no per-peer session state (documented in docs/j1939.md).
Incoming sessions time out after T1/T2 (750/1250 ms) without a packet.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

TP_BAM = 32
TP_RTS = 16
TP_CTS = 17
TP_EOM_ACK = 19
TP_ABORT = 255
BAM_GAP_S = 0.05  # J1939-21: 50-200 ms between BAM data packets; we use the minimum
RX_TIMEOUT_S = 1.25  # T2/T1: a session with no packet for this long is dropped
MAX_SIZE = 1785  # 255 packets * 7 bytes


def packets(data: bytes) -> list[bytes]:
    """TP.DT payloads: sequence number 1.., 7 data bytes each, the last padded with 0xFF."""
    out = []
    for n, i in enumerate(range(0, len(data), 7), start=1):
        chunk = data[i:i + 7]
        out.append(bytes((n,)) + chunk + b"\xff" * (7 - len(chunk)))
    return out


def pgn_bytes(pgn: int) -> bytes:
    return pgn.to_bytes(3, "little")


def bam_announce(pgn: int, data: bytes) -> bytes:
    """TP.CM BAM: control 32, total size, packet count, 0xFF, the PGN carried."""
    n = (len(data) + 6) // 7
    return bytes((TP_BAM, len(data) & 0xFF, len(data) >> 8, n, 0xFF)) + pgn_bytes(pgn)


@dataclass(slots=True)
class BamOut:
    """One outgoing BAM: the announce is sent at once, then one packet per `BAM_GAP_S`."""

    pgn: int
    data: bytes
    announced: bool = False
    sent: int = 0
    next_at: float = 0.0
    packets: list[bytes] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.packets = packets(self.data)

    @property
    def done(self) -> bool:
        return self.announced and self.sent >= len(self.packets)


@dataclass(slots=True)
class _RxSession:
    pgn: int
    size: int
    count: int
    dest: int
    last: float
    parts: dict[int, bytes] = field(default_factory=dict)


class Reassembler:
    """Incoming BAM and RTS/CTS sessions, one per (source, destination) pair.

    ``reply(dest, data)`` sends a TP.CM to a peer (CTS, end-of-message ack); ``deliver(pgn, data, sa,
    dest)`` gets each complete message."""

    def __init__(self, reply: Callable[[int, bytes], None],
                 deliver: Callable[[int, bytes, int, int], None]) -> None:
        self.reply = reply
        self.deliver = deliver
        self._sessions: dict[tuple[int, int], _RxSession] = {}

    def on_cm(self, sa: int, dest: int, data: bytes, our_address: int) -> None:
        if len(data) < 8:
            return
        now = time.monotonic()
        self._expire(now)
        control, size, count = data[0], data[1] | data[2] << 8, data[3]
        pgn = int.from_bytes(data[5:8], "little")
        if control == TP_BAM and dest == 255:
            if 9 <= size <= MAX_SIZE and count == (size + 6) // 7:
                self._sessions[(sa, 255)] = _RxSession(pgn, size, count, 255, now)
        elif control == TP_RTS and dest == our_address:
            if not (9 <= size <= MAX_SIZE and count == (size + 6) // 7):
                self.reply(sa, bytes((TP_ABORT, 3, 0xFF, 0xFF, 0xFF)) + pgn_bytes(pgn))  # 3: resources
                return
            self._sessions[(sa, dest)] = _RxSession(pgn, size, count, dest, now)
            # clear to send every packet at once, starting with packet 1
            self.reply(sa, bytes((TP_CTS, count, 1, 0xFF, 0xFF)) + pgn_bytes(pgn))
        elif control == TP_ABORT:
            self._sessions.pop((sa, dest), None)

    def on_dt(self, sa: int, dest: int, data: bytes) -> None:
        s = self._sessions.get((sa, dest))
        if s is None or len(data) < 2 or not 1 <= data[0] <= s.count:
            return
        s.parts[data[0]] = bytes(data[1:8])
        s.last = time.monotonic()
        if len(s.parts) < s.count:
            return
        del self._sessions[(sa, dest)]
        payload = b"".join(s.parts[i] for i in range(1, s.count + 1))[:s.size]
        if dest != 255:
            self.reply(sa, bytes((TP_EOM_ACK, s.size & 0xFF, s.size >> 8, s.count, 0xFF))
                       + pgn_bytes(s.pgn))
        self.deliver(s.pgn, payload, sa, dest)

    def _expire(self, now: float) -> None:
        for key in [k for k, s in self._sessions.items() if now - s.last > RX_TIMEOUT_S]:
            del self._sessions[key]
