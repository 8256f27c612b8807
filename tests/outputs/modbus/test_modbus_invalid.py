"""Issue 16 item 7 on Modbus: a saturated (invalid) result reads the documented 'no value' sentinel in
every angle register, never a clipped angle that looks valid (at +3 g the clipped pitch was 80.44 deg).

Read over TCP by a real pymodbus client; the fault is a shock injected into the emulated chip.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

from tests.helpers import KeepBus, free_port, stop_daemon, wait_for
from tests.support.modbus import PITCH, ROLL, config_text, connect, f32, s16, start_daemon, wait_serving


async def _inputs(client, address: int, count: int) -> list[int]:
    rr = await client.read_input_registers(address, count=count, device_id=1)
    assert not rr.isError(), rr
    return list(rr.registers)


async def test_saturated_result_reads_the_sentinel_in_every_angle_register(tmp_path: Path) -> None:
    port = free_port()
    keep = KeepBus()
    d, task = await start_daemon(config_text(tmp_path, port), open_bus=keep)
    client = None
    try:
        await wait_serving(d)
        client = await connect(port)
        await wait_for(lambda: d.last_result is not None and d.last_result.valid, 5.0, "a valid result")
        regs = await _inputs(client, 0, 3)
        # valid: status bit 0 set, the pose within a coarse bound (the noise test is elsewhere)
        assert regs[0] & 1 and abs(s16(regs[1]) / 100 - PITCH) < 0.5 and abs(s16(regs[2]) / 100 - ROLL) < 0.5
        keep.bus.faults(d.config.sensor.address).shock((3.0, 0.0, 0.0))
        await wait_for(lambda: d.last_result is not None and d.last_result.flags & 0x2, 3.0, "SATURATED")
        await asyncio.sleep(0.3)
        core = await _inputs(client, 0, 3)
        i16_block = await _inputs(client, 20, 9)  # the nine AN5551 angles
        i32_block = await _inputs(client, 40, 4)
        f32_block = await _inputs(client, 100, 4)
        assert core[0] & 1 == 0, f"status word {core[0]:#06x}: bit 0 (valid) must be clear"
        assert s16(core[1]) == -32768 and s16(core[2]) == -32768, core
        assert all(w == 0x8000 for w in i16_block), [hex(w) for w in i16_block]
        assert i32_block == [0x8000, 0x0000, 0x8000, 0x0000], [hex(w) for w in i32_block]
        assert math.isnan(f32(f32_block[:2])) and math.isnan(f32(f32_block[2:])), f32_block
        keep.bus.faults(d.config.sensor.address).shock(None)
        await wait_for(lambda: d.last_result is not None and d.last_result.valid, 5.0, "valid again")
        await asyncio.sleep(0.3)
        regs = await _inputs(client, 0, 3)
        assert regs[0] & 1 and abs(s16(regs[1]) / 100 - PITCH) < 0.5, regs
    finally:
        if client is not None:
            client.close()
        await stop_daemon(d, task)
