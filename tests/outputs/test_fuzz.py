"""Fuzz a running daemon: 10,000 random and mutated Modbus TCP frames and 10,000 random SDO requests,
while a well-behaved Modbus client keeps reading the pose and a well-behaved SDO client keeps
reading an object between bursts. Every good request must get the right answer; no crash, no hang.
"""

from __future__ import annotations

import asyncio
import inspect
import random
import socket
import struct
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from gatewayd.config.load import loads_config
from gatewayd.outputs import can_bus
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import free_port
from tests.support.config import build_config

N_MODBUS = 10_000
N_SDO = 10_000
NODE = 7
PITCH, ROLL = 12.0, -4.0
# IIS2ICLX noise ~0.01 deg per sample at 104 Hz (see test_daemon's noise model): 0.1 deg between two
# answers is > 6 sigma of their difference
POSE_TOL_DEG = 0.1




def config_text(tmp: Path, port: int, channel: str) -> str:
    return build_config({
        "gateway.state_dir": tmp,
        "sensor": {"chip": "iis2iclx", "odr_hz": 104, "bus.kind": "emulator"},
        "sensor.emulator": {"scenario": "fixed", "pitch_deg": PITCH, "roll_deg": ROLL, "errors": "ideal"},
        "outputs": {"jsonlines.enabled": False, "zenoh.enabled": False, "j1939.enabled": False,
                    "web.enabled": False, "modbus.tcp.port": port,
                    "canopen": {"enabled": True, "channel": channel, "node_id": NODE}},
    })


def s16(v: int) -> int:
    return v - 0x10000 if v & 0x8000 else v


def modbus_frames(rng: random.Random, n: int) -> list[bytes]:
    """Half random bytes behind a plausible MBAP header, half mutations of valid requests."""
    valid = [struct.pack(">HHHBBHH", 1, 0, 6, 1, fc, addr, cnt)
             for fc, addr, cnt in ((3, 0, 10), (4, 0, 104), (4, 100, 4), (1, 0, 8), (2, 0, 8))]
    valid.append(struct.pack(">HHHBBHHB", 1, 0, 9, 1, 16, 200, 1, 2) + b"\x00\x01")  # write multiple
    valid.append(bytes.fromhex("000100000005012B0E0100"))  # FC43 read device identification
    out = []
    for i in range(n):
        if i % 2:
            pdu = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 20)))
            length = len(pdu) + 1 if rng.random() < 0.7 else rng.randrange(0, 300)  # lying MBAP length
            unit = 1 if rng.random() < 0.8 else rng.randrange(256)
            proto = 0 if rng.random() < 0.9 else rng.randrange(65536)
            out.append(struct.pack(">HHHB", i & 0xFFFF, proto, length, unit) + pdu)
        else:
            f = bytearray(rng.choice(valid))
            op = rng.randrange(4)
            if op == 0:  # flip bits
                for _ in range(rng.randrange(1, 4)):
                    f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
            elif op == 1:  # truncate
                f = f[: rng.randrange(1, len(f))]
            elif op == 2:  # random function code and address
                f[7] = rng.randrange(256)
                f[8:10] = rng.randrange(65536).to_bytes(2, "big")
            else:  # huge count
                if len(f) >= 12:
                    f[10:12] = rng.randrange(126, 65536).to_bytes(2, "big")
            out.append(bytes(f))
    return out


def sdo_frames(rng: random.Random, n: int) -> list[bytes]:
    """Random command specifiers (incl. block and segmented), real and random indices, random data."""
    real = [0x1000, 0x1001, 0x1003, 0x1008, 0x1010, 0x1011, 0x1017, 0x1018, 0x1800, 0x1A00, 0x2100,
            0x2200, 0x6000, 0x6010, 0x6011, 0x6012, 0x6020, 0x6110, 0x6120]
    out = []
    for _ in range(n):
        cs = rng.randrange(256)
        idx = rng.choice(real) if rng.random() < 0.7 else rng.randrange(65536)
        sub = rng.randrange(8) if rng.random() < 0.8 else rng.randrange(256)
        data = bytes(rng.randrange(256) for _ in range(4))
        out.append(bytes([cs]) + idx.to_bytes(2, "little") + bytes([sub]) + data)
    return out


class GoodModbus(threading.Thread):
    """Reads the core block every 5 ms and checks the pose; counts good and wrong answers."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.good = 0
        self.bad: list[str] = []
        self.ref: tuple[float, float] | None = None
        self.count = 0
        self.stop = threading.Event()

    def run(self) -> None:
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2, retries=0)
        c.connect()
        while not self.stop.is_set():
            try:
                rr = c.read_input_registers(0, count=30, device_id=1)
            except Exception as exc:
                self.bad.append(repr(exc))
                c.close()
                c.connect()
                continue
            if rr.isError():
                self.bad.append(str(rr))
            else:
                r = rr.registers
                # the AN5551 dual-plane theta/psi (21-22), not the slopes (1-2): a random SDO write
                # may legitimately change a slope offset (the report lists what changed)
                pitch, roll = s16(r[21]) / 100, s16(r[22]) / 100
                count = r[3] << 16 | r[4]
                if self.ref is None:  # the first answer, before the fuzzers start
                    self.ref = (pitch, roll)
                    assert abs(pitch - PITCH) < 0.5 and abs(roll - ROLL) < 0.5, self.ref  # the pose at all
                ok = (bool(r[0] & 1) and abs(pitch - self.ref[0]) < POSE_TOL_DEG
                      and abs(roll - self.ref[1]) < POSE_TOL_DEG and count >= self.count)
                self.count = count
                if ok:
                    self.good += 1
                else:
                    self.bad.append(f"wrong answer {r}")
            time.sleep(0.005)
        c.close()


def fuzz_modbus(port: int, frames: list[bytes]) -> int:
    """Send every frame (reconnecting when the server drops us); returns the reconnect count."""
    reconnects = 0
    s = socket.create_connection(("127.0.0.1", port))
    s.setblocking(False)
    for i, f in enumerate(frames):
        for _ in range(2):
            try:
                s.sendall(f)
                break
            except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                s.close()
                s = socket.create_connection(("127.0.0.1", port))
                s.setblocking(False)
                reconnects += 1
        try:
            while s.recv(65536):
                pass
        except BlockingIOError:
            pass
        except OSError:
            pass
        if i % 50 == 49:
            # a frame whose MBAP length lies leaves the server waiting for bytes: start a new stream
            s.close()
            s = socket.create_connection(("127.0.0.1", port))
            s.setblocking(False)
            time.sleep(0.002)
    s.close()
    return reconnects


async def fuzz_modbus_process(port: int, frames: list[bytes], tmp: Path) -> int:
    """`fuzz_modbus` in its own process: the attacker is outside the daemon (and not competing with
    its event loop for this process' GIL); returns the reconnect count."""
    data = tmp / "modbus-frames.bin"
    data.write_bytes(b"".join(len(f).to_bytes(2, "big") + f for f in frames))
    code = (f"import socket, time\n{inspect.getsource(fuzz_modbus)}\n"
            f"raw = open({str(data)!r}, 'rb').read()\nframes, i = [], 0\n"
            "while i < len(raw):\n    n = int.from_bytes(raw[i:i + 2], 'big')\n"
            "    frames.append(raw[i + 2:i + 2 + n])\n    i += 2 + n\n"
            f"print(fuzz_modbus({port}, frames))\n")
    proc = await asyncio.create_subprocess_exec(sys.executable, "-c", code, stdout=asyncio.subprocess.PIPE)
    out, _ = await asyncio.wait_for(proc.communicate(), 120.0)
    assert proc.returncode == 0
    return int(out.decode().strip())


def sdo_upload(bus: can.BusABC, index: int, sub: int, timeout: float = 1.0) -> bytes | None:
    bus.send(can.Message(arbitration_id=0x600 + NODE, is_extended_id=False,
                         data=bytes([0x40]) + index.to_bytes(2, "little") + bytes([sub, 0, 0, 0, 0])))
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        m = bus.recv(left)
        if m is not None and m.arbitration_id == 0x580 + NODE and m.data[1:4] == \
                index.to_bytes(2, "little") + bytes([sub]) and m.data[0] & 0xE0 == 0x40:
            return bytes(m.data)
    return None


def fuzz_sdo(channel: str, frames: list[bytes]) -> tuple[int, list[str]]:
    """Random SDO requests in bursts of 100; after each burst a clean upload of 1018h.1 must answer."""
    bus = can.Bus(interface="virtual", channel=channel)
    good, bad = 0, []
    try:
        ref = sdo_upload(bus, 0x1018, 1)
        assert ref is not None and ref[0] == 0x43, ref
        for i in range(0, len(frames), 100):
            for f in frames[i:i + 100]:
                bus.send(can.Message(arbitration_id=0x600 + NODE, is_extended_id=False, data=f))
            time.sleep(0.01)
            # end whatever transfer the burst left open (abort), then the well-behaved request
            bus.send(can.Message(arbitration_id=0x600 + NODE, is_extended_id=False,
                                 data=bytes([0x80, 0, 0, 0, 0, 0, 0, 0])))
            while bus.recv(0.0) is not None:
                pass
            got = sdo_upload(bus, 0x1018, 1)
            if got == ref:
                good += 1
            else:
                bad.append(f"burst {i // 100}: {got!r}")
    finally:
        bus.shutdown()
    return good, bad


@pytest.fixture
def channel() -> Any:
    ch = f"fuzz-{uuid.uuid4().hex[:8]}"
    yield ch
    assert can_bus.wait_closed("virtual", ch, 2.0)


async def test_fuzz_modbus_and_sdo_while_serving(tmp_path: Path, channel: str) -> None:
    port = free_port()
    cfg = loads_config(config_text(tmp_path, port, channel), "<fuzz>")
    d = Daemon(cfg, None, notifier=Notifier(env={}))
    task = asyncio.create_task(d.run(install_signals=False))
    good = GoodModbus(port)
    rng = random.Random(2026)
    mb, sdo = modbus_frames(rng, N_MODBUS), sdo_frames(rng, N_SDO)
    try:
        await asyncio.wait_for(d.ready.wait(), 10.0)
        await asyncio.sleep(0.5)  # the estimator's average settles (the checked pose)
        good.start()
        while good.ref is None and good.is_alive():
            await asyncio.sleep(0.01)
        t0 = time.monotonic()
        samples0 = d.stats.samples
        (reconnects, (sdo_good, sdo_bad)) = await asyncio.gather(
            fuzz_modbus_process(port, mb, tmp_path), asyncio.to_thread(fuzz_sdo, channel, sdo))
        elapsed = time.monotonic() - t0
        samples = d.stats.samples - samples0
        changed = sorted(d.commands.overrides)  # what random but valid SDO writes changed
        good.stop.set()
        await asyncio.to_thread(good.join, 5.0)
        assert not task.done(), "the daemon stopped"
        assert d.fault is None
    finally:
        good.stop.set()
        d.request_stop()
        rc = await asyncio.wait_for(task, 10.0)
    print(f"\nfuzz: {N_MODBUS} Modbus frames ({reconnects} reconnects), {N_SDO} SDO requests in "
          f"{elapsed:.1f} s; well-behaved Modbus {good.good} good / {len(good.bad)} bad, "
          f"SDO {sdo_good} good / {len(sdo_bad)} bad; {samples / elapsed:.0f} samples/s; "
          f"valid random writes changed {changed}")
    assert rc == 0
    # ~100/s at 5 ms + work on an idle machine; a loaded 2-core box (load 9 seen) gives ~30/s: at least
    # 10/s means the well-behaved client was served throughout, not starved by the fuzzer
    assert good.bad == [] and good.good > 10 * elapsed, (good.good, good.bad[:5])
    assert sdo_bad == [] and sdo_good == N_SDO // 100, sdo_bad[:5]
    # the sensor loop kept its pace: 104 Hz (20 % slack for a busy machine)
    assert samples > 0.8 * 104 * elapsed
