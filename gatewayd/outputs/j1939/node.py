"""The J1939 node: address claim (J1939-81) and periodic SSI2/SSI on a shared CAN bus, and the
`Output` the daemon runs (see the package docstring for the message semantics)."""

from __future__ import annotations

import logging
import math
import threading
import time

from gatewayd.estimators.result import TiltResult
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.outputs.j1939.messages import (
    ADDRESS_GLOBAL,
    ADDRESS_NULL,
    PGN_ADDRESS_CLAIMED,
    PGN_SSI,
    PGN_SSI2,
    encode_ssi,
    encode_ssi2,
    frame_id,
    make_name,
)
from gatewayd.outputs.j1939.settings import J1939Settings

log = logging.getLogger("gatewayd.j1939")

CLAIM_WAIT_S = 0.25  # J1939-81: wait after the claim before other traffic (addresses 128-247)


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


