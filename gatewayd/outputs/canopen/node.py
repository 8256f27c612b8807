"""``[outputs.canopen]``: the daemon's handle on one CiA 410 node (`device.CanOpenDevice`) and its shared bus.

The node itself is split by concern: `device` (NMT, timer thread, data store), `pdo`, `emcy`, `sdo`,
`comm` (communication parameters, parking across rebuilds), over the one object dictionary `od`.
"""

from __future__ import annotations

import logging

from gatewayd.outputs import can_bus
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.outputs.canopen.device import CanOpenDevice
from gatewayd.outputs.canopen.settings import CanOpenSettings

log = logging.getLogger("gatewayd.canopen")


class CanOpenOutput(Output):
    """``[outputs.canopen]``: the daemon's handle on one `CanOpenDevice` and its shared bus."""

    name = "canopen"

    def __init__(self, settings: CanOpenSettings) -> None:
        super().__init__()
        self.settings = settings
        self.shared: can_bus.SharedBus | None = None
        self.device: CanOpenDevice | None = None

    async def start(self) -> None:
        s = self.settings
        self.shared = can_bus.acquire(s.interface, s.channel, s.bitrate, s.open_delay_s)
        try:
            self.device = CanOpenDevice(s, self.shared, self.gateway, status=self.last_status)
        except Exception:
            can_bus.release(self.shared, linger_s=0)
            self.shared = None
            raise
        self._health.ok = True
        log.info("CANopen node %d on %s (EDS: docs/gatewayd.eds)", s.node_id, self.shared.describe())

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        if self.device is None:
            return
        self.device.status = snapshot.status
        self.device.update(snapshot.result)
        problem = self.device.problem()
        h = self._health
        h.errors = self.device.stats.errors
        h.ok = problem is None
        if problem:
            h.last_error = problem

    async def stop(self) -> None:
        if self.device is not None:
            self.device.close(park=True)
            self.device = None
        if self.shared is not None:
            can_bus.release(self.shared)
            self.shared = None


__all__ = ["CanOpenDevice", "CanOpenOutput"]  # CanOpenDevice re-exported for benchmarks/can_latency.py
