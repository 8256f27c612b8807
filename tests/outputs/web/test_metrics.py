"""/metrics: parsed by prometheus_client's own parser, named by the Prometheus conventions, and moving.

A real daemon (emulated chip, fixed pose) with the web output; the fault is a real NACK injected in
the emulated chip (gatewayd.emulator.faults), so the fault counter moves the way it does in the field.
"""

from __future__ import annotations

import asyncio
import uuid
from pathlib import Path

import aiohttp
from prometheus_client.parser import text_string_to_metric_families
from pymodbus.client import AsyncModbusTcpClient

from tests.helpers import KeepBus, free_port, stop_daemon, wait_for
from tests.support.web import PITCH, ROLL, base, config_text, start

UNITS = ("_seconds", "_degrees", "_celsius", "_total", "_info")
Scrape = dict[str, dict[tuple[tuple[str, str], ...], float]]


async def scrape(http: aiohttp.ClientSession, url: str) -> Scrape:
    """{sample name: {sorted labels: value}} from one scrape, parsed by prometheus_client."""
    async with http.get(url + "/metrics") as r:
        assert r.status == 200 and r.headers["Content-Type"].startswith("text/plain")
        text = await r.text()
    out: dict[str, dict[tuple[tuple[str, str], ...], float]] = {}
    for fam in text_string_to_metric_families(text):
        assert fam.name.startswith("gatewayd_"), fam.name
        if fam.type == "counter":
            assert all(s.name.endswith(("_total", "_created")) for s in fam.samples), fam.name
        for s in fam.samples:
            out.setdefault(s.name, {})[tuple(sorted(s.labels.items()))] = s.value
    return out


async def test_metrics_parse_follow_the_pose_and_move(tmp_path: Path) -> None:
    keep = KeepBus()
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False), open_bus=keep)
    try:
        async with aiohttp.ClientSession() as http:
            m1 = await scrape(http, base(web))
            await asyncio.sleep(0.5)
            m2 = await scrape(http, base(web))
            samples = m1["gatewayd_samples_total"][()], m2["gatewayd_samples_total"][()]
            # 104 Hz for 0.5 s: ~52 more samples; at least 10 on a loaded machine
            assert samples[1] - samples[0] >= 10, samples
            angles = {dict(k)["angle"]: v for k, v in m2["gatewayd_angle_degrees"].items()}
            assert abs(angles["pitch"] - PITCH) < 0.05 and abs(angles["roll"] - ROLL) < 0.05
            assert m2["gatewayd_result_valid"][()] == 1
            assert m2["gatewayd_output_up"][(("output", "web"),)] == 1
            assert m2["gatewayd_output_published_total"][(("output", "web"),)] > \
                m1["gatewayd_output_published_total"][(("output", "web"),)]
            ages = m2["gatewayd_sample_age_seconds_count"][(("output", "web"),)]
            assert ages >= 5  # one observation per published result
            # sample-to-output age: the daemon's hand-over to this publish; under a second on loopback
            assert m2["gatewayd_sample_age_seconds_bucket"][(("le", "1.0"), ("output", "web"))] >= 0.9 * ages
            assert 0 <= m2["gatewayd_calibration_quality"][()] <= 3
            for name in m2:
                assert name.endswith(UNITS) or name.endswith(("_count", "_sum", "_bucket", "_created")) \
                    or not any(u in name for u in ("_ms", "_deg", "_degc")), name
            nacks = m2["gatewayd_faults_total"][(("kind", "i2c_nack"),)]
            keep.bus.faults(d.config.sensor.address).nack(3)
            await wait_for(lambda: d.stats.faults_by_kind.get("i2c_nack", 0) >= 1, 5.0, "nack counted")
            await wait_for(lambda: d.stats.recoveries >= 1, 10.0, "recovered")
            await asyncio.sleep(0.3)
            m3 = await scrape(http, base(web))
            assert m3["gatewayd_faults_total"][(("kind", "i2c_nack"),)] == nacks + 1
            assert m3["gatewayd_recoveries_total"][()] >= 1
            assert m3["gatewayd_fault_episodes_total"][()] >= 1
    finally:
        await stop_daemon(d, task)


async def test_modbus_requests_by_function_and_exception_and_can_frames(tmp_path: Path) -> None:
    """Requests a real pymodbus client makes move gatewayd_modbus_requests_total by function and
    exception code (exactly: only this test talks to the server); the CANopen node's heartbeats move
    gatewayd_can_frames_sent_total{output="canopen"}, the J1939 node's SSI2 frames {output="j1939"}."""
    mb_port = free_port()
    channel = f"metrics-{uuid.uuid4().hex[:8]}"
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False, modbus_port=mb_port,
                                           canopen_channel=channel))
    client = AsyncModbusTcpClient("127.0.0.1", port=mb_port, timeout=1, retries=0)
    try:
        for _ in range(50):
            if await client.connect():
                break
            await asyncio.sleep(0.1)
        async with aiohttp.ClientSession() as http:
            m1 = await scrape(http, base(web))
            req1 = m1.get("gatewayd_modbus_requests_total", {})
            for _ in range(5):
                rr = await client.read_input_registers(0, count=4, device_id=1)
                assert not rr.isError(), rr
            rr = await client.read_input_registers(60000, count=1, device_id=1)
            assert rr.isError() and rr.exception_code == 2, rr  # ILLEGAL DATA ADDRESS
            rr = await client.read_coils(0, count=1, device_id=1)
            assert rr.isError() and rr.exception_code == 1, rr  # no coils: ILLEGAL FUNCTION
            await asyncio.sleep(1.2)  # pushes carry the newest counters; heartbeats go on (100 ms)
            m2 = await scrape(http, base(web))
        req2 = m2["gatewayd_modbus_requests_total"]

        def moved(fc: str, exc: str) -> float:
            key = (("exception", exc), ("function", fc))
            return req2.get(key, 0.0) - req1.get(key, 0.0)

        assert moved("4", "none") == 5 and moved("4", "02") == 1 and moved("1", "01") == 1, req2
        frames = m2["gatewayd_can_frames_sent_total"][(("output", "canopen"),)]
        before = m1.get("gatewayd_can_frames_sent_total", {}).get((("output", "canopen"),), 0.0)
        # 1.2 s of a 100 ms heartbeat: ~12 frames; at least 3 on a loaded machine
        assert frames - before >= 3, (before, frames)
        assert m2["gatewayd_can_errors_total"][(("output", "canopen"),)] == 0
        # J1939 on the same bus: SSI2 every 10 ms, i.e. ~120 frames in 1.2 s; at least 20 under load
        j_frames = m2["gatewayd_can_frames_sent_total"][(("output", "j1939"),)]
        j_before = m1.get("gatewayd_can_frames_sent_total", {}).get((("output", "j1939"),), 0.0)
        assert j_frames - j_before >= 20, (j_before, j_frames)
    finally:
        client.close()
        await stop_daemon(d, task)
