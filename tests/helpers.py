"""Small helpers several test files share (loopback ports, one emulated chip across re-opens)."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

TESTS_DIR = Path(__file__).resolve().parent  # scripts run by path in their own process live here
REPO_ROOT = TESTS_DIR.parent  # docs/, config/, benchmarks/ of the checkout under test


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


async def stop_daemon(d: Any, task: asyncio.Task[int]) -> None:
    """Stop an in-process Daemon started with ``asyncio.create_task(d.run(...))``; it must exit 0."""
    d.request_stop()
    assert await asyncio.wait_for(task, 5.0) == 0


async def wait_for(cond: Callable[[], Any], timeout: float, what: str, step: float = 0.005) -> None:
    """Poll ``cond`` until true; AssertionError naming ``what`` after ``timeout`` seconds."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(step)
