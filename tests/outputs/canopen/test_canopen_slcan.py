"""Acceptance across processes: the daemon's CANopen node on `slcan` over a socat pty pair, a canopen
master (RemoteNode) in a separate process on the other end (tests/canopen_master.py)."""

from __future__ import annotations

import asyncio
import itertools
import shutil
import statistics
import struct
import time
from pathlib import Path

import pytest

from tests.canopen_master import RemoteMaster
from tests.helpers import KeepBus, stop_daemon
from tests.support.canopen import NODE, PSI, THETA, config_text, i16, start_daemon
from tests.support.slcan import call, ids

pytestmark = pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (apt socat)")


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
