"""Modbus RTU on a socat pty pair, at the same time as TCP on the same live map: pymodbus serial client
and mbpoll read the pose; another unit id gets silence; line noise does not stop the slave.

A pty has no RS-485 direction control, so ``rs485 = "off"`` (the default); it ignores the baud rate, and
refuses a parity once the port is open (tcsetattr EINVAL when pymodbus sets the timeout), so the line
here is 8N2 (the Modbus spec's choice without parity). Pose bounds as in
tests/outputs/modbus/test_modbus_tcp.py.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusSerialClient
from pymodbus.exceptions import ModbusIOException
from pymodbus.framer import FramerType

from tests.helpers import free_port, stop_daemon
from tests.support.modbus import (
    ROLL,
    SR,
    assert_pose,
    config_text,
    connect,
    mbpoll,
    mbpoll_values,
    s16,
    start_daemon,
    wait_serving,
)

pytestmark = pytest.mark.skipif(shutil.which("socat") is None,
                                reason="socat not installed (.ci/run installs it)")


@pytest.fixture
def pty_pair(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """Two linked ptys: the slave's port and the master's port."""
    a, b = tmp_path / "ttyS", tmp_path / "ttyM"
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(200):
            if a.exists() and b.exists():
                break
            __import__("time").sleep(0.01)
        else:
            raise AssertionError("socat did not create the pty pair")
        yield str(a), str(b)
    finally:
        proc.terminate()
        proc.wait(5)


def rtu_text(tmp_path: Path, tcp_port: int, port: str, unit: int = 1) -> str:
    return config_text(tmp_path, tcp_port, extra=f"""
[outputs.modbus.rtu]
enabled = true
port = "{port}"
baudrate = 19200
parity = "none"
stop_bits = 2
unit_id = {unit}
""")


async def serial_client(port: str) -> AsyncModbusSerialClient:
    c = AsyncModbusSerialClient(port, framer=FramerType.RTU, baudrate=19200, parity="N", stopbits=2,
                                timeout=0.3, retries=0)
    assert await c.connect()
    return c


async def test_rtu_and_tcp_serve_the_same_live_map(tmp_path: Path, pty_pair: tuple[str, str]) -> None:
    slave, master = pty_pair
    tcp_port = free_port()
    d, task = await start_daemon(rtu_text(tmp_path, tcp_port, slave, unit=3))
    try:
        out = await wait_serving(d)
        assert out.rtu is not None and out.rtu.is_open and out.health().ok
        c = await serial_client(master)
        rr = await c.read_input_registers(0, count=104, device_id=3)
        assert not rr.isError(), rr
        assert_pose(rr.registers)
        t = await connect(tcp_port)  # TCP at the same time, same map (the counter only moves forward)
        tr = await t.read_input_registers(0, count=5, device_id=1)
        assert (tr.registers[3] << 16 | tr.registers[4]) >= (rr.registers[3] << 16 | rr.registers[4])
        t.close()
        # another unit id on the line: no answer at all (a timeout), as on a multi-drop bus
        with pytest.raises(ModbusIOException):
            await c.read_input_registers(0, count=5, device_id=1)
        with pytest.raises(ModbusIOException):  # FC 43 never reaches the datastore: dropped before
            await c.read_device_information(device_id=9)
        assert not (await c.read_input_registers(0, count=5, device_id=3)).isError()  # still in step
        c.close()
        # line noise, then a valid request: the slave resynchronises on the next frame
        fd = os.open(master, os.O_RDWR | os.O_NOCTTY)
        os.write(fd, bytes(range(7, 200, 3)))
        os.close(fd)
        await asyncio.sleep(0.1)
        c = await serial_client(master)
        for _ in range(3):  # the first request may be eaten by the framer's resync
            rr = await c.read_input_registers(0, count=5, device_id=3)
            if not rr.isError():
                break
        assert not rr.isError()
        c.close()
        if shutil.which("mbpoll"):
            rc, text = await mbpoll("-m", "rtu", "-a", "3", "-b", "19200", "-P", "none", "-s", "2", "-t", "3",
                                    "-r", "1", "-c", "5", "-1", "-q", master)
            assert rc == 0, text
            v = mbpoll_values(text)
            assert int(v[1]) & 1 and abs(s16(int(v[3])) / 100 - ROLL) <= 0.005 + 6 * SR
    finally:
        await stop_daemon(d, task)


async def test_missing_serial_port_keeps_tcp_serving(tmp_path: Path) -> None:
    tcp_port = free_port()
    d, task = await start_daemon(rtu_text(tmp_path, tcp_port, str(tmp_path / "no-such-tty")))
    try:
        out = await wait_serving(d)
        assert out.rtu is not None and not out.rtu.is_open and not out.health().ok
        assert "outputs.modbus.rtu: cannot open serial port" in out.health().last_error
        c = await connect(tcp_port)
        assert not (await c.read_input_registers(0, count=5, device_id=1)).isError()
        c.close()
    finally:
        await stop_daemon(d, task)


async def test_kernel_rs485_on_a_pty_is_a_clear_error(tmp_path: Path, pty_pair: tuple[str, str]) -> None:
    slave, _ = pty_pair
    tcp_port = free_port()
    text = rtu_text(tmp_path, tcp_port, slave) + 'rs485 = "kernel"\n'
    d, task = await start_daemon(text)
    try:
        out = await wait_serving(d)
        assert not out.rtu.is_open
        assert 'rs485 = "kernel" not supported by this port' in out.health().last_error
    finally:
        await stop_daemon(d, task)
