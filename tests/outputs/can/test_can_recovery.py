"""The CAN adapter pulled out and plugged back, from outside the daemon's process (issue 16 item 1).

The daemon runs as its own process (`python -m gatewayd run`) with CANopen and J1939 on one slcan
adapter: one end of a socat pty pair. A canopen master (tests/canopen_master.py, python-can slcan)
in another process is on the other end. Killing socat is the adapter gone (the pty disappears, the
daemon's reads raise SerialException); a new socat at the same path is the adapter back.

Bounds (a loaded 2-core box): the loss is noticed within 10 s (it takes one failed read, ~0.1 s);
the reopen within 15 s of the replug (backoff 0.5 s doubling to 5 s, plus start-up); "resumed" means
at least a few of each frame in 2.5 s, against nominal 25 heartbeats, 50 TPDOs and 250 SSI2.
The CANopen node follows CiA 301 1029h.1 = 0 (send errors in OPERATIONAL: PRE-OPERATIONAL), so
the master starts it again after the recovery, as a master does on a heartbeat state change.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.canopen_master import RemoteMaster
from tests.helpers import TESTS_DIR, free_port
from tests.support.canopen import EDS, NODE
from tests.support.j1939 import CanPair
from tests.support.modbus import DaemonProc, config_text

pytestmark = pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (apt socat)")

HEARTBEAT, TPDO1, EMCY = 0x700 + NODE, 0x180 + NODE, 0x80 + NODE
SSI2 = 0x0CF02980  # priority 3, PGN 61481, source address 128


class Peer:
    """A canopen master on python-can slcan in its own process (records every frame it sees)."""

    def __init__(self, channel: str) -> None:
        self.proc = subprocess.Popen([sys.executable, str(TESTS_DIR / "canopen_master.py"),
                                      "slcan", channel, str(NODE), EDS], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.m = RemoteMaster(self.proc)

    def ids(self, since: int = 0) -> list[tuple[float, int, str]]:
        return [tuple(f) for f in self.m.frames(since=since)["frames"]]  # type: ignore[misc]

    def close(self) -> None:
        try:
            self.m.close()
        except Exception:  # the pty may be gone already: the process ends on stdin EOF anyway
            pass
        finally:
            assert self.proc.stdin is not None
            self.proc.stdin.close()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def count(frames: list[tuple[float, int, str]], can_id: int) -> int:
    return sum(1 for _, i, _ in frames if i == can_id)


def wait_status(d: DaemonProc, want: dict[str, str], timeout: float) -> dict[str, str]:
    end = time.monotonic() + timeout
    outputs: dict[str, str] = {}
    while time.monotonic() < end:
        outputs = d.status()["outputs"]  # type: ignore[assignment]
        if all(outputs.get(k) == v for k, v in want.items()):
            return outputs
        time.sleep(0.1)
    raise AssertionError(f"status outputs {outputs} never became {want}")


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[CanPair]:
    p = CanPair(tmp_path)
    yield p
    p.unplug()


@pytest.fixture
def daemon(tmp_path: Path, pair: CanPair) -> Iterator[DaemonProc]:
    port = free_port()
    bus = f'interface = "slcan"\nchannel = "{pair.gateway}"\n'
    text = config_text(tmp_path, port, extra=f"""
[outputs.canopen]
enabled = true
{bus}node_id = {NODE}
heartbeat_ms = 100
start_operational = true
[outputs.canopen.tpdo1]
event_timer_ms = 50
[outputs.j1939]
enabled = true
{bus}""")
    d = DaemonProc(tmp_path, text, port)
    try:
        yield d
    finally:
        d.stop()


def test_adapter_unplugged_and_back_canopen_and_j1939_resume(pair: CanPair, daemon: DaemonProc) -> None:
    peer = Peer(pair.peer)
    try:
        time.sleep(2.5)
        before = peer.ids()
        assert count(before, HEARTBEAT) >= 5 and count(before, TPDO1) >= 5 and count(before, SSI2) >= 20, \
            {i: count(before, i) for i in (HEARTBEAT, TPDO1, SSI2)}
        wait_status(daemon, {"canopen": "canopen ok", "j1939": "j1939 ok"}, 5.0)
    finally:
        peer.close()

    pair.unplug()  # the adapter is pulled out
    lost = daemon.wait_log("CAN: slcan", timeout=10.0)
    assert "lost" in lost[0] and "reopening" in lost[0], lost
    # both outputs report the outage as their fault while the adapter is away
    wait_status(daemon, {"canopen": "canopen ERROR", "j1939": "j1939 ERROR"}, 10.0)
    time.sleep(3.0)  # several failed reopen attempts: still one line for the loss
    wait_status(daemon, {"canopen": "canopen ERROR", "j1939": "j1939 ERROR"}, 1.0)

    pair.plug()  # the adapter is back at the same path
    peer = Peer(pair.peer)
    try:
        back = daemon.wait_log("works again after", timeout=15.0)
        assert len(back) == 1 and "slcan" in back[0], back
        mark = len(peer.ids())
        time.sleep(1.0)
        # CiA 301 1029h.1 = 0 (the default): CAN errors in OPERATIONAL -> PRE-OPERATIONAL; the node
        # is back on the bus, heartbeats say so, and the master starts it again
        assert {d for _, i, d in peer.ids(mark) if i == HEARTBEAT} == {"7f"}
        peer.m.nmt(cmd=0x01)
        mark = len(peer.ids())
        time.sleep(2.5)
        after = peer.ids(mark)
        assert count(after, HEARTBEAT) >= 5 and count(after, TPDO1) >= 5 and count(after, SSI2) >= 20, \
            {i: count(after, i) for i in (HEARTBEAT, TPDO1, SSI2)}
        assert {d for _, i, d in after if i == HEARTBEAT} <= {"7f", "05"}
        assert [d for _, i, d in after if i == HEARTBEAT][-1] == "05"  # OPERATIONAL again
        # the CANopen node's recovery path: EMCY 8140h "recovered from bus-off" in 1003h
        errors = [peer.m.read(index=0x1003, sub=s).get("value") for s in (1, 2, 3)]
        assert any(v is not None and int.from_bytes(bytes.fromhex(v), "little") & 0xFFFF == 0x8140
                   for v in errors), errors
        wait_status(daemon, {"canopen": "canopen ok", "j1939": "j1939 ok"}, 5.0)
    finally:
        peer.close()
    can_lines = [x for x in daemon.log if "gatewayd.can" in x]
    assert len([x for x in can_lines if " lost (" in x]) == 1, can_lines
    assert len([x for x in can_lines if "works again after" in x]) == 1, can_lines
