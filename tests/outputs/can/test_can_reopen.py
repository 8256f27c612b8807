"""The shared bus's reopen paths that a pty cannot produce: a controller in bus-off (every send fails,
nothing arrives) and a socketcan link set down (receive raises ENETDOWN, reopening fails until the
link is up). The transport is a python-can bus wrapped to fail on command (the only stand-in: the
failure itself); the J1939 and CANopen nodes on it are real, and a second python-can bus on the same
virtual channel watches the wire.

Bounds: the loss within SEND_FAIL_REOPEN_S + 3 s; the recovery within BACKOFF_MAX_S + 3 s.
"""

from __future__ import annotations

import errno
import logging
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest

from gatewayd.outputs import can_bus
from gatewayd.outputs.canopen.device import CanOpenDevice
from gatewayd.outputs.canopen.settings import CanOpenSettings
from gatewayd.outputs.j1939.node import J1939Node
from gatewayd.outputs.j1939.settings import J1939Settings


class Faulty(can.BusABC):
    """A virtual bus that fails like hardware: `bus_off` (sends raise ENOBUFS), `link_down` (receive
    raises ENETDOWN, sends raise, and opening fails while it lasts; see `opener`)."""

    def __init__(self, channel: str, flags: dict[str, bool]) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.flags = flags
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.flags["bus_off"]:
            raise can.CanOperationError("Transmit failed: controller is bus-off", errno.ENOBUFS)
        if self.flags["link_down"]:
            raise can.CanOperationError("Transmit failed: network is down", errno.ENETDOWN)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.flags["link_down"]:
            time.sleep(0.01)
            raise can.CanOperationError("Error receiving: network is down", errno.ENETDOWN)
        if self.flags["bus_off"]:
            time.sleep(timeout or 0)
            return None, False  # a bus-off controller receives nothing either
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


@pytest.fixture
def wire() -> Iterator[tuple[str, can.BusABC, list[can.Message], dict[str, Any]]]:
    ch = uuid.uuid4().hex
    watch = can.Bus(interface="virtual", channel=ch)
    seen: list[can.Message] = []
    notifier = can.Notifier(watch, [seen.append])
    state: dict[str, Any] = {"flags": {"bus_off": False, "link_down": False}, "opened": 0}
    yield ch, watch, seen, state
    notifier.stop()
    watch.shutdown()


def opener(state: dict[str, Any]) -> Callable[..., Any]:
    def open_bus(interface: str, channel: str, bitrate: int, delay: float) -> Any:
        if state["flags"]["link_down"]:
            raise OSError(f"cannot open CAN interface {interface!r} channel {channel!r}: network is down")
        state["opened"] += 1
        return Faulty(channel, state["flags"])
    return open_bus


def wait(cond: Callable[[], Any], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"no {what} within {timeout} s"
        time.sleep(0.02)


def lines(caplog: pytest.LogCaptureFixture, text: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "gatewayd.can" and text in r.getMessage()]


@pytest.mark.parametrize("fault", ["bus_off", "link_down"])
def test_bus_off_and_link_down_reopen_and_both_nodes_resume(wire: Any, fault: str,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    ch, _, seen, state = wire
    caplog.set_level(logging.INFO, logger="gatewayd.can")
    shared = can_bus.acquire("socketcan", ch, 250_000, opener=opener(state))  # a name, a virtual wire
    j = J1939Node(J1939Settings(interface="socketcan", channel=ch), shared, "gw1")
    co = CanOpenDevice(CanOpenSettings(interface="socketcan", channel=ch, node_id=10, heartbeat_ms=50,
                                       start_operational=True), shared, None)
    try:
        wait(lambda: any(m.arbitration_id == 0x70A for m in seen), 2.0, "heartbeat")
        state["flags"][fault] = True
        wait(lambda: shared.problem() is not None, can_bus.SEND_FAIL_REOPEN_S + 3.0, "loss noticed")
        assert "reopening" in shared.problem()  # type: ignore[operator]
        time.sleep(2.0)  # failed attempts (link down: open refused; bus-off: still failing)
        assert len(lines(caplog, " lost (")) == 1
        state["flags"][fault] = False
        mark = len(seen)
        wait(lambda: shared.problem() is None, can_bus.BACKOFF_MAX_S + 3.0, "recovery")
        assert state["opened"] >= 2 and shared.generation >= 1
        wait(lambda: any(m.arbitration_id == 0x18EEFF80 for m in seen[mark:]), 2.0, "J1939 re-announce")
        wait(lambda: any(m.arbitration_id == 0x8A and m.data[:2] == b"\x40\x81" for m in seen[mark:]), 2.0,
             "EMCY 8140h")  # CANopen: recovered from bus-off
        wait(lambda: any(m.arbitration_id == 0x70A for m in seen[mark:]), 2.0, "heartbeats again")
        assert len(lines(caplog, " lost (")) == 1 and len(lines(caplog, "works again after")) == 1
    finally:
        co.close(park=False)
        j.close()
        can_bus.release(shared, linger_s=0)
