"""Modbus TCP server (Modbus Messaging on TCP/IP Implementation Guide V1.0b): MBAP framing, pipelined
requests, connection caps and the idle timeout. The function codes are `pdu.handle`'s.

- **Pipelining**: a client may send several requests without waiting; they are read from the
  stream one MBAP frame at a time and answered in order, each with its transaction id.
- **Framing errors**: a length field outside 2..254 loses the frame boundary, so the connection is
  closed; a frame with a protocol id other than 0 is not Modbus and is dropped (no answer). Both are
  logged through the `LogLimiter` (aggregated per peer).
- **Unit ids**: the configured unit id and 0/255 (the "direct" ids of a Modbus/TCP server) are
  answered; another id gets exception 0x0B (gateway target failed to respond).
- **Caps** (`guard.ConnectionGate`): total and per-peer connection limits, the idle timeout; each
  connection is one `live.Session` (its own write window).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time
from collections.abc import Callable

from gatewayd.outputs.modbus import pdu as P
from gatewayd.outputs.modbus.guard import Connection, ConnectionGate, LogLimiter
from gatewayd.outputs.modbus.live import LiveRegisters, Session
from gatewayd.outputs.modbus.settings import ModbusTcpSettings

log = logging.getLogger("gatewayd.modbus")

DIRECT_IDS = (0, 255)  # Modbus Messaging on TCP/IP: the unit id is not used by a direct server
WRITE_BUFFER_MAX = 64 * 1024  # a client that sends but does not read is waited for, then closed


class ModbusTcpServer:
    """One listening socket; one task per connection."""

    def __init__(self, settings: ModbusTcpSettings, registers: LiveRegisters, limiter: LogLimiter,
                 objects: Callable[[], dict[int, bytes]]) -> None:
        self.settings = settings
        self.registers = registers
        self.limiter = limiter
        self.objects = objects
        self.units = frozenset((settings.unit_id, *DIRECT_IDS))
        self.gate = ConnectionGate(settings.max_connections, settings.max_connections_per_peer,
                                   settings.idle_timeout_s, limiter)
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self.requests = 0

    @property
    def port(self) -> int | None:
        if self._server is None or not self._server.sockets:
            return None
        return int(self._server.sockets[0].getsockname()[1])

    async def start(self) -> None:
        t = self.settings
        try:
            self._server = await asyncio.start_server(self._accept, t.host, t.port, reuse_address=True,
                                                      backlog=128)
        except OSError as exc:
            raise OSError(f"outputs.modbus.tcp: cannot listen on {t.host}:{t.port} ({exc.strerror or exc}: "
                          "address in use, or port < 1024 without privileges)") from None
        self.gate.start()

    async def stop(self) -> None:
        await self.gate.stop()
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):
            with contextlib.suppress(Exception):
                w.close()  # close, not abort: a reply already written still goes out
        for task in list(self._tasks):
            task.cancel()
        for task in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
        self._server = None

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peername = writer.get_extra_info("peername") or ("?", 0)
        host, port = str(peername[0]), int(peername[1])
        conn = self.gate.admit(f"modbus/tcp {host}", writer.transport.abort)
        if conn is None:
            writer.transport.abort()  # refused: closed at once, nothing read
            return
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self._writers.add(writer)
        session = Session(f"modbus/tcp {host}:{port}", conn.peer)
        try:
            await self._serve(reader, writer, conn, session)
        except (ConnectionError, asyncio.IncompleteReadError, TimeoutError):
            pass  # the peer went away (or stalled): only its own connection ends
        except asyncio.CancelledError:
            pass  # `stop`: ending normally keeps asyncio's stream callback from logging the cancel
        finally:
            self.gate.drop(conn)
            self._tasks.discard(task)
            self._writers.discard(writer)
            writer.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, conn: Connection,
                     session: Session) -> None:
        while True:
            header = await reader.readexactly(7)
            tid, pid, length, unit = struct.unpack(">HHHB", header)
            if not 2 <= length <= 254:
                self.limiter.note("bad MBAP frames", conn.peer, f"MBAP length {length} (expected 2-254): "
                                  "frame boundary lost, connection closed")
                return
            body = await reader.readexactly(length - 1)
            conn.last_activity = time.monotonic()
            if pid != 0:
                self.limiter.note("bad MBAP frames", conn.peer, f"MBAP protocol id {pid} (Modbus is 0): "
                                  "frame dropped")
                continue
            self.requests += 1
            if unit not in self.units:
                reply = P.exception(body[0], P.Exc.GATEWAY_NO_RESPONSE)
            else:
                conn.busy = True
                try:
                    reply = await P.handle(body, self.registers, session, self.objects())
                finally:
                    conn.busy = False
                    conn.last_activity = time.monotonic()
            writer.write(struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply)
            if writer.transport.get_write_buffer_size() > WRITE_BUFFER_MAX:
                await asyncio.wait_for(writer.drain(), self.settings.idle_timeout_s)


__all__ = ["DIRECT_IDS", "ModbusTcpServer"]
