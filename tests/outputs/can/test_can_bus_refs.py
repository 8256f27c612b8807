"""The shared bus's reference count: a bus someone holds is never closed by another user's release.

The race (test_clean_start failed on the loaded box with "CANopen node 10: CAN send errors in
OPERATIONAL" on a python-can virtual bus, where nothing can fail a send but a closed bus): the last
`release` dropped the count to 0 and only afterwards, outside the lock `acquire` takes, marked the
bus closed and shut it down. An `acquire` in between (the next daemon's CANopen output starting as
the parked node's LIVE_PARK_S ran out) got the doomed bus: it was shut down under its new holder,
and every send of that node failed ("CAN bus closed"). Now "nobody holds it" and "closed" are one
step under the registry lock.

Real python-can virtual buses. The only help: the releasing thread is held for 50 ms at the point
where the loaded box preempted it (between dropping the count and closing), so the interleaving
happens every run instead of once in a few hundred daemon starts.
"""

from __future__ import annotations

import threading
import time
import uuid
from typing import Any

import can
import pytest

from gatewayd.outputs import can_bus

PREEMPTED_S = 0.05  # the releasing thread's pause between dropping the count and the close decision


def test_acquire_during_the_last_release_gets_a_bus_that_stays_open(monkeypatch: pytest.MonkeyPatch) -> None:
    channel = f"refs-{uuid.uuid4().hex[:8]}"
    close = can_bus._close_if_unused
    entered = threading.Event()

    def preempted(shared: Any) -> None:
        entered.set()
        time.sleep(PREEMPTED_S)
        close(shared)

    monkeypatch.setattr(can_bus, "_close_if_unused", preempted)
    first = can_bus.acquire("virtual", channel, 250_000)
    releasing = threading.Thread(target=can_bus.release, args=(first, 0))
    releasing.start()
    assert entered.wait(5.0)  # the count is 0, the close not decided yet
    second = can_bus.acquire("virtual", channel, 250_000)
    releasing.join(5.0)
    assert second is first and second.refs == 1
    # held: open, and a frame goes out (a listener on the channel sees it)
    watcher = can.Bus(interface="virtual", channel=channel)
    try:
        stats = can_bus.SendStats()
        msg = can.Message(arbitration_id=0x70A, data=b"\x05", is_extended_id=False)
        assert not second.closed and second.raw is not None
        assert second.send(msg, stats), stats.last_error
        got = watcher.recv(2.0)
        assert got is not None and got.arbitration_id == 0x70A
    finally:
        watcher.shutdown()
        can_bus.release(second, linger_s=0)
    # and the last release of the holder closes it
    assert second.closed and can_bus.wait_closed("virtual", channel, 2.0)
