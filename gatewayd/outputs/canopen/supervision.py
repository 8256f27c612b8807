"""What the node watches on the bus besides requests: the heartbeat consumer (CiA 301 1016h) and a
node-ID clash (another node sending on this node's COB-IDs).

- Heartbeat consumer: each 1016h entry names a node and a time. Supervision of a node starts with its
  first heartbeat (CiA 301 7.2.8.3.2.3); when the next one is later than the time, EMCY 8130h (heartbeat
  error, info = the node-ID) is raised once, logged once, and reported in the output's health; it clears
  (EMCY 0000h) when the node's heartbeat is back.
- Node-ID clash: a frame on 700h + our node-ID (a foreign boot-up or heartbeat), 580h + node-ID (a foreign
  SDO response), 80h + node-ID (EMCY) or a valid TPDO COB-ID can only come from another node (our own
  frames are not received back). The first one raises EMCY 8150h (CAN-ID collision, info = the CAN-ID)
  and logs one ERROR; it stays in the health text while such frames keep coming and clears
  CLASH_HOLD_S after the last one.

Called under the device's lock (frames from the Notifier thread, `tick` from the timer thread).
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from gatewayd.outputs.canopen.emcy import EMCY_COLLISION, EMCY_HEARTBEAT

if TYPE_CHECKING:
    from gatewayd.outputs.canopen.device import CanOpenDevice

log = logging.getLogger("gatewayd.canopen")

CLASH_HOLD_S = 10.0  # s after the last foreign frame on our COB-IDs before the clash is cleared


class Supervision:
    def __init__(self, device: CanOpenDevice) -> None:
        self.device = device
        self.last_seen: dict[int, float] = {}  # node-ID -> monotonic time of its last heartbeat
        self.timed_out: set[int] = set()
        self.clash_frames = 0
        self.clash_id: int | None = None
        self.clash_until = -math.inf

    # --- heartbeat consumer -------------------------------------------------------------------------

    def watched(self) -> dict[int, float]:
        """node-ID -> timeout s of the 1016h entries that are on."""
        out = {}
        for c in self.device.comm.consumers:
            node, ms = c >> 16 & 0xFF, c & 0xFFFF
            if node and ms:
                out[node] = ms / 1000
        return out

    def consumers_changed(self) -> None:
        """A 1016h write: forget nodes no longer watched (their error clears), restart the others."""
        watched = self.watched()
        for node in list(self.timed_out):
            if node not in watched:
                self.timed_out.discard(node)
        self.last_seen = {n: t for n, t in self.last_seen.items() if n in watched}
        self._clear_heartbeat_error()
        self.device.wake()

    def on_heartbeat(self, node: int, now: float) -> None:
        if node == self.device.node_id:
            self.on_foreign_frame(0x700 + node, now)
            return
        if node not in self.watched():
            return
        self.last_seen[node] = now
        if node in self.timed_out:
            self.timed_out.discard(node)
            log.info("CANopen node %d: heartbeat of node %d is back", self.device.node_id, node)
            self._clear_heartbeat_error()
        self.device.wake()

    def _clear_heartbeat_error(self) -> None:
        emcy = self.device.emcy
        if not self.timed_out and EMCY_HEARTBEAT in emcy.active:
            emcy.clear_error(EMCY_HEARTBEAT)

    # --- clash --------------------------------------------------------------------------------------

    def on_foreign_frame(self, can_id: int, now: float) -> None:
        self.clash_frames += 1
        self.clash_until = now + CLASH_HOLD_S
        if self.clash_id is None:
            self.clash_id = can_id
            log.error("CANopen node %d: node-ID clash: another node sends on COB-ID %03Xh (our %s); "
                      "EMCY 8150h raised, further frames counted, not logged", self.device.node_id, can_id,
                      _what(can_id, self.device.node_id))
            self.device.emcy.raise_error(EMCY_COLLISION, can_id)
        self.device.wake()

    # --- timer thread -------------------------------------------------------------------------------

    def tick(self, now: float) -> float:
        """Check the deadlines; returns the next one."""
        nxt = math.inf
        for node, timeout in self.watched().items():
            seen = self.last_seen.get(node)
            if seen is None or node in self.timed_out:
                continue  # not started (no heartbeat yet) or already reported
            if now - seen > timeout:
                self.timed_out.add(node)
                log.warning("CANopen node %d: heartbeat of node %d missing for %.0f ms (1016h: %.0f ms); "
                            "EMCY 8130h", self.device.node_id, node, (now - seen) * 1000, timeout * 1000)
                if EMCY_HEARTBEAT not in self.device.emcy.active:
                    self.device.emcy.raise_error(EMCY_HEARTBEAT, node)
            else:
                nxt = min(nxt, seen + timeout + 0.001)
        if self.clash_id is not None:
            if now >= self.clash_until:
                log.info("CANopen node %d: no foreign frame on our COB-IDs for %g s (%d seen); clash cleared",
                         self.device.node_id, CLASH_HOLD_S, self.clash_frames)
                self.clash_id = None
                if EMCY_COLLISION in self.device.emcy.active:
                    self.device.emcy.clear_error(EMCY_COLLISION)
            else:
                nxt = min(nxt, self.clash_until)
        return nxt

    def problem(self) -> str | None:
        if self.clash_id is not None:
            return (f"node-ID clash: another node sends on COB-ID {self.clash_id:03X}h "
                    f"({self.clash_frames} foreign frame(s))")
        if self.timed_out:
            return "heartbeat missing from node(s) " + ", ".join(str(n) for n in sorted(self.timed_out))
        return None


def _what(can_id: int, node_id: int) -> str:
    return {0x700: "heartbeat/boot-up", 0x580: "SDO response", 0x80: "EMCY"}.get(can_id - node_id, "TPDO")
