"""The node's NMT states and communication parameters (what reset communication restores), and the
parking place that keeps a node's state across an output rebuild."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

from gatewayd.outputs.canopen.pdo import Tpdo, default_cob, tpdo_from_settings
from gatewayd.outputs.canopen.settings import CanOpenSettings, parse_consumer

PARK_S = 2.0  # s a stopped node's state waits for its replacement (an output rebuild)
LIVE_PARK_S = 1.0  # s a stopped node keeps answering (SDO, NMT, heartbeat) until its replacement adopts it


class NmtState(enum.IntEnum):
    BOOTUP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


@dataclass(slots=True)
class Comm:
    """The communication parameters of the running node (what reset communication restores)."""

    heartbeat_ms: int
    sync_cob_id: int
    emcy_inhibit_100us: int
    error_behaviour: int
    tpdos: list[Tpdo]
    consumers: list[int]  # 1016h.1-4: node-ID << 16 | ms
    emcy_valid: bool = True  # 1014h bit 31 clear

    @classmethod
    def from_settings(cls, s: CanOpenSettings, node_id: int | None = None) -> Comm:
        node = s.node_id if node_id is None else node_id
        consumers = [n << 16 | ms for n, ms in (parse_consumer(t) for t in s.heartbeat_consumers)]
        consumers += [0] * (4 - len(consumers))
        return cls(s.heartbeat_ms, s.sync_cob_id, s.emcy_inhibit_100us, s.error_behaviour,
                   [tpdo_from_settings(i, t, node) for i, t in enumerate(s.tpdos())], consumers[:4])

    def as_config(self, node_id: int) -> dict[str, Any]:
        """The ``outputs.canopen.*`` keys that store these parameters (1010h "save")."""
        out: dict[str, Any] = {
            "outputs.canopen.heartbeat_ms": self.heartbeat_ms,
            "outputs.canopen.sync_cob_id": self.sync_cob_id & 0x7FF,
            "outputs.canopen.emcy_inhibit_100us": self.emcy_inhibit_100us,
            "outputs.canopen.error_behaviour": self.error_behaviour,
            "outputs.canopen.heartbeat_consumers": [f"{c >> 16 & 0xFF}:{c & 0xFFFF}" for c in self.consumers
                                                    if c >> 16 & 0xFF and c & 0xFFFF],
        }
        for t in self.tpdos:
            p = f"outputs.canopen.tpdo{t.n + 1}."
            out[p + "enabled"] = t.valid
            out[p + "cob_id"] = 0 if t.can_id == default_cob(t.n, node_id) else t.can_id
            out[p + "transmission_type"] = t.trans_type
            out[p + "inhibit_time_100us"] = t.inhibit_100us
            out[p + "event_timer_ms"] = t.event_timer_ms
            out[p + "mapping"] = [f"{i:04X}" if s == 0 else f"{i:04X}.{s:X}" for i, s, _ in t.entries()]
        return out


@dataclass(slots=True)
class Parked:
    """What a stopped node leaves for its replacement: the device keeps its NMT state across a rebuild."""

    when: float
    state: NmtState
    emcy: Any  # the EmcyProducer: history, active errors, queue and the 1015h inhibit clock
    settings_comm: dict[str, Any]
    comm: Comm


PARKED: dict[tuple[str, str, int], Parked] = {}  # (interface, channel, node-ID) -> the stopped node's state
