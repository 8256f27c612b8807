"""Modbus TCP from outside the daemon's process: `python -m gatewayd run` in its own process, raw
sockets and the pymodbus client against it (issue 16 item 15-16, issue 21's Modbus findings).

Every bound here is generous for a loaded 2-core machine: answers are awaited for up to 5 s, and a
"closed at once" connection is one the server closes before it answers anything (EOF within 2 s).
"""

from __future__ import annotations

import contextlib
import os
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from gatewayd.outputs.modbus import map as M
from tests.helpers import free_port
from tests.support.modbus import ANSWER_S, DaemonProc, config_text, mbap, read_reply, transact


@pytest.fixture
def daemon_factory(tmp_path: Path) -> Iterator[object]:
    started: list[DaemonProc] = []

    def start(extra: str = "", writes: bool = False, **kw: object) -> DaemonProc:
        port = free_port()
        d = DaemonProc(tmp_path, config_text(tmp_path, port, writes=writes, extra=extra, **kw), port)
        started.append(d)
        return d

    yield start
    for d in started:
        d.stop()


def closed_at_once(s: socket.socket, timeout: float = 2.0) -> bool:
    """The server closed this connection without answering (EOF or RST within ``timeout``)."""
    s.settimeout(timeout)
    try:
        return s.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


def connect_from(host: str, port: int) -> socket.socket:
    """A client socket bound to a loopback source address (127.0.0.0/8 is all loopback on Linux)."""
    s = socket.socket()
    s.bind((host, 0))
    s.settimeout(ANSWER_S)
    s.connect(("127.0.0.1", port))
    return s


# --- item 15: exception responses -----------------------------------------------------------------


def test_exception_responses_follow_the_spec(daemon_factory: object) -> None:
    d = daemon_factory()  # type: ignore[operator]
    with socket.create_connection(("127.0.0.1", d.port)) as s:
        cases = [
            (bytes((4, 0, 0, 0, 0)), "8403"),  # FC 04 quantity 0: 03 illegal data value
            (bytes((4, 0, 0, 0, 126)), "8403"),  # quantity 126 > 125
            (bytes((0x41,)), "c101"),  # an unknown function: the code with bit 7, 01
            (bytes((0x41, 1, 2, 3)), "c101"),
            (bytes((3, 0, 0, 0, 0)), "8303"),
            (struct.pack(">BHH", 4, M.INPUT_SIZE - 1, 2), "8402"),  # past the end: 02
            (bytes((1, 0, 0, 0, 1)), "8101"),  # coils: not supported
            (bytes((4, 0, 0)), "8403"),  # a truncated request
            (bytes.fromhex("10000a0002030001"), "9003"),  # FC 16 byte count 3 for 2 registers
            (bytes((6, 0, 11, 0, 8)), "8601"),  # writes disabled: 01
        ]
        for i, (pdu, expected) in enumerate(cases):
            assert transact(s, i + 1, 1, pdu).hex() == expected, pdu.hex()
        # and a good request on the same connection still gets its registers
        reply = transact(s, 99, 1, bytes((4, 0, 0, 0, 5)))
        assert reply[:2] == b"\x04\x0a" and len(reply) == 12


def test_device_identification_stream_restarts_at_object_0(daemon_factory: object) -> None:
    d = daemon_factory()  # type: ignore[operator]

    def objects(reply: bytes) -> dict[int, bytes]:
        assert reply[:2] == b"\x2b\x0e", reply.hex()
        n, out, i = reply[6], {}, 7
        for _ in range(n):
            out[reply[i]] = reply[i + 2:i + 2 + reply[i + 1]]
            i += 2 + reply[i + 1]
        assert i == len(reply)
        return out

    with socket.create_connection(("127.0.0.1", d.port)) as s:
        basic = objects(transact(s, 1, 1, bytes((0x2B, 0x0E, 1, 5))))  # 5 is not a basic object: from 0
        assert sorted(basic) == [0, 1, 2] and basic[0] == b"gatewayd"
        regular = objects(transact(s, 2, 1, bytes((0x2B, 0x0E, 2, 5))))  # 5 is regular: 5 and 6
        assert sorted(regular) == [5, 6] and regular[5] == b"IIS2ICLX"
        restart = objects(transact(s, 3, 1, bytes((0x2B, 0x0E, 2, 0x42))))  # no object 0x42: from 0
        assert sorted(restart) == list(range(7))
        one = objects(transact(s, 4, 1, bytes((0x2B, 0x0E, 4, 1))))
        assert one == {1: b"gatewayd-iis2iclx"}
        assert transact(s, 5, 1, bytes((0x2B, 0x0E, 4, 0x42))).hex() == "ab02"  # individual: 02
        assert transact(s, 6, 1, bytes((0x2B, 0x0E, 7, 0))).hex() == "ab03"  # read device id code 7
        assert transact(s, 7, 1, bytes((0x2B, 0x0D, 0, 0))).hex() == "ab01"  # CANopen MEI: not here


# --- issue 21: pipelining, per-connection unlock, caps, logs -----------------------------------------


def test_pipelined_requests_are_all_answered_in_order(daemon_factory: object) -> None:
    d = daemon_factory()  # type: ignore[operator]
    requests = [(1000 + i, bytes((4, 0, 0, 0, 5)) if i % 3 else bytes((3, 0, 10, 0, 4))) for i in range(9)]
    requests.append((1009, bytes((4, 0, 0, 0, 0))))  # an exception answer keeps its place too
    with socket.create_connection(("127.0.0.1", d.port)) as s:
        s.sendall(b"".join(mbap(tid, 1, pdu) for tid, pdu in requests))  # one send, ten frames
        s.settimeout(ANSWER_S)
        replies = [read_reply(s) for _ in requests]
    assert [tid for tid, _, _ in replies] == [tid for tid, _ in requests]
    for (_, pdu), (_, _, reply) in zip(requests, replies, strict=True):
        if pdu[-1] == 0:
            assert reply.hex() == "8403"
        else:
            assert reply[0] == pdu[0] and reply[1] == 2 * pdu[-1]


async def test_unlock_belongs_to_the_connection_that_made_it(daemon_factory: object) -> None:
    d = daemon_factory(writes=True, window_s=30.0)  # type: ignore[operator]
    a = AsyncModbusTcpClient("127.0.0.1", port=d.port, timeout=ANSWER_S, retries=0)
    b = AsyncModbusTcpClient("127.0.0.1", port=d.port, timeout=ANSWER_S, retries=0)
    assert await a.connect() and await b.connect()
    try:
        assert not (await a.write_register(0, M.UNLOCK_KEY, device_id=1)).isError()
        rr = await b.write_register(11, 8, device_id=1)  # B never unlocked: wrong state, 01
        assert rr.isError() and rr.exception_code == 1
        assert not (await a.write_register(11, 4, device_id=1)).isError()
        rr = await b.write_register(0, 1234, device_id=1)  # a wrong key on B locks B only
        assert rr.isError() and rr.exception_code == 3
        assert not (await a.write_register(11, 6, device_id=1)).isError()
        ia = (await a.read_input_registers(0, count=20, device_id=1)).registers
        ib = (await b.read_input_registers(0, count=20, device_id=1)).registers
        assert ia[0] & (1 << 10) and 25 <= ia[19] <= 30 and ia[18] == 0  # A: open, its last write ok
        assert not ib[0] & (1 << 10) and ib[19] == 0 and ib[18] == 3  # B: locked, its wrong key
        assert (await b.read_holding_registers(0, count=1, device_id=1)).registers == [0]
        assert (await b.read_holding_registers(11, count=1, device_id=1)).registers == [6]  # A's value
    finally:
        a.close()
        b.close()
    c = AsyncModbusTcpClient("127.0.0.1", port=d.port, timeout=ANSWER_S, retries=0)
    assert await c.connect()
    try:  # a new connection starts locked even while A's window would still be open
        rr = await c.write_register(11, 2, device_id=1)
        assert rr.isError() and rr.exception_code == 1
    finally:
        c.close()


def test_connection_caps_eviction_and_idle_timeout(daemon_factory: object) -> None:
    extra = "max_connections = 12\nmax_connections_per_peer = 4\nidle_timeout_s = 6.0\n"
    d = daemon_factory(extra=extra)  # type: ignore[operator]
    held: list[socket.socket] = []
    try:
        for host in ("127.0.0.3", "127.0.0.4", "127.0.0.5"):  # the total cap (12) is reached
            held += [connect_from(host, d.port) for _ in range(4)]
        for i, s in enumerate(held):
            assert transact(s, i, 1, bytes((4, 0, 0, 0, 1)))[0] == 4  # all served, none idle now
        late = connect_from("127.0.0.6", d.port)  # at the cap, nobody idle 2 s: closed at once
        assert closed_at_once(late)
        late.close()
        time.sleep(2.5)  # now every one has been idle > 2 s: a newcomer replaces the idlest
        with connect_from("127.0.0.1", d.port) as good:
            assert transact(good, 8, 1, bytes((4, 0, 0, 0, 5)))[:2] == b"\x04\x0a"
        t0 = time.monotonic()  # idle timeout (6 s): every held connection is closed by the server
        for s in held:
            with contextlib.suppress(ConnectionResetError):
                s.settimeout(max(0.1, 6.0 + 4.0 - (time.monotonic() - t0)))
                assert s.recv(1) == b"", "an idle connection was not closed"
        for s in held:
            s.close()
        held = [connect_from("127.0.0.2", d.port) for _ in range(40)]  # 40 from one peer: 4 served
        time.sleep(0.5)
        served = [s for s in held if not closed_at_once(s, 0.05)]
        assert len(served) == 4, len(served)
        for i, s in enumerate(served):
            assert transact(s, i, 1, bytes((4, 0, 0, 0, 1)))[0] == 4
    finally:
        for s in held:
            s.close()
    lines = [line for line in d.log if "gatewayd.modbus" in line and "connection" in line]
    assert any("refused" in line for line in lines) and any("idle" in line for line in lines)
    # 37 refusals, 1 eviction and 11 idle closes from 6 peers: a few lines per kind and peer at most
    assert len(lines) <= 20, "\n".join(lines)


def test_many_idle_connections_do_not_lock_out_a_client(daemon_factory: object) -> None:
    d = daemon_factory()  # type: ignore[operator]  (defaults: 32 total, 8 per peer, 60 s idle)
    held: list[socket.socket] = []
    try:
        for i in range(300):  # 300 idle sockets from 30 addresses, far beyond the caps
            held.append(connect_from(f"127.0.1.{i % 30 + 1}", d.port))
        time.sleep(2.5)
        t0 = time.monotonic()
        for n in range(5):
            with connect_from("127.0.0.1", d.port) as s:
                assert transact(s, n, 1, bytes((4, 0, 0, 0, 5)))[:2] == b"\x04\x0a"
        assert time.monotonic() - t0 < 5 * ANSWER_S
        assert d.status()["ready"] is True  # `gatewayd status` still answers
    finally:
        for s in held:
            s.close()


def test_refused_writes_and_bad_frames_are_logged_aggregated(daemon_factory: object) -> None:
    d = daemon_factory()  # type: ignore[operator]  (writes disabled: every write is refused)
    n = 2000
    with socket.create_connection(("127.0.0.1", d.port)) as s:
        s.settimeout(ANSWER_S)
        for chunk in range(0, n, 200):
            s.sendall(b"".join(mbap(i, 1, bytes((6, 0, 11, 0, 8))) for i in range(chunk, chunk + 200)))
            for _ in range(200):
                assert read_reply(s)[2].hex() == "8601"
        bad = b"".join(struct.pack(">HHHB", i, 7, 6, 1) + bytes((4, 0, 0, 0, 1)) for i in range(300))
        s.sendall(bad)  # protocol id 7: not Modbus, dropped without an answer
        assert transact(s, 5000, 1, bytes((4, 0, 0, 0, 1)))[0] == 4  # the stream is still in step
    summary = d.wait_log("more refused writes from modbus/tcp 127.0.0.1", timeout=15.0)
    assert int(summary[0].split(" more refused writes")[0].split()[-1]) == n - 1
    d.wait_log("more bad MBAP frames from modbus/tcp 127.0.0.1", timeout=15.0)
    refused = [line for line in d.log if "gatewayd.modbus" in line and "refused" in line]
    bad_lines = [line for line in d.log if "gatewayd.modbus" in line and "MBAP" in line]
    assert len(refused) <= 3 and len(bad_lines) <= 3, "\n".join(refused + bad_lines)
    assert not any("ERROR" in line and "pymodbus" in line for line in d.log)


async def test_register_image_is_encoded_once_per_snapshot(tmp_path: Path) -> None:
    """Reads slice the image of the newest snapshot: 800 requests cost no encoding of their own."""
    from tests.helpers import stop_daemon
    from tests.support.modbus import connect, start_daemon, wait_serving

    port = free_port()
    d, task = await start_daemon(config_text(tmp_path, port))
    try:
        out = await wait_serving(d)
        c = await connect(port)
        enc0, pub0 = out.registers.encodings, out.health().published
        for _ in range(400):
            assert not (await c.read_input_registers(0, count=104, device_id=1)).isError()
            assert not (await c.read_input_registers(100, count=4, device_id=1)).isError()
        encodings = out.registers.encodings - enc0
        published = out.health().published - pub0
        c.close()
        # at most one encoding per published snapshot (+1: a publish racing the counters), none per
        # request: 800 requests over fewer snapshots
        assert encodings <= published + 1 and encodings < 800, (encodings, published)
        assert out.registers.reads >= 800
    finally:
        await stop_daemon(d, task)


def test_the_server_does_not_import_pymodbus_server() -> None:
    """The server is gatewayd's own: pymodbus' per-frame server log lines cannot appear."""
    code = ("import sys, gatewayd.outputs.modbus.server; "
            "sys.exit(any(m.startswith('pymodbus.server') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], env=dict(os.environ)).returncode == 0
