"""CiA 301/305/410 conformance findings (issues 16 and 21), each driven from outside the daemon's
process: a python canopen master (and its LSS master) in another process over slcan on a socat pty
pair (tests/canopen_master.py), the daemon's node on the other end."""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from pathlib import Path
from typing import Any

import pytest

from gatewayd.runtime.daemon import Daemon
from tests.canopen_master import RemoteMaster
from tests.helpers import REPO_ROOT, KeepBus, stop_daemon, wait_for
from tests.support.canopen import NODE, PSI, THETA, config_text, i16, start_daemon, u
from tests.support.slcan import call, ids

pytestmark = pytest.mark.skipif(__import__("shutil").which("socat") is None, reason="socat not installed")


def slcan_config(tmp_path: Path, port: Path, extra: str = "") -> str:
    text = config_text(tmp_path, str(port), extra)
    return text.replace('channel = "', 'interface = "slcan"\nchannel = "', 1)


def emcys(m: RemoteMaster, since: int) -> list[tuple[int, int, int]]:
    """(code, error register, info) of the node's EMCY frames since a mark."""
    out = []
    for _, d in ids(m, since, 0x80 + NODE):
        code, register, info = struct.unpack_from("<HBH", bytes.fromhex(d))
        out.append((code, register, info))
    return out


def canopen_health(d: Daemon) -> Any:
    return next(r.output.health() for r in d.runners if r.name == "canopen")


async def test_sdo_right_after_a_rebuilding_write_is_answered(tmp_path: Path, ptys: Any,
                                                             remote: RemoteMaster) -> None:
    """Item 3: 6000h and 2300h writes rebuild the output; the read sent at once (no retry, 1.5 s
    timeout) must be answered. Before, the request fell into the gap between the old and the new node."""
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]))
    try:
        # the read at once and 1, 2, 5, 10 ms later: the old node's gap lasted a few ms
        for delay, (resolution, scale) in zip((0, 0.001, 0.002, 0.005, 0.01, 0.02),
                                              ((100, 10), (10, 100)) * 3, strict=True):
            got = await call(remote, "write_then_read", index=0x6000, sub=0,
                             data=struct.pack("<H", resolution).hex(), rindex=0x6010, rsub=0, delay_s=delay)
            assert "value" in got, (delay, got)
            assert u((await call(remote, "read", index=0x6000, sub=0))["value"]) == resolution
            await asyncio.sleep(0.2)
            long16 = i16((await call(remote, "read", index=0x6010, sub=0))["value"])
            assert abs(long16 - THETA * scale) <= 1, (resolution, long16)  # the new unit is served
        for delay, limit in zip((0, 0.002, 0.005, 0.01), (4000, 0, 4000, 0), strict=True):  # 0.01 deg
            got = await call(remote, "write_then_read", index=0x2300, sub=1,
                             data=struct.pack("<H", limit).hex(), rindex=0x2300, rsub=1, delay_s=delay)
            assert got == {"value": struct.pack("<H", limit).hex()}, (delay, got)
        assert d.config.outputs.canopen.alarm_long_deg == 0.0
    finally:
        await stop_daemon(d, task)


async def test_sub_indices_emcy_cob_id_and_error_history(tmp_path: Path, ptys: Any,
                                                         remote: RemoteMaster) -> None:
    """Items 4, 5 and 8: a VAR has only sub-index 0; 1014h bit 31 is accepted and silences EMCY (1003h
    still records); 1003h.0 takes only 0; 1009h/100Ah answer the EDS defaults."""
    keep = KeepBus()
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]), open_bus=keep)
    try:
        assert (await call(remote, "read", index=0x6010, sub=1))["abort"] == 0x06090011
        assert (await call(remote, "write", index=0x1017, sub=1, data="c800"))["abort"] == 0x06090011
        assert u((await call(remote, "read", index=0x1017, sub=0))["value"]) == 100  # unchanged
        assert (await call(remote, "read", index=0x1000, sub=2))["abort"] == 0x06090011
        # 1009h / 100Ah: what the EDS says (default chip, this version)
        import canopen

        od = canopen.import_od(str(REPO_ROOT / "docs" / "gatewayd.eds"), NODE)
        for index in (0x1009, 0x100A):
            assert bytes.fromhex((await call(remote, "read", index=index, sub=0))["value"]).decode() == \
                od[index].default
        # 1014h bit 31: accepted, read back, no EMCY while set
        invalid = struct.pack("<I", 0x80000080 + NODE).hex()
        assert (await call(remote, "write", index=0x1014, sub=0, data=invalid))["ok"]
        assert u((await call(remote, "read", index=0x1014, sub=0))["value"]) == 0x80000080 + NODE
        assert (await call(remote, "write", index=0x1014, sub=0, data="ff000000"))["abort"] == 0x06090030
        mark = remote.mark()["mark"]
        keep.bus.faults(d.config.sensor.address).disconnect()
        await wait_for(lambda: d.fault is not None, 3.0, "the sensor fault")
        await asyncio.sleep(1.0)  # an EMCY is sent within ~10 ms of the fault when valid
        assert emcys(remote, mark) == []
        assert u((await call(remote, "read", index=0x1003, sub=0))["value"]) >= 1  # still recorded
        assert u((await call(remote, "read", index=0x1003, sub=1))["value"]) & 0xFFFF == 0xFF01
        keep.bus.faults(d.config.sensor.address).reconnect()
        valid = struct.pack("<I", 0x80 + NODE).hex()
        assert (await call(remote, "write", index=0x1014, sub=0, data=valid))["ok"]
        # 1003h.0: only 0 may be written (CiA 301: 0x06090030 for any other value)
        assert (await call(remote, "write", index=0x1003, sub=0, data="01"))["abort"] == 0x06090030
        assert (await call(remote, "write", index=0x1003, sub=0, data="00"))["ok"]
        assert u((await call(remote, "read", index=0x1003, sub=0))["value"]) == 0
    finally:
        await stop_daemon(d, task)


async def test_stuck_chip_is_one_emcy(tmp_path: Path, ptys: Any, remote: RemoteMaster) -> None:
    """Item 6: a chip that stays stuck across re-opens is one FF01h (no 0000h/FF01h per re-open, no
    duplicates in 1003h); it is reset once the daemon confirms the recovery."""
    keep = KeepBus()
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]), open_bus=keep)
    try:
        mark = remote.mark()["mark"]
        keep.bus.faults(d.config.sensor.address).stuck = True
        await wait_for(lambda: emcys(remote, mark), 3.0, "the stuck EMCY")
        opens = d.stats.open_attempts
        await wait_for(lambda: d.stats.open_attempts >= opens + 3, 10.0, "several re-opens of the stuck chip")
        got = emcys(remote, mark)
        assert [c for c, _, _ in got] == [0xFF01], got  # raised once, never reset while stuck
        assert u((await call(remote, "read", index=0x1003, sub=0))["value"]) == 1
        keep.bus.faults(d.config.sensor.address).stuck = False
        await wait_for(lambda: any(c == 0 for c, _, _ in emcys(remote, mark)), 15.0, "the reset EMCY")
        assert [c for c, _, _ in emcys(remote, mark)] == [0xFF01, 0x0000]
    finally:
        await stop_daemon(d, task)


async def test_emcy_inhibit_survives_rebuilds(tmp_path: Path, ptys: Any, remote: RemoteMaster) -> None:
    """Item 6: the 1015h inhibit time holds across output rebuilds (each 2300h write rebuilds)."""
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]))
    try:
        assert (await call(remote, "write", index=0x1015, sub=0, data=struct.pack("<H", 50000).hex()))["ok"]
        mark = remote.mark()["mark"]
        t0 = time.monotonic()
        for limit in (100, 0, 100):  # 1 deg < |12.5 deg|: alarm 5010h on, off, on
            data = struct.pack("<H", limit).hex()
            assert (await call(remote, "write", index=0x2300, sub=1, data=data))["ok"]
            await asyncio.sleep(0.15)
        await asyncio.sleep(max(0.0, 1.5 - (time.monotonic() - t0)))
        got = emcys(remote, mark)
        assert len(got) == 1 and got[0][0] == 0x5010, got  # the others wait for the 5 s inhibit
        assert u((await call(remote, "read", index=0x1015, sub=0))["value"]) == 50000
    finally:
        await stop_daemon(d, task)


async def test_invalid_results_carry_the_error_value(tmp_path: Path, ptys: Any,
                                                     remote: RemoteMaster) -> None:
    """Item 7: at +3 g the raw axes saturate; 6010h/6110h/2100h.2 and TPDO1 carry 0x8000 / 0x80000000
    and TPDO1's status byte says not valid + saturated (no clipped 80.44 deg that looks valid)."""
    keep = KeepBus()
    extra = "start_operational = true\n[outputs.canopen.tpdo1]\nevent_timer_ms = 50"
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0], extra), open_bus=keep)
    try:
        mark = remote.mark()["mark"]
        await asyncio.sleep(0.3)
        frame = bytes.fromhex(ids(remote, mark, 0x180 + NODE)[-1][1])
        long16, lat16, status = struct.unpack("<hhB", frame)
        assert abs(long16 - THETA * 100) <= 1 and abs(lat16 - PSI * 100) <= 1 and status == 0x01
        keep.bus.faults(d.config.sensor.address).shock((3.0, 0.0, 0.0))
        await wait_for(lambda: d.last_result is not None and d.last_result.flags & 0x2, 3.0, "SATURATED")
        await asyncio.sleep(0.3)
        assert i16((await call(remote, "read", index=0x6010, sub=0))["value"]) == -0x8000
        assert u((await call(remote, "read", index=0x6110, sub=0))["value"]) == 0x80000000
        assert u((await call(remote, "read", index=0x2100, sub=2))["value"]) == 0x80000000
        assert u((await call(remote, "read", index=0x2100, sub=4))["value"]) == 0
        mark = remote.mark()["mark"]
        await asyncio.sleep(0.3)
        frames = [bytes.fromhex(x) for _, x in ids(remote, mark, 0x180 + NODE)]
        assert frames, "TPDO1 while saturated"
        for f in frames:
            long16, _, status = struct.unpack("<hhB", f)
            assert long16 == -0x8000 and status & 0x01 == 0 and status & 0x08, f.hex()
        keep.bus.faults(d.config.sensor.address).shock(None)
    finally:
        await stop_daemon(d, task)


async def test_lss_slave_and_heartbeat_consumer(tmp_path: Path, ptys: Any,
                                                remote: RemoteMaster) -> None:
    """Item 9: python canopen's LSS master: identity, fastscan, selective switch, configure node-ID and
    bit timing, store (survives in parameters.toml), active after reset communication. 1016h: a
    watched node that stops its heartbeat raises EMCY 8130h, its return clears it."""
    extra = "serial_number = 0x11\nvendor_id = 0x0"
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0], extra))
    try:
        revision = u((await call(remote, "read", index=0x1018, sub=3))["value"])
        identity = [0, 0x410, revision, 0x11]
        assert (await call(remote, "lss", service="fast_scan"))["value"] == [True, identity]
        for what, want in zip(("vendor", "product", "revision", "serial"), identity, strict=True):
            assert (await call(remote, "lss", service="inquire", what=what))["value"] == want
        assert (await call(remote, "lss", service="inquire_node_id"))["value"] == NODE
        remote.lss(service="send_switch_state_global", mode=0)
        assert (await call(remote, "lss", service="send_switch_state_selective", vendorId=0,
                           productCode=0x410, revisionNumber=revision, serialNumber=0x11))["value"] is True
        assert (await call(remote, "lss", service="configure_node_id", new_node_id=200))["lss_error"]
        assert (await call(remote, "lss", service="configure_bit_timing", new_bit_timing=3))["value"] is None
        assert (await call(remote, "lss", service="configure_node_id", new_node_id=20))["value"] is None
        assert (await call(remote, "lss", service="store_configuration"))["value"] is None
        assert "node_id = 20" in (tmp_path / "parameters.toml").read_text()
        remote.lss(service="send_switch_state_global", mode=0)
        await asyncio.sleep(0.3)
        assert u((await call(remote, "read", index=0x1000, sub=0))["value"]) == 0x0004019A  # still 10
        mark = remote.mark()["mark"]
        remote.nmt(cmd=0x82)  # reset communication: the configured node-ID is active
        await wait_for(lambda: ids(remote, mark, 0x700 + 20), 3.0, "boot-up of node 20")
        assert ids(remote, mark, 0x700 + 20)[0][1] == "00"
        assert u((await call(remote, "read", index=0x1000, sub=0, node=20))["value"]) == 0x0004019A

        # heartbeat consumer on node 20: watch node 30 with 300 ms
        entry = struct.pack("<I", 30 << 16 | 300).hex()
        assert u((await call(remote, "read", index=0x1016, sub=1, node=20))["value"]) == 0
        assert (await call(remote, "write", index=0x1016, sub=1, data=entry, node=20)) == {"ok": True}
        mark = remote.mark()["mark"]
        remote.send(can_id=0x700 + 30, data="05", count=5, gap_s=0.1)
        await asyncio.sleep(0.1)
        assert not [e for e in emcys_of(remote, mark, 20) if e[0] == 0x8130]  # beating: no error
        await wait_for(lambda: [e for e in emcys_of(remote, mark, 20) if e[0] == 0x8130], 3.0, "EMCY 8130h")
        assert next(e for e in emcys_of(remote, mark, 20) if e[0] == 0x8130)[2] == 30  # info: the node-ID
        await wait_for(lambda: "heartbeat missing from node(s) 30" in canopen_health(d).last_error, 3.0,
                       "the timeout in the output's health")
        remote.send(can_id=0x700 + 30, data="05", count=2, gap_s=0.1)
        await wait_for(lambda: [e for e in emcys_of(remote, mark, 20) if e[0] == 0], 3.0, "EMCY reset")
    finally:
        await stop_daemon(d, task)


def emcys_of(m: RemoteMaster, since: int, node: int) -> list[tuple[int, int, int]]:
    return [struct.unpack_from("<HBH", bytes.fromhex(d)) for _, d in ids(m, since, 0x80 + node)]


async def test_daemon_counters_as_objects(tmp_path: Path, ptys: Any,
                                          remote: RemoteMaster) -> None:
    """Item 10: 2500h carries the daemon's counters (the list of Modbus input registers 150-156)."""
    keep = KeepBus()
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]), open_bus=keep)
    try:
        s1 = u((await call(remote, "read", index=0x2500, sub=7))["value"])
        await asyncio.sleep(0.5)
        s2 = u((await call(remote, "read", index=0x2500, sub=7))["value"])
        assert 0 < s1 < s2 <= d.stats.samples  # samples move (104 Hz)
        assert u((await call(remote, "read", index=0x2500, sub=3))["value"]) == 0  # no recovery yet
        keep.bus.faults(d.config.sensor.address).disconnect()
        await wait_for(lambda: d.fault is not None, 3.0, "fault")
        keep.bus.faults(d.config.sensor.address).reconnect()
        await wait_for(lambda: d.stats.recoveries >= 1, 10.0, "recovery")
        await asyncio.sleep(0.3)
        assert u((await call(remote, "read", index=0x2500, sub=3))["value"]) == d.stats.recoveries
        assert u((await call(remote, "read", index=0x2500, sub=6))["value"]) == d.stats.faults >= 1
        assert u((await call(remote, "read", index=0x2500, sub=4))["value"]) > 0  # loop latency max
        assert (await call(remote, "write", index=0x2500, sub=1, data="00000000"))["abort"] == 0x06010002
    finally:
        await stop_daemon(d, task)


RESTRICTED = (0x000, 0x001, 0x07F, 0x101, 0x180, 0x581, 0x58A, 0x5FF, 0x601, 0x60A, 0x67F, 0x6E0, 0x6FF,
              0x701, 0x70A, 0x77F, 0x780, 0x7E5, 0x7FF)


async def test_restricted_cob_ids_and_node_id_clash(tmp_path: Path, ptys: Any,
                                                    remote: RemoteMaster) -> None:
    """Issue 21: a TPDO refuses the CiA 301 restricted CAN-IDs (and the SYNC COB-ID) with 0x06090030;
    a foreign heartbeat on our node-ID raises EMCY 8150h once and shows in the output's health."""
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]))
    try:
        for can_id in (*RESTRICTED, 0x080):
            got = await call(remote, "write", index=0x1801, sub=1, data=struct.pack("<I", can_id).hex())
            assert got == {"abort": 0x06090030}, hex(can_id)
        async def cob(value: int) -> dict[str, Any]:
            return await call(remote, "write", index=0x1801, sub=1, data=struct.pack("<I", value).hex())

        assert (await cob(0x8000058A))["ok"]  # not valid: any CAN-ID may be prepared
        assert (await cob(0x58A))["abort"] == 0x06090030  # but not made valid on a restricted one
        assert (await cob(0x2FF))["ok"]

        mark = remote.mark()["mark"]
        remote.send(can_id=0x700 + NODE, data="05", count=5, gap_s=0.05)  # another node with our ID
        await wait_for(lambda: emcys(remote, mark), 2.0, "EMCY 8150h")
        await asyncio.sleep(0.3)
        got = emcys(remote, mark)
        assert [c for c, _, _ in got] == [0x8150] and got[0][2] == 0x700 + NODE, got  # once, info = COB-ID
        await wait_for(lambda: "node-ID clash" in canopen_health(d).last_error, 3.0, "clash in the health")
    finally:
        await stop_daemon(d, task)


async def test_malformed_sdo_frames_are_ignored_or_aborted_without_a_log_flood(
        tmp_path: Path, ptys: Any, remote: RemoteMaster,
        caplog: pytest.LogCaptureFixture) -> None:
    """Issue 21: short SDO frames are ignored (CiA 301: an SDO frame has 8 bytes), an unknown command
    specifier gets abort 0x05040001; no traceback, at most an aggregated line per 10 s."""
    d, task = await start_daemon(slcan_config(tmp_path, ptys[0]))
    try:
        caplog.set_level(logging.INFO)
        caplog.clear()
        mark = remote.mark()["mark"]
        for data in ("40", "4010", "401060", "40106000", "4010600000", "401060000000", "40106000000000"):
            remote.send(can_id=0x600 + NODE, data=data, count=100)
        remote.send(can_id=0x600 + NODE, data="e010600000000000", count=3, gap_s=0.05)  # ccs 7
        await wait_for(lambda: len(ids(remote, mark, 0x580 + NODE)) >= 3, 10.0, "three abort replies")
        await asyncio.sleep(0.5)  # nothing more (the short frames get no reply)
        replies = [bytes.fromhex(x) for _, x in ids(remote, mark, 0x580 + NODE)]
        assert len(replies) == 3 and all(r[0] == 0x80 and u(r[4:].hex()) == 0x05040001 for r in replies), \
            [r.hex() for r in replies]
        assert "Traceback" not in caplog.text and not any(r.exc_info for r in caplog.records)
        lines = [r for r in caplog.records if "malformed SDO" in r.getMessage()]
        assert 1 <= len(lines) <= 2, [r.getMessage() for r in lines]
        assert abs(i16((await call(remote, "read", index=0x6010, sub=0))["value"]) - THETA * 100) <= 1
    finally:
        await stop_daemon(d, task)
