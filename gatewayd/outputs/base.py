"""The output seam: one small interface every protocol implements (JSON lines, CANopen, J1939, Modbus, zenoh).

An output reads `TiltResult` records and never reaches back into a driver. The daemon gives each
output its own task and a latest-value mailbox, so a slow or failing output never blocks the sensor
loop or the other outputs.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import TYPE_CHECKING

from gatewayd.estimators.result import TiltResult

if TYPE_CHECKING:
    from gatewayd.commands import Gateway


@dataclass(slots=True)
class OutputHealth:
    """What the daemon and the status reports know of an output."""

    ok: bool = True
    published: int = 0
    errors: int = 0
    dropped: int = 0  # results superseded in the mailbox before this output took them
    last_error: str = ""


class Output(abc.ABC):
    """Start, publish, stop, health. ``publish`` may be slow; it is awaited in the output's own task."""

    name: str = "output"

    def __init__(self) -> None:
        self._health = OutputHealth()
        self.gateway: Gateway | None = None

    def bind(self, gateway: Gateway) -> None:
        """Called by the daemon before `start`: the handle for status and validated commands."""
        self.gateway = gateway

    @abc.abstractmethod
    async def start(self) -> None:
        """Open sockets or files. Raising here is reported and retried by the daemon."""

    @abc.abstractmethod
    async def publish(self, result: TiltResult) -> None:
        """Deliver one result (the newest available when the output is ready)."""

    @abc.abstractmethod
    async def stop(self) -> None:
        """Flush and close; must not raise."""

    def health(self) -> OutputHealth:
        return self._health
