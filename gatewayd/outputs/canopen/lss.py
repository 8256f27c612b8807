"""LSS slave (CiA 305): the master finds the node by its identity and sets its node-ID and bit rate.

Requests on 7E5h, responses on 7E4h, always 8 bytes (shorter frames are ignored). Services:

- switch state global (04h) and selective (40h-43h, answered 44h after a full match of 1018h.1-4);
- configure node-ID (11h; 1-127, or FFh = unconfigured; error 1 otherwise), configure bit timing (13h;
  table 0 of CiA 305: 0 = 1000, 1 = 800, 2 = 500, 3 = 250, 4 = 125, 5 = 100, 6 = 50, 7 = 20, 8 = 10
  kbit/s; error 1 for another table or a rate the interface list does not have), activate bit timing
  (15h: logged; the interface's bit rate is the host's, so a stored rate applies at the next start);
- store configuration (17h): node-ID and bit rate into ``[outputs.canopen]`` through the command layer
  and its 1010h save path (state_dir/parameters.toml); error 2 when the command layer refuses;
- inquire identity (5Ah-5Dh, the values of 1018h) and node-ID (5Eh);
- identify remote slave (46h-4Bh, answered 4Fh inside the ranges);
- fastscan (51h, answered 4Fh), in the LSS waiting state; the node always has a node-ID, yet it takes
  part in fastscan (a deviation from CiA 305, where only unconfigured nodes do) so a master can find
  the identity of a node it does not know; identify non-configured (4Ch) is never answered.

A configured node-ID becomes active at the next NMT reset communication or reset node (CiA 305), and
survives a restart once stored. Inquire and configure services are answered in the configuration state
only.
"""

from __future__ import annotations

import logging
import struct
from typing import TYPE_CHECKING, Any

from gatewayd.commands import CommandError, Gateway

if TYPE_CHECKING:
    from gatewayd.outputs.canopen.device import CanOpenDevice

log = logging.getLogger("gatewayd.canopen")

LSS_MASTER_ID, LSS_SLAVE_ID = 0x7E5, 0x7E4
WAITING, CONFIGURATION = 0, 1
BIT_TIMING = {0: 1_000_000, 1: 800_000, 2: 500_000, 3: 250_000, 4: 125_000, 5: 100_000, 6: 50_000,
              7: 20_000, 8: 10_000}  # CiA 305 table 0 (index 5 as python-canopen's LssMaster documents)
UNCONFIGURED = 0xFF


class LssSlave:
    def __init__(self, device: CanOpenDevice) -> None:
        self.device = device
        self.state = WAITING
        self.pending_node: int | None = None  # configured, active at the next reset communication
        self.pending_bitrate: int | None = None
        self._selective = 0  # how many parts of the LSS address matched in sequence
        self._remote: list[int] = []  # identify remote slave: the ranges received so far
        self._fs_pos = 0  # fastscan: which part (lss_sub) is being scanned

    def on_request(self, data: bytes) -> None:
        if len(data) != 8:
            return
        cs = data[0]
        ident = self.device.sdo.identity()
        number = struct.unpack_from("<I", data, 1)[0]
        if cs == 0x04:
            self._switch(data[1])
        elif 0x40 <= cs <= 0x43:
            part = cs - 0x40
            self._selective = part + 1 if self._selective == part and number == ident[part] else 0
            if self._selective == 4:
                self._selective = 0
                self.state = CONFIGURATION
                self._reply(0x44)
        elif 0x46 <= cs <= 0x4B:
            if cs == 0x46:
                self._remote = []
            self._remote.append(number)
            if cs == 0x4B and len(self._remote) == 6:
                v, p, rlo, rhi, slo, shi = self._remote
                if v == ident[0] and p == ident[1] and rlo <= ident[2] <= rhi and slo <= ident[3] <= shi:
                    self._reply(0x4F)
        elif cs == 0x51:
            self._fastscan(data, ident)
        elif self.state != CONFIGURATION:
            return  # configure and inquire services only in the configuration state
        elif cs == 0x11:
            node = data[1]
            ok = 1 <= node <= 127 or node == UNCONFIGURED
            if ok:
                self.pending_node = node
                log.info("CANopen node %d: LSS configured node-ID %d (active after reset communication)",
                         self.device.node_id, node)
            self._reply(0x11, 0 if ok else 1)
        elif cs == 0x13:
            rate = BIT_TIMING.get(data[2]) if data[1] == 0 else None
            ok = rate is not None and rate in _bitrates()
            if ok:
                self.pending_bitrate = rate
            self._reply(0x13, 0 if ok else 1)
        elif cs == 0x15:
            log.warning("CANopen node %d: LSS activate bit timing: the bit rate of %s is set by the host "
                        "(e.g. `ip link`); a stored rate applies at the next start", self.device.node_id,
                        self.device.shared.describe())
        elif cs == 0x17:
            self._reply(0x17, self._store())
        elif 0x5A <= cs <= 0x5D:
            self._reply(cs, number=ident[cs - 0x5A])
        elif cs == 0x5E:
            self._reply(0x5E, self.device.node_id)

    def _switch(self, mode: int) -> None:
        if mode not in (WAITING, CONFIGURATION):
            return
        self.state = mode
        self._selective = 0
        self._fs_pos = 0

    def _fastscan(self, data: bytes, ident: tuple[int, int, int, int]) -> None:
        if self.state != WAITING:
            return
        id_number, bit_check, lss_sub, lss_next = struct.unpack_from("<IBBB", data, 1)
        if bit_check == 0x80:  # reset: every node in the waiting state confirms
            self._fs_pos = 0
            self._reply(0x4F)
            return
        if bit_check > 31 or lss_sub > 3 or lss_next > 3 or lss_sub != self._fs_pos:
            return
        mask = (0xFFFFFFFF << bit_check) & 0xFFFFFFFF
        if (id_number ^ ident[lss_sub]) & mask:
            return
        self._reply(0x4F)
        if bit_check == 0:  # this part is complete: go on to the next, or configuration after the last
            if lss_next < lss_sub:
                self.state = CONFIGURATION
                self._fs_pos = 0
            else:
                self._fs_pos = lss_next

    def _store(self) -> int:
        dev = self.device
        changes: dict[str, Any] = {}
        node = self.pending_node if self.pending_node is not None else dev.node_id
        if node == UNCONFIGURED:
            return 1  # not supported: the node needs a node-ID (1-127) to start
        changes["outputs.canopen.node_id"] = node
        if self.pending_bitrate is not None:
            changes["outputs.canopen.bitrate"] = self.pending_bitrate

        async def store(g: Gateway) -> None:
            await g.set_config(changes, source="CANopen LSS store")
            await g.save_parameters(source="CANopen LSS store")

        try:
            dev.sdo.call(store)
        except (CommandError, TimeoutError) as exc:
            log.warning("CANopen node %d: LSS store configuration failed: %s", dev.node_id, exc)
            return 2
        log.info("CANopen node %d: LSS stored node-ID %d%s", dev.node_id, node,
                 f", {self.pending_bitrate} bit/s" if self.pending_bitrate else "")
        return 0

    def activate_node_id(self) -> int | None:
        """At reset communication: the configured node-ID to switch to, if any (then forgotten)."""
        node, self.pending_node = self.pending_node, None
        if node is None or node == UNCONFIGURED or node == self.device.node_id:
            return None
        return node

    def _reply(self, cs: int, value: int = 0, number: int | None = None) -> None:
        data = bytearray(8)
        data[0] = cs
        if number is not None:
            struct.pack_into("<I", data, 1, number & 0xFFFFFFFF)
        else:
            data[1] = value
        self.device.send_frame(LSS_SLAVE_ID, bytes(data))


def _bitrates() -> tuple[int, ...]:
    from gatewayd.outputs.can_settings import BITRATES

    return BITRATES
