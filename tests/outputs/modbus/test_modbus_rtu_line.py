"""Modbus RTU from outside the daemon's process, on a socat pty pair: silence framing (noise,
fragments, back-to-back frames), broadcast writes, the RTU line's own unlock, and the serial adapter
unplugged (the socat pair killed) and plugged back (recreated at the same path) while TCP serves.

The line is 19200 bit/s 8N2 (a pty ignores the rate; it is what sets t3.5 = 2.0 ms). Bounds: an
answer within 5 s; "no answer" means none within 0.5 s (the daemon answers in milliseconds); the
reopen within 15 s (backoff 0.5 s doubling to 5 s, plus start-up on a loaded box).
"""

from __future__ import annotations

import os
import select
import shutil
import socket
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gatewayd.outputs.modbus import map as M
from gatewayd.outputs.modbus.rtu_framer import crc_ok, with_crc
from tests.helpers import free_port
from tests.support.modbus import DaemonProc, config_text, transact

pytestmark = pytest.mark.skipif(shutil.which("socat") is None,
                                reason="socat not installed (.ci/run installs it)")

UNIT = 3
ANSWER_S = 5.0
SILENT_S = 0.5


class PtyPair:
    """socat's two linked ptys: the gateway's end and the master's end, killable and recreatable."""

    def __init__(self, tmp_path: Path) -> None:
        self.slave, self.master = str(tmp_path / "ttyS"), str(tmp_path / "ttyM")
        self.proc: subprocess.Popen[bytes] | None = None
        self.fd = -1
        self.plug()

    def plug(self) -> None:
        self.proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={self.slave}",
                                      f"pty,raw,echo=0,link={self.master}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 5.0
        while not (os.path.exists(self.slave) and os.path.exists(self.master)):
            assert time.monotonic() < end, "socat did not create the pty pair"
            time.sleep(0.01)
        self.fd = os.open(self.master, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)

    def unplug(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(5)
            self.proc = None

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def read_frame(self, timeout: float) -> bytes:
        """One reply: bytes until 50 ms of silence after the first (b"" if none within timeout)."""
        buf = b""
        end = time.monotonic() + timeout
        while True:
            wait = 0.05 if buf else end - time.monotonic()
            if wait <= 0:
                return buf
            r, _, _ = select.select([self.fd], [], [], wait)
            if not r:
                return buf
            buf += os.read(self.fd, 512)

    def request(self, unit: int, pdu: bytes) -> bytes:
        """Send one request, return the reply PDU (asserting its address and CRC)."""
        self.send(with_crc(bytes((unit,)) + pdu))
        reply = self.read_frame(ANSWER_S)
        assert reply, f"no answer to {pdu.hex()}"
        assert reply[0] == unit and crc_ok(reply), reply.hex()
        return reply[1:-2]


@pytest.fixture
def line(tmp_path: Path) -> Iterator[PtyPair]:
    pair = PtyPair(tmp_path)
    yield pair
    pair.unplug()


@pytest.fixture
def daemon(tmp_path: Path, line: PtyPair, request: pytest.FixtureRequest) -> Iterator[DaemonProc]:
    writes = bool(getattr(request, "param", False))
    port = free_port()
    text = config_text(tmp_path, port, writes=writes, window_s=30.0, extra=f"""
[outputs.modbus.rtu]
enabled = true
port = "{line.slave}"
baudrate = 19200
parity = "none"
stop_bits = 2
unit_id = {UNIT}
""")
    d = DaemonProc(tmp_path, text, port)
    try:
        d.wait_log("modbus rtu: serving unit 3")
        yield d
    finally:
        d.stop()


READ5 = bytes((4, 0, 0, 0, 5))


def test_one_stray_byte_costs_only_itself(line: PtyPair, daemon: DaemonProc) -> None:
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"
    line.send(b"\x03")  # one stray byte (our own address, even), then silence
    time.sleep(0.1)
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"  # answered at once, not 2 s later
    line.send(bytes(range(7, 200, 3)))  # a burst of noise
    time.sleep(0.1)
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"
    line.send(b"\x55")  # noise glued to the front of a request, no silence in between
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"


def test_fragments_and_back_to_back_frames(line: PtyPair, daemon: DaemonProc) -> None:
    frame = with_crc(bytes((UNIT,)) + READ5)
    line.send(frame[:3])  # a fragment, then far more than t3.5: dropped, as is its rest
    time.sleep(0.3)
    line.send(frame[3:])
    assert line.read_frame(SILENT_S) == b""
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"  # and the line is in step again
    line.send(frame[:4])  # a fragment whose rest follows without a pause: one frame
    line.send(frame[4:])
    reply = line.read_frame(ANSWER_S)
    assert reply[:3] == bytes((UNIT, 4, 10)) and crc_ok(reply)
    # back to back: a frame for another slave, then two for us, then a broken one, in one write
    other = with_crc(bytes((9,)) + READ5)
    second = with_crc(bytes((UNIT, 3, 0, 10, 0, 2)))
    broken = bytearray(with_crc(bytes((UNIT, 4, 0, 1, 0, 1))))
    broken[-1] ^= 0xFF
    line.send(other + frame + second + bytes(broken))
    replies = b""
    end = time.monotonic() + ANSWER_S
    while len(replies) < 15 + 9 and time.monotonic() < end:
        replies += line.read_frame(end - time.monotonic())
    assert replies[:15][:3] == bytes((UNIT, 4, 10)) and crc_ok(replies[:15])
    assert replies[15:24][:3] == bytes((UNIT, 3, 4)) and crc_ok(replies[15:24])
    assert line.read_frame(SILENT_S) == b""  # nothing for slave 9, nothing for the broken frame
    # exception responses over RTU are the spec's too
    assert line.request(UNIT, bytes((4, 0, 0, 0, 0))).hex() == "8403"
    assert line.request(UNIT, bytes((0x41,))).hex() == "c101"


@pytest.mark.parametrize("daemon", [True], indirect=True)
def test_broadcast_writes_and_the_lines_own_unlock(line: PtyPair, daemon: DaemonProc) -> None:
    with socket.create_connection(("127.0.0.1", daemon.port)) as tcp:
        # a TCP unlock does not open RTU
        assert transact(tcp, 1, 1, struct.pack(">BHH", 6, 0, M.UNLOCK_KEY)).hex() == "060000" + \
            f"{M.UNLOCK_KEY:04x}"
        assert line.request(UNIT, bytes((6, 0, 11, 0, 8))).hex() == "8601"
        # a broadcast unlock, then a broadcast write: executed, never answered
        line.send(with_crc(struct.pack(">BBHH", 0, 6, 0, M.UNLOCK_KEY)))
        assert line.read_frame(SILENT_S) == b""
        line.send(with_crc(bytes((0, 16, 0, 11, 0, 1, 2, 0, 7))))
        assert line.read_frame(SILENT_S) == b""
        assert line.request(UNIT, bytes((3, 0, 11, 0, 1))).hex() == "03020007"
        assert transact(tcp, 2, 1, bytes((3, 0, 11, 0, 1))).hex() == "03020007"  # the same config
        # a wrong key on TCP relocks TCP only: the RTU line keeps its window
        assert transact(tcp, 3, 1, struct.pack(">BHH", 6, 0, 1234)).hex() == "8603"
        assert line.request(UNIT, bytes((6, 0, 11, 0, 5))).hex() == "06000b0005"
        assert transact(tcp, 4, 1, bytes((6, 0, 11, 0, 9))).hex() == "8601"


def test_unplugged_adapter_is_reopened_while_tcp_serves(line: PtyPair, daemon: DaemonProc) -> None:
    assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"
    assert daemon.status()["outputs"]["modbus"] == "modbus ok"  # type: ignore[index]
    line.unplug()  # the USB adapter is pulled: the pty disappears
    daemon.wait_log("serial port", timeout=10.0)
    lost = daemon.wait_log(f"serial port {line.slave} lost")
    assert "TCP keeps serving" in lost[0]
    with socket.create_connection(("127.0.0.1", daemon.port)) as tcp:
        for i in range(5):  # TCP serves throughout
            assert transact(tcp, i, 1, READ5)[:2] == b"\x04\x0a"
            time.sleep(0.3)
        assert daemon.status()["outputs"]["modbus"] == "modbus ERROR"  # type: ignore[index]
        time.sleep(3.0)  # several failed reopen attempts: still one line for the loss
        line.plug()  # plugged back: the same path
        back = daemon.wait_log(f"serial port {line.slave} open again", timeout=15.0)
        assert len(back) == 1
        assert line.request(UNIT, READ5)[:2] == b"\x04\x0a"
        assert transact(tcp, 9, 1, READ5)[:2] == b"\x04\x0a"
    assert daemon.status()["outputs"]["modbus"] == "modbus ok"  # type: ignore[index]
    assert len([x for x in daemon.log if "lost" in x and "gatewayd.modbus" in x]) == 1
