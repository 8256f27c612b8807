"""Modbus RTU slave on a serial port: silence framing (`rtu_framer`), broadcast, and a port that can
go away and come back.

- **Framing**: bytes are collected until the line is silent for t3.5 (3.5 characters; 1.75 ms above
  19200 bit/s), then split by CRC (`rtu_framer.split`). A stray byte costs only itself: the next
  request after it is answered.
- **Addressing**: a request for our address is answered; a broadcast (address 0) write (FC 06 / 16)
  is executed without a reply (Modbus over Serial Line 2.1); other broadcasts and other addresses get
  silence, as on a multi-drop line.
- **The port**: a missing port at start, or a port that disappears (USB adapter unplugged: read
  returns EOF or EIO), is reopened with backoff (`RETRY_S`) while TCP keeps serving; the loss and
  the return are each logged once, and `error` (the output's health) says which state it is in.
- The RTU line is one `live.Session`: its unlock is its own, and a reopened port starts locked.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import termios
import time
from collections.abc import Callable
from typing import Any

from gatewayd.outputs.modbus import pdu as P
from gatewayd.outputs.modbus import rtu_framer as F
from gatewayd.outputs.modbus.guard import LogLimiter
from gatewayd.outputs.modbus.live import LiveRegisters, Session
from gatewayd.outputs.modbus.settings import PARITY_CODE, ModbusRtuSettings

log = logging.getLogger("gatewayd.modbus")

RETRY_S = (0.5, 5.0)  # reopen backoff: first delay, doubling up to the second
BROADCAST = 0


class ModbusRtuServer:
    """The serial port, its reader, the request worker and the reopen loop."""

    def __init__(self, settings: ModbusRtuSettings, registers: LiveRegisters, limiter: LogLimiter,
                 objects: Callable[[], dict[int, bytes]], on_change: Callable[[], None]) -> None:
        self.settings = settings
        self.registers = registers
        self.limiter = limiter
        self.objects = objects
        self.on_change = on_change
        self.session = Session(f"modbus/rtu {settings.port}", f"modbus/rtu {settings.port}")
        self.silence_s = F.silence_s(settings.baudrate)
        self.error: str | None = None
        self.serial: Any = None
        self._fd = -1
        self._buf = bytearray()
        self._last_rx = 0.0
        self._pending_since: float | None = None
        self._timer: asyncio.TimerHandle | None = None
        self._out = bytearray()
        self._queue: asyncio.Queue[bytes] = asyncio.Queue()
        self._worker: asyncio.Task[None] | None = None
        self._retry: asyncio.Task[None] | None = None
        self._stopping = False
        self.frames = self.noise_bytes = self.answered = self.broadcasts = 0

    @property
    def is_open(self) -> bool:
        return self._fd >= 0

    async def start(self) -> None:
        """Open the port, or start retrying it (never raises for a port problem)."""
        self._worker = asyncio.create_task(self._work(), name="modbus-rtu-worker")
        if not self._open():
            log.error("%s; TCP keeps serving, retrying every %g-%g s", self.error, *RETRY_S)
            self._start_retry()

    async def stop(self) -> None:
        self._stopping = True
        for task in (self._retry, self._worker):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        self._retry = self._worker = None
        self._close()

    # --- the port ------------------------------------------------------------------------------

    def _open(self) -> bool:
        import serial

        r = self.settings
        try:
            ser = serial.Serial(r.port, r.baudrate, bytesize=8, parity=PARITY_CODE[r.parity],
                                stopbits=r.stop_bits, timeout=0, exclusive=True)
        except termios.error as exc:  # tcsetattr refused the line settings
            self.error = (f"outputs.modbus.rtu: cannot open serial port {r.port}: the port refused "
                          f"{r.baudrate} bit/s, parity {r.parity}, {r.stop_bits} stop bit(s) ({exc}); a pty "
                          "accepts parity none only")
        except (OSError, ValueError) as exc:  # serial.SerialException is an OSError
            why = str(exc).replace(f"could not open port {r.port}: ", "")
            self.error = (f"outputs.modbus.rtu: cannot open serial port {r.port} (missing, busy or no "
                          f"permission): {why}")
        else:
            try:
                if r.rs485 == "kernel":
                    self._set_rs485(ser)
            except OSError as exc:
                ser.close()
                self.error = f"outputs.modbus.rtu: {exc}"
            else:
                self.serial = ser
                self._fd = ser.fileno()
                self._buf.clear()
                self._out.clear()
                self._pending_since = None
                self.session.unlock_until = 0.0  # a new link starts locked
                asyncio.get_running_loop().add_reader(self._fd, self._readable)
                self.error = None
                log.info("modbus rtu: serving unit %d on %s, %d %s %d (frame end: %.2f ms silence)",
                         r.unit_id, r.port, r.baudrate, r.parity, r.stop_bits, self.silence_s * 1000)
                self.on_change()
                return True
        self.on_change()
        return False

    def _set_rs485(self, ser: Any) -> None:
        import serial.rs485

        r = self.settings
        try:
            ser.rs485_mode = serial.rs485.RS485Settings(
                rts_level_for_tx=r.rts_level_for_tx, rts_level_for_rx=not r.rts_level_for_tx,
                delay_before_tx=r.delay_before_tx_s or None, delay_before_rx=r.delay_before_rx_s or None)
        except (OSError, ValueError) as exc:
            raise OSError(f"rs485 = \"kernel\" not supported by this port (TIOCSRS485: {exc}); use "
                          "rs485 = \"off\" with an auto-direction transceiver") from None

    def _close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._fd >= 0:
            loop = asyncio.get_running_loop()
            loop.remove_reader(self._fd)
            loop.remove_writer(self._fd)
            self._fd = -1
        if self.serial is not None:
            with contextlib.suppress(Exception):
                self.serial.close()
            self.serial = None

    def _lost(self, why: str) -> None:
        self._close()
        if self._stopping:
            return
        self.error = f"outputs.modbus.rtu: serial port {self.settings.port} lost ({why}); reopening"
        log.warning("modbus rtu: serial port %s lost (%s); TCP keeps serving, reopening every %g-%g s",
                    self.settings.port, why, *RETRY_S)
        self.on_change()
        self._start_retry()

    def _start_retry(self) -> None:
        if self._retry is None or self._retry.done():
            self._retry = asyncio.create_task(self._reopen(), name="modbus-rtu-reopen")

    async def _reopen(self) -> None:
        delay, t0 = RETRY_S[0], time.monotonic()
        while True:
            await asyncio.sleep(delay)
            if self._open():
                log.info("modbus rtu: serial port %s open again after %.1f s", self.settings.port,
                         time.monotonic() - t0)
                return
            delay = min(delay * 2, RETRY_S[1])

    # --- receiving -----------------------------------------------------------------------------

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 512)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lost(exc.strerror or str(exc))
            return
        if not data:
            self._lost("end of file: adapter unplugged")
            return
        self._buf += data
        self._last_rx = time.monotonic()
        if self._timer is None:
            self._timer = asyncio.get_running_loop().call_later(self.silence_s, self._silence)

    def _silence(self) -> None:
        self._timer = None
        now = time.monotonic()
        wait = self._last_rx + self.silence_s - now
        if wait > 0:  # bytes came since the timer was set: the frame is not over yet
            self._timer = asyncio.get_running_loop().call_later(wait, self._silence)
            return
        final = (self._pending_since is not None and now - self._pending_since >= F.FRAGMENT_S) \
            or len(self._buf) > F.MAX_BUFFER
        frames, noise, tail = F.split(bytes(self._buf), final)
        self._buf = bytearray(tail)
        if tail:
            if self._pending_since is None:
                self._pending_since = now
            self._timer = asyncio.get_running_loop().call_later(F.FRAGMENT_S, self._silence)
        else:
            self._pending_since = None
        if noise:
            self.noise_bytes += noise
            self.limiter.note("noise bytes", self.session.peer, f"{noise} byte(s) of line noise or a "
                              "broken frame dropped")
        for frame in frames:
            self.frames += 1
            if frame[0] in (self.settings.unit_id, BROADCAST):
                self._queue.put_nowait(frame)

    async def _work(self) -> None:
        """One request at a time, in order (a master waits for each reply)."""
        while True:
            frame = await self._queue.get()
            unit, request = frame[0], frame[1:]
            if unit == BROADCAST:
                if request and request[0] in P.WRITE_FCS:
                    self.broadcasts += 1
                    await P.handle(request, self.registers, self.session, self.objects())
                continue  # a broadcast is never answered
            reply = await P.handle(request, self.registers, self.session, self.objects())
            self._send(F.with_crc(bytes((unit,)) + reply))
            self.answered += 1

    def _send(self, data: bytes) -> None:
        if self._fd < 0:
            return
        if self._out:
            self._out += data
            return
        try:
            n = os.write(self._fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._lost(exc.strerror or str(exc))
            return
        if n < len(data):
            self._out += data[n:]
            asyncio.get_running_loop().add_writer(self._fd, self._writable)

    def _writable(self) -> None:
        try:
            n = os.write(self._fd, bytes(self._out))
        except BlockingIOError:
            return
        except OSError as exc:
            self._lost(exc.strerror or str(exc))
            return
        del self._out[:n]
        if not self._out:
            asyncio.get_running_loop().remove_writer(self._fd)


__all__ = ["RETRY_S", "ModbusRtuServer"]
