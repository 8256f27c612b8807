"""Small helpers several test files share (loopback ports, one emulated chip across re-opens)."""

from __future__ import annotations

import socket
from typing import Any


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (tests bind loopback only)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class KeepBus:
    """An ``open_bus`` for the daemon that keeps one emulated chip across re-opens, like the chip on the
    board: a test can cut and restore its 'cable' or inject faults through ``bus.faults(address)``."""

    def __init__(self) -> None:
        self.bus: Any = None

    def __call__(self, settings: Any, clock: Any) -> Any:
        from gatewayd.emulator import make_emulated_bus

        if self.bus is None:
            self.bus = make_emulated_bus(settings, clock)
        return self.bus
