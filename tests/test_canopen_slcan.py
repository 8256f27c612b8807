"""Acceptance across processes: the daemon's CANopen node on `slcan` over a socat pty pair, a canopen
master (RemoteNode) in a separate process on the other end (tests/canopen_master.py)."""

from __future__ import annotations

import asyncio
import itertools
import os
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.canopen_master import RemoteMaster
from tests.test_canopen_device import (
    EDS,
    NODE,
    PSI,
    THETA,
    KeepBus,
    config_text,
    i16,
    start_daemon,
    stop_daemon,
)

pytestmark = pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (apt socat)")


@pytest.fixture
def ptys(tmp_path: Path) -> Any:
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 5
    while not (a.exists() and b.exists()):
        assert time.monotonic() < deadline and proc.poll() is None, "socat did not create the ptys"
        time.sleep(0.01)
    yield a, b
    proc.send_signal(signal.SIGTERM)
    proc.wait(5)


@pytest.fixture
def remote(ptys: tuple[Path, Path]) -> Any:
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("canopen_master.py")), "slcan",
                             str(ptys[1]), str(NODE), EDS], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    m = RemoteMaster(proc)
    yield m
    try:
        m.close()
    finally:
        proc.stdin.close()
        proc.wait(5)


def ids(m: RemoteMaster, since: int, can_id: int) -> list[tuple[float, str]]:
    return [(t, d) for t, i, d in m.frames(since=since)["frames"] if i == can_id]


async def call(m: RemoteMaster, op: str, **kw: Any) -> Any:
    return await asyncio.to_thread(getattr(m, op), **kw)


async def test_master_in_another_process_over_slcan(tmp_path: Path, ptys: tuple[Path, Path],
                                                   remote: RemoteMaster) -> None:
    text = config_text(tmp_path, str(ptys[0]), "[outputs.canopen.tpdo1]\nevent_timer_ms = 50")
    text = text.replace('channel = "', 'interface = "slcan"\nchannel = "', 1)
    keep = KeepBus()
    d, task = await start_daemon(text, open_bus=keep)
    try:
        # SDO: the emulated pose within one resolution step (0.01 deg; the 64-sample mean of the
        # "ideal" chip's noise is 0.001 deg RMS, see test_canopen_device)
        long16 = i16((await call(remote, "read", index=0x6010, sub=0))["value"])
        lat16 = i16((await call(remote, "read", index=0x6020, sub=0))["value"])
        assert abs(long16 - THETA * 100) <= 1 and abs(lat16 - PSI * 100) <= 1, (long16, lat16)

        mark = remote.mark()["mark"]
        await asyncio.sleep(0.35)
        assert ids(remote, mark, 0x180 + NODE) == []  # PRE-OPERATIONAL: no TPDO
        assert {d for _, d in ids(remote, mark, 0x700 + NODE)} == {"7f"}  # heartbeats

        remote.nmt(cmd=0x01)
        mark = remote.mark()["mark"]
        await asyncio.sleep(1.0)
        got = ids(remote, mark, 0x180 + NODE)
        assert 18 <= len(got) <= 21, len(got)  # 50 ms event timer for 1 s
        gaps = [b[0] - a[0] for a, b in itertools.pairwise(got)]
        assert abs(statistics.median(gaps) - 0.050) < 0.005

        remote.nmt(cmd=0x02)
        await asyncio.sleep(0.06)
        mark = remote.mark()["mark"]
        await asyncio.sleep(0.3)
        assert ids(remote, mark, 0x180 + NODE) == []  # STOPPED

        remote.nmt(cmd=0x81)  # reset node: a fresh boot-up
        await asyncio.sleep(0.25)
        hb = [d for _, d in ids(remote, mark, 0x700 + NODE)]
        assert "00" in hb and hb[-1] == "7f", hb

        assert (await call(remote, "write", index=0x1800, sub=2, data="01"))["ok"]  # every SYNC
        remote.nmt(cmd=0x01)
        await asyncio.sleep(0.05)
        assert (await call(remote, "write", index=0x1800, sub=5, data="0000"))["ok"]
        mark = remote.mark()["mark"]
        for _ in range(6):
            remote.sync()
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.05)
        assert len(ids(remote, mark, 0x180 + NODE)) == 6

        mark = remote.mark()["mark"]
        keep.bus.faults(d.config.sensor.address).disconnect()
        t0 = time.monotonic()
        while not ids(remote, mark, 0x80 + NODE):
            assert time.monotonic() - t0 < 1.0, "no EMCY within 1 s of the fault"
            await asyncio.sleep(0.01)
        keep.bus.faults(d.config.sensor.address).reconnect()
        while len(ids(remote, mark, 0x80 + NODE)) < 2:
            assert time.monotonic() - t0 < 6.0, "no reset EMCY after recovery"
            await asyncio.sleep(0.01)
        codes = [struct.unpack_from("<HB", bytes.fromhex(d)) for _, d in ids(remote, mark, 0x80 + NODE)]
        assert codes == [(0xFF01, 0x81), (0x0000, 0x00)]

        # preset over SDO: the slope reads the preset
        assert (await call(remote, "write", index=0x6022, sub=0, data=struct.pack("<h", -250).hex()))["ok"]
        await asyncio.sleep(0.1)
        assert abs(i16((await call(remote, "read", index=0x6020, sub=0))["value"]) + 250) <= 1
    finally:
        await stop_daemon(d, task)
