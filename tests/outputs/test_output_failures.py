"""An output's own failure never stops the sensor loop or the other outputs (issue 8): CAN bus-off.

The CAN controller goes bus-off (every send raises, as python-can's socketcan does with ENOBUFS or a
bus-off controller) while CANopen and J1939 share the bus; the sensor loop keeps its pace, Modbus keeps
serving fresh samples, the CAN outputs count the errors in their health, and sending resumes by itself
when the controller is back.
"""

from __future__ import annotations

import asyncio
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest
from pymodbus.client import AsyncModbusTcpClient

from gatewayd.outputs import can_bus
from tests.helpers import free_port, stop_daemon
from tests.support.modbus import config_text, start_daemon

ODR_HZ = 104.0


class BusOffBus(can.BusABC):
    """A real python-can virtual bus whose controller can be switched bus-off."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.bus_off = False
        super().__init__(channel=inner.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            raise can.CanOperationError("Transmit failed: controller is bus-off (ENOBUFS)")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


async def read_counter(client: AsyncModbusTcpClient) -> int:
    rr = await client.read_input_registers(0, count=5, device_id=1)
    assert not rr.isError(), rr
    return (rr.registers[3] << 16) | rr.registers[4]  # input registers 3-4: sample counter, uint32


async def test_can_bus_off_stops_neither_the_sensor_nor_modbus(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    made: list[BusOffBus] = []
    real_open = can_bus._open

    def opener(*args: Any, **kw: Any) -> Any:
        bus = BusOffBus(real_open(*args, **kw))
        made.append(bus)
        return bus

    monkeypatch.setattr(can_bus, "_open", opener)
    port = free_port()
    channel = uuid.uuid4().hex  # python-can's virtual channels are process-global
    extra = f"""[outputs.canopen]
enabled = true
channel = "{channel}"
heartbeat_ms = 20
[outputs.j1939]
enabled = true
channel = "{channel}"
"""
    d, task = await start_daemon(config_text(tmp_path, port, odr=int(ODR_HZ), extra=extra))
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
    try:
        await client.connect()
        await asyncio.sleep(0.5)
        assert len(made) == 1, "CANopen and J1939 share one bus"
        can_outputs = [r for r in d.runners if r.name in ("canopen", "j1939")]
        assert len(can_outputs) == 2 and all(r.started for r in can_outputs)

        made[0].bus_off = True
        s0, c0, t0 = d.stats.samples, await read_counter(client), time.monotonic()
        await asyncio.sleep(1.5)
        s1, c1, elapsed = d.stats.samples, await read_counter(client), time.monotonic() - t0
        # the sensor loop kept its pace (104 Hz, 20 % slack for a busy machine) and Modbus served the
        # new samples: its counter moved as far as the sensor's, within one FIFO batch and one poll
        assert s1 - s0 > 0.8 * ODR_HZ * elapsed
        assert abs((c1 - c0) - (s1 - s0)) <= 2 * d.config.sensor.batch_samples
        # J1939 sends every 10 ms, CANopen heartbeats every 20 ms: all of it failed, counted, not raised
        assert sum(r.output.health().errors for r in can_outputs) > 50
        assert d.fault is None  # the sensor is fine: an output's failure is not a sensor fault

        made[0].bus_off = False  # controller back (bus-off recovery)
        await asyncio.sleep(0.2)  # a send in flight at the switch may still fail
        errors = sum(r.output.health().errors for r in can_outputs)
        published = [r.output.health().published for r in can_outputs]
        await asyncio.sleep(0.5)
        assert sum(r.output.health().errors for r in can_outputs) == errors  # sending works again
        assert all(r.output.health().published > p for r, p in zip(can_outputs, published, strict=True))
    finally:
        client.close()
        await stop_daemon(d, task)
