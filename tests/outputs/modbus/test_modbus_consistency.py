"""8 TCP clients polling the whole core at 100 Hz each for 10 s: every read comes from one result.

The proof: a second output records every result the daemon published. Each block read (input registers
0-103: status, int16 pitch/roll, the sample counter, float32 pitch/roll) names its sample by the
counter; the test looks that result up and requires every other register of the read to be exactly that
result's encoding. The emulator sweeps the pose with sensor noise on, so consecutive samples differ in
every angle register: a read that mixed two samples would fail the comparison.
"""

from __future__ import annotations

import asyncio
import struct
from pathlib import Path

from gatewayd.config.load import loads_config
from gatewayd.estimators.result import TiltResult
from gatewayd.outputs.modbus.server import ModbusOutput
from tests.helpers import free_port, stop_daemon
from tests.support.daemon import Collect
from tests.support.modbus import config_text, connect, start_daemon

CLIENTS, RATE_HZ, SECONDS = 8, 100.0, 10.0


def expected(r: TiltResult) -> dict[int, int]:
    """The registers of the core for one result, computed here independently of the map module."""
    def i16(v: float) -> int:
        return round(v / 0.01) & 0xFFFF

    p_hi, p_lo = struct.unpack(">HH", struct.pack(">f", r.slope_long_deg))
    r_hi, r_lo = struct.unpack(">HH", struct.pack(">f", r.slope_lat_deg))
    return {0: int(r.valid), 1: i16(r.slope_long_deg), 2: i16(r.slope_lat_deg), 100: p_hi, 101: p_lo,
            102: r_hi, 103: r_lo}


async def test_eight_clients_at_100_hz_never_see_a_mixed_read(tmp_path: Path) -> None:
    port = free_port()
    text = config_text(tmp_path, port, odr=208, scenario="sweep")
    cfg = loads_config(text, "<test>")
    modbus, collect = ModbusOutput(cfg.outputs.modbus), Collect()
    d, task = await start_daemon(text, outputs=[("modbus", modbus, 0.0), ("collect", collect, 0.0)])
    reads: list[list[int]] = []
    errors: list[object] = []

    async def client(k: int) -> None:
        c = await connect(port)
        loop = asyncio.get_running_loop()
        t0 = loop.time() + k / (CLIENTS * RATE_HZ)  # spread the clients over one period
        n = 0
        while (due := t0 + n / RATE_HZ) < t0 + SECONDS:
            await asyncio.sleep(max(0.0, due - loop.time()))
            rr = await c.read_input_registers(0, count=104, device_id=1)
            if rr.isError():
                errors.append(rr)
            else:
                reads.append(rr.registers)
            n += 1
        c.close()

    try:
        while modbus.tcp_port is None:
            await asyncio.sleep(0.01)
        await asyncio.gather(*(client(k) for k in range(CLIENTS)))
    finally:
        await stop_daemon(d, task)
    assert errors == []
    # every client got (almost) all its polls: 10 s at 100 Hz; 10 % slack for the shared 2-core machine
    assert len(reads) >= 0.9 * CLIENTS * RATE_HZ * SECONDS, len(reads)
    by_count = {r.sample_count: r for r in collect.results}
    counts = set()
    for regs in reads:
        count = regs[3] << 16 | regs[4]
        r = by_count[count]  # a counter the daemon published
        exp = expected(r)
        got = {a: regs[a] if a else regs[0] & 1 for a in exp}
        assert got == exp, (count, got, exp)
        counts.add(count)
    # the reads really saw the pose move: the latency-target watermark hands over one sample per batch
    # at 208 Hz, and the 8 clients at 100 Hz see most of them; at the least one per former 16-sample
    # batch (13 batches/s, 130 in 10 s): 80 % of that
    assert len(counts) >= 0.8 * SECONDS * 208 / 16, len(counts)
    # distinct angles, so a mix would show: the 16-bit accelerometer quantisation (61 ug) makes an exact
    # repeat of both angles possible, and samples 4.8 ms apart on the slow sweep repeat a few % of the
    # time (94.8 % distinct measured); 90 % distinct pairs
    pairs = {(by_count[c].slope_long_deg, by_count[c].slope_lat_deg) for c in counts}
    assert len(pairs) >= 0.90 * len(counts), (len(pairs), len(counts))
    # the check catches a mix: the core of one read spliced with the float pairs of a later sample
    a = reads[0]
    b = next(x for x in reads if by_count[x[3] << 16 | x[4]].slope_long_deg != by_count[a[3] << 16 | a[4]]
             .slope_long_deg)
    spliced = a[:100] + b[100:104]
    exp = expected(by_count[spliced[3] << 16 | spliced[4]])
    assert {k: spliced[k] for k in (100, 101)} != {k: exp[k] for k in (100, 101)}
