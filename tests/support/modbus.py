"""Modbus TCP for tests: the daemon's config and in-process start, the pymodbus client, mbpoll, the
pose bound, and `python -m gatewayd run` in its own process with raw MBAP transactions.

The pose bound: the emulator runs with ``errors = "ideal"`` (noise and quantisation only), so an angle
read differs from the emulated pose by the sensor noise (tests/support/daemon.py: 6 sigma for one
sample) plus, for an int16 register, half its 0.01 degree resolution; a float32 adds its rounding
(< 1e-5 degrees at these angles).
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from pymodbus.client import AsyncModbusTcpClient

from gatewayd.config.load import loads_config
from gatewayd.outputs.modbus.server import ModbusOutput
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.status import query, socket_path
from gatewayd.runtime.systemd import Notifier
from tests.support.daemon import angle_sigmas_deg

PITCH, ROLL, ODR = 10.0, -20.0, 104
SP, SR = angle_sigmas_deg(ODR, PITCH, ROLL)
F32_EPS = 1e-5  # float32 keeps 24 bits: 20 deg * 2^-24 = 1.2e-6 deg


def config_text(tmp_path: Path, port: int, *, writes: bool = False, odr: int = ODR, scenario: str = "fixed",
                window_s: float = 10.0, extra: str = "") -> str:
    return f"""
[gateway]
id = "mb-test"
state_dir = "{tmp_path}"
[sensor]
chip = "iis2iclx"
odr_hz = {odr}
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "{scenario}"
pitch_deg = {PITCH}
roll_deg = {ROLL}
errors = "ideal"
seed = 5
[slope]
source = "pitch_roll"
[outputs.jsonlines]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.web]
enabled = false
[outputs.modbus]
writes_enabled = {"true" if writes else "false"}
unlock_window_s = {window_s}
[outputs.modbus.tcp]
port = {port}
{extra}
"""


async def start_daemon(text: str, **kw: Any) -> tuple[Daemon, asyncio.Task[int]]:
    d = Daemon(loads_config(text, "<test>"), None, notifier=Notifier(env={}), **kw)
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 5.0)
    return d, task


def output_of(d: Daemon) -> ModbusOutput:
    out = next(r.output for r in d.runners if r.name == "modbus")
    assert isinstance(out, ModbusOutput)
    return out


async def wait_serving(d: Daemon, timeout: float = 5.0) -> ModbusOutput:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while loop.time() < end:
        with contextlib.suppress(StopIteration):
            out = output_of(d)
            if out.tcp_port is not None and out.registers.result is not None:
                return out
        await asyncio.sleep(0.02)
    raise AssertionError("modbus output not serving")


async def connect(port: int) -> AsyncModbusTcpClient:
    c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=3, retries=0)  # 3 s: a loaded 2-core box
    for _ in range(50):
        if await c.connect():
            return c
        await asyncio.sleep(0.05)
    raise AssertionError(f"cannot connect to 127.0.0.1:{port}")


def f32(words: list[int], order: str = "big") -> float:
    w = words if order == "big" else words[::-1]
    return float(struct.unpack(">f", struct.pack(">HH", *w))[0])


def s16(word: int) -> int:
    return word - 65536 if word >= 32768 else word


async def mbpoll(*args: str) -> tuple[int, str]:
    proc = await asyncio.create_subprocess_exec("mbpoll", *args, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.STDOUT)
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), 10.0)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise
    return int(proc.returncode or 0), out.decode()


def mbpoll_values(text: str) -> dict[int, float]:
    """``[ref]: value`` lines of mbpoll's output (1-based references)."""
    vals = {}
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("[") and "]:" in line:
            ref, _, rest = line[1:].partition("]:")
            vals[int(ref)] = float(rest.split()[0])
    return vals


def assert_pose(regs: list[int], pitch: float = PITCH, roll: float = ROLL) -> None:
    assert regs[0] & 1, f"status {regs[0]:#06x}: not valid"
    assert abs(s16(regs[1]) / 100 - pitch) <= 0.005 + 6 * SP, regs[1]
    assert abs(s16(regs[2]) / 100 - roll) <= 0.005 + 6 * SR, regs[2]
    assert abs(f32(regs[100:102]) - pitch) <= 6 * SP + F32_EPS
    assert abs(f32(regs[102:104]) - roll) <= 6 * SR + F32_EPS


# --- the daemon in its own process --------------------------------------------------------------


ANSWER_S = 5.0  # an answer on a loaded box


class DaemonProc:
    """`python -m gatewayd run --config FILE` with its log (stderr) collected by a thread."""

    def __init__(self, tmp_path: Path, text: str, tcp_port: int) -> None:
        self.tmp_path = tmp_path
        self.port = tcp_port
        cfg = tmp_path / "gatewayd.toml"
        cfg.write_text(text)
        self.proc = subprocess.Popen([sys.executable, "-m", "gatewayd", "run", "--config", str(cfg)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.log: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.wait_serving()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.log.append(line.rstrip("\n"))

    def wait_serving(self, timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert self.proc.poll() is None, "daemon exited:\n" + "\n".join(self.log)
            with contextlib.suppress(OSError, AssertionError), \
                    socket.create_connection(("127.0.0.1", self.port), timeout=1.0) as s:
                if transact(s, 1, 1, bytes((4, 0, 0, 0, 1)))[0] == 4:
                    return
            time.sleep(0.1)
        raise AssertionError("daemon not serving Modbus TCP:\n" + "\n".join(self.log))

    def wait_log(self, text: str, timeout: float = 10.0) -> list[str]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hits = [line for line in self.log if text in line]
            if hits:
                return hits
            time.sleep(0.05)
        raise AssertionError(f"no log line with {text!r} in {timeout} s:\n" + "\n".join(self.log[-40:]))

    def status(self) -> dict[str, object]:
        return query(socket_path(self.tmp_path))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)


def mbap(tid: int, unit: int, pdu: bytes) -> bytes:
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, unit) + pdu


def recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return buf


def read_reply(s: socket.socket) -> tuple[int, int, bytes]:
    """(transaction id, unit, PDU) of one MBAP reply."""
    tid, pid, length, unit = struct.unpack(">HHHB", recv_exact(s, 7))
    assert pid == 0
    return tid, unit, recv_exact(s, length - 1)


def transact(s: socket.socket, tid: int, unit: int, pdu: bytes) -> bytes:
    s.settimeout(ANSWER_S)
    s.sendall(mbap(tid, unit, pdu))
    rtid, runit, reply = read_reply(s)
    assert (rtid, runit) == (tid, unit)
    return reply


