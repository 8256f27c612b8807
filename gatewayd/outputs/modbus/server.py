"""Modbus TCP and RTU servers on one live datastore (pymodbus 3.16).

pymodbus 3.16 replaced its datastore: the old datablock hooks (``validate``/``getValues``/``setValues``
of a subclassed block) are never called, and its ``SimDevice`` copies values. The supported way to
serve live values is a `ModbusServerContext` subclass that implements ``async_getValues`` /
``async_setValues`` / ``device_ids`` itself (with ``old_simulator = True``): the server then calls it
directly for every request. `LiveDatastore` is that subclass, one per transport (each has its own
unit id), and all of them read the one `LiveRegisters` of the output:

- **Reads** are served from a snapshot of the whole input table encoded from one `TiltResult`
  (`map.encode_inputs`), rebuilt lazily when a read finds a newer result; a request slices one
  snapshot, so a block read never mixes two samples.
- **Writes** go through the command layer (`Gateway.set_config`, validated exactly like the config
  file), named commands and save/restore; `CommandErrorKind` becomes the Modbus exception code.
- **Unit ids**: TCP answers its unit id and 0/255 (the Modbus/TCP "direct" ids) and sends exception
  0x0B for another; RTU drops a request for another address before it is handled (silence, as on a
  multi-drop line), including functions that never reach the datastore (FC 43).
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import math
import termios
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusServerContext
from pymodbus.framer import FramerType
from pymodbus.pdu import ModbusPDU
from pymodbus.pdu.device import ModbusDeviceIdentification
from pymodbus.server import ModbusSerialServer, ModbusTcpServer

from gatewayd import __version__
from gatewayd.codes import RESTORE, SAVE
from gatewayd.commands import CommandError, CommandErrorKind
from gatewayd.estimators.result import TiltResult
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.outputs.modbus import map as M
from gatewayd.outputs.modbus.settings import PARITY_CODE, ModbusSettings

if TYPE_CHECKING:
    from gatewayd.commands import Gateway
    from gatewayd.outputs.base import GatewayStatus

log = logging.getLogger("gatewayd.modbus")

READ_FCS = {4: M.INPUT, 3: M.HOLDING, 23: M.HOLDING}
WRITE_FCS = (6, 16, 23)
TCP_DIRECT_IDS = (0, 255)  # Modbus Messaging on TCP/IP: the unit id is not used by a direct server
RTU_RETRY_S = (1.0, 30.0)  # a missing serial adapter is retried with this backoff (TCP keeps serving)

ERROR_CODE = {
    CommandErrorKind.INVALID_VALUE: ExcCodes.ILLEGAL_VALUE,
    CommandErrorKind.UNKNOWN: ExcCodes.ILLEGAL_ADDRESS,
    CommandErrorKind.DENIED: ExcCodes.DEVICE_FAILURE,
    CommandErrorKind.FAILED: ExcCodes.DEVICE_FAILURE,
}

# What a FC 06 reply echoes: the value just written (a command register reads 0 afterwards, but the
# reply must repeat the request). One request is one task, so a context variable is per request.
_ECHO: contextvars.ContextVar[tuple[int, list[int]] | None] = contextvars.ContextVar("modbus_echo",
                                                                                        default=None)


class LiveRegisters:
    """The live map of one output: the newest result, the write window, reads and validated writes."""

    def __init__(self, settings: ModbusSettings, gateway: Callable[[], Gateway | None]) -> None:
        self.settings = settings
        self._gateway = gateway
        self.result: TiltResult | None = None
        self._seq = 0  # bumped by every published snapshot
        self._unlock_until = 0.0
        self.last_write_code = 0
        self._status: GatewayStatus | None = None
        self._key: tuple[Any, ...] | None = None
        self._snapshot: list[int] = []
        self.reads = 0
        self.writes = 0

    # --- the data side -----------------------------------------------------------------------------

    def publish(self, snapshot: Snapshot) -> None:
        """The daemon's push: the result and the status (staleness included) the registers show."""
        self.result = snapshot.result
        self._status = snapshot.status
        self._seq += 1

    def frame(self, now: float | None = None) -> M.Frame:
        now = time.monotonic() if now is None else now
        gw = self._gateway()
        status = self._status
        remaining = max(0.0, self._unlock_until - now)
        return M.Frame(result=self.result, status=status, config=gw.config() if gw else None,
                       stale=status is not None and status.stale, unlocked=remaining > 0,
                       unlock_remaining_s=remaining, last_write_code=self.last_write_code)

    def inputs(self) -> list[int]:
        """The whole input table from one result (cached until something it shows changes)."""
        now = time.monotonic()
        remaining = max(0.0, self._unlock_until - now)
        key = (self._seq, math.ceil(remaining), self.last_write_code, self.settings.word_order)
        if key != self._key:
            self._snapshot = M.encode_inputs(self.frame(now), self.settings.word_order)
            self._key = key
        return self._snapshot

    # --- the protocol side ---------------------------------------------------------------------

    def read(self, fc: int, address: int, count: int) -> list[int] | ExcCodes:
        if fc == 6:  # the reply to a single write echoes the request
            echo = _ECHO.get()
            if echo is not None and echo[0] == address:
                return echo[1]
            fc = 3
        table = READ_FCS.get(fc)
        if table is None:
            return ExcCodes.ILLEGAL_FUNCTION  # coils and discrete inputs: this device has none
        size = M.INPUT_SIZE if table == M.INPUT else M.HOLDING_SIZE
        if count < 1 or address < 0 or address + count > size:
            return ExcCodes.ILLEGAL_ADDRESS
        self.reads += 1
        if table == M.INPUT:
            regs = self.inputs()
        else:
            regs = M.encode_holdings(self.frame(), self.settings.word_order)
        return regs[address:address + count]

    async def write(self, fc: int, address: int, values: Sequence[int], source: str) -> ExcCodes | None:
        code = await self._write(fc, address, list(values), source)
        self.last_write_code = int(code) if code is not None else 0
        self.writes += 1
        if code is None and fc == 6:
            _ECHO.set((address, list(values)))
        return code

    async def _write(self, fc: int, address: int, values: list[int], source: str) -> ExcCodes | None:
        if fc not in WRITE_FCS:
            return ExcCodes.ILLEGAL_FUNCTION
        if not self.settings.writes_enabled:
            log.info("%s: write to holding %d refused: writes are disabled (outputs.modbus.writes_enabled)",
                     source, address)
            return ExcCodes.ILLEGAL_FUNCTION
        if not values or address < 0 or address + len(values) > M.HOLDING_SIZE:
            return ExcCodes.ILLEGAL_ADDRESS
        items: list[tuple[M.Register, list[int]]] = []
        a = address
        while a < address + len(values):
            reg = M.HOLDING_AT.get(a)
            if reg is None or not reg.writable or reg.address != a or a + reg.width > address + len(values):
                log.info("%s: holding register %d is not writable", source, a)
                return ExcCodes.ILLEGAL_ADDRESS
            items.append((reg, values[a - address:a - address + reg.width]))
            a += reg.width
        now = time.monotonic()
        if items[0][0].action == "unlock":
            (_, words), items = items[0], items[1:]
            if words[0] != M.UNLOCK_KEY:
                self._unlock_until = 0.0
                log.info("%s: wrong unlock key %d: writes locked", source, words[0])
                return ExcCodes.ILLEGAL_VALUE
            self._unlock_until = now + self.settings.unlock_window_s
            log.info("%s: writes unlocked for %g s", source, self.settings.unlock_window_s)
            if not items:
                return None
        if now >= self._unlock_until:
            log.info("%s: write to holding %d refused: locked (write 0x%04X to holding 0 first)", source,
                     address, M.UNLOCK_KEY)
            return ExcCodes.DEVICE_FAILURE
        gw = self._gateway()
        if gw is None:
            return ExcCodes.DEVICE_FAILURE
        changes: dict[str, Any] = {}
        actions: list[tuple[M.Register, Any]] = []
        try:
            for reg, words in items:
                value = M.decode_write(reg, words, self.settings.word_order)
                if reg.key:
                    changes[reg.key] = value
                else:
                    actions.append((reg, value))
            for reg, value in actions:
                if reg.action == "command" and value not in M.COMMANDS:
                    raise M.DecodeError(f"holding register 1 (command) = {value}: expected one of "
                                        + ", ".join(str(c) for c in M.COMMANDS))
        except M.DecodeError as exc:
            log.info("%s: %s", source, exc)
            return ExcCodes.ILLEGAL_VALUE
        try:
            if changes:
                await gw.set_config(changes, source=source)
            for reg, value in actions:
                await self._action(gw, reg, value, source)
        except CommandError as exc:
            log.info("%s: write to holding %d refused: %s", source, address, exc)
            return ERROR_CODE[exc.kind]
        return None

    async def _action(self, gw: Gateway, reg: M.Register, value: Any, source: str) -> None:
        if reg.action.startswith("preset:"):
            await gw.command("preset", {"axis": reg.action.partition(":")[2], "value_deg": float(value)},
                             source=source)
            return
        command = M.COMMANDS[value]  # the Modbus column of the one protocol command table (gatewayd.codes)
        if command.command == SAVE:
            await gw.save_parameters(source=source)
        elif command.command == RESTORE:
            await gw.restore_parameters(source=source)
        else:
            await gw.command(command.command, dict(command.args), source=source)


class LiveDatastore(ModbusServerContext):
    """The pymodbus 3.16 "custom context": the server calls these methods directly, per request.

    ``super().__init__`` is deliberately not called (it would build a copying SimCore);
    ``old_simulator = True`` with no ``simdevices`` makes the server use this object as it is.
    """

    def __init__(self, registers: LiveRegisters, unit_ids: Sequence[int], source: str) -> None:
        self.old_simulator = True
        self.simdevices = []
        self.registers = registers
        self.unit_ids = frozenset(unit_ids)
        self.source = source

    def device_ids(self) -> list[int]:
        return sorted(self.unit_ids)

    async def async_getValues(self, device_id: int, func_code: int, address: int, count: int = 1
                              ) -> list[int] | list[bool] | ExcCodes:
        if device_id not in self.unit_ids:
            # 0x0B "gateway target failed to respond", without pymodbus' error log line per request
            return ExcCodes.GATEWAY_NO_RESPONSE
        return self.registers.read(func_code, address, count)

    async def async_setValues(self, device_id: int, func_code: int, address: int,
                              values: Sequence[int] | Sequence[bool]) -> ExcCodes | None:
        if device_id not in self.unit_ids:
            return ExcCodes.GATEWAY_NO_RESPONSE
        if func_code in (5, 15):
            return ExcCodes.ILLEGAL_FUNCTION
        return await self.registers.write(func_code, address, [int(v) for v in values], self.source)


def identity(config: Any) -> ModbusDeviceIdentification:
    chip = config.sensor.chip if config is not None else "unknown"
    gw_id = config.gateway.id if config is not None else ""
    return ModbusDeviceIdentification(info_name={
        "VendorName": "gatewayd", "ProductCode": f"gatewayd-{chip}", "MajorMinorRevision": __version__,
        "VendorUrl": "https://github.com/gatewayd", "ProductName": "gatewayd tilt gateway",
        "ModelName": chip.upper(), "UserApplicationName": gw_id})


class ModbusOutput(Output):
    """``[outputs.modbus]``: TCP and RTU servers at once on one `LiveRegisters`."""

    name = "modbus"

    def __init__(self, settings: ModbusSettings) -> None:
        super().__init__()
        self.settings = settings
        self.registers = LiveRegisters(settings, lambda: self.gateway)
        self.tcp: ModbusTcpServer | None = None
        self.rtu: ModbusSerialServer | None = None
        self._rtu_task: asyncio.Task[None] | None = None
        self._errors: dict[str, str] = {}

    @property
    def tcp_port(self) -> int | None:
        """The bound port (useful with port 0 in tests)."""
        if self.tcp is None or self.tcp.transport is None:
            return None
        return int(self.tcp.transport.sockets[0].getsockname()[1])  # type: ignore[attr-defined]

    async def start(self) -> None:
        try:
            await self._start()
        except BaseException:
            await self.stop()  # a half-started output must not keep its port (the daemon retries start)
            raise

    async def _start(self) -> None:
        cfg = self.gateway.config() if self.gateway is not None else None
        if self.last_snapshot is not None:
            self.registers.publish(self.last_snapshot)  # rebuilt by a settings write: serves at once
        ident = identity(cfg)
        t = self.settings.tcp
        if t.enabled:
            ctx = LiveDatastore(self.registers, (t.unit_id, *TCP_DIRECT_IDS), "modbus/tcp")
            server = ModbusTcpServer(ctx, address=(t.host, t.port), identity=ident)
            try:
                await server.serve_forever(background=True)
            except RuntimeError:
                with contextlib.suppress(Exception):
                    await server.shutdown()
                raise OSError(f"outputs.modbus.tcp: cannot listen on {t.host}:{t.port} (address in use, "
                              "or port < 1024 without privileges)") from None
            self.tcp = server
            log.info("modbus tcp: serving unit %d on %s:%s", t.unit_id, t.host, self.tcp_port)
        if self.settings.rtu.enabled and not await self._start_rtu(ident):
            self._rtu_task = asyncio.create_task(self._retry_rtu(ident), name="modbus-rtu-retry")
        self._update_health()

    async def _start_rtu(self, ident: ModbusDeviceIdentification) -> bool:
        r = self.settings.rtu
        unit = r.unit_id

        def only_our_unit(sending: bool, pdu: ModbusPDU) -> ModbusPDU:
            # returning None drops a request before it is handled: no reply at all (multi-drop line)
            return pdu if sending or pdu.dev_id == unit else None  # type: ignore[return-value]

        ctx = LiveDatastore(self.registers, (unit,), "modbus/rtu")
        server = ModbusSerialServer(ctx, framer=FramerType.RTU, port=r.port, baudrate=r.baudrate,
                                    parity=PARITY_CODE[r.parity], stopbits=r.stop_bits, bytesize=8,
                                    identity=ident, ignore_missing_devices=True, trace_pdu=only_our_unit)
        try:
            await server.serve_forever(background=True)
            if r.rs485 == "kernel":
                self._set_rs485(server)
        except (RuntimeError, OSError, ValueError, termios.error) as exc:
            with contextlib.suppress(Exception):
                await server.shutdown()
            if isinstance(exc, RuntimeError):
                why = " (missing, busy or no permission)"
            elif isinstance(exc, termios.error):  # tcsetattr refused the line settings
                why = (f": the port refused {r.baudrate} bit/s, parity {r.parity}, {r.stop_bits} stop bit(s) "
                       f"({exc}); a pty accepts parity none only")
            else:
                why = f": {exc}"
            self._errors["rtu"] = f"outputs.modbus.rtu: cannot open serial port {r.port}{why}"
            self._update_health()
            return False
        self.rtu = server
        self._errors.pop("rtu", None)
        log.info("modbus rtu: serving unit %d on %s, %d %s %d", unit, r.port, r.baudrate, r.parity,
                 r.stop_bits)
        self._update_health()
        return True

    def _set_rs485(self, server: ModbusSerialServer) -> None:
        import serial.rs485

        r = self.settings.rtu
        ser = server.transport.sync_serial  # type: ignore[union-attr]
        try:
            ser.rs485_mode = serial.rs485.RS485Settings(
                rts_level_for_tx=r.rts_level_for_tx, rts_level_for_rx=not r.rts_level_for_tx,
                delay_before_tx=r.delay_before_tx_s or None, delay_before_rx=r.delay_before_rx_s or None)
        except (OSError, ValueError) as exc:
            raise OSError(f"rs485 = \"kernel\" not supported by this port (TIOCSRS485: {exc}); use "
                          "rs485 = \"off\" with an auto-direction transceiver") from None

    async def _retry_rtu(self, ident: ModbusDeviceIdentification) -> None:
        delay = RTU_RETRY_S[0]
        log.error("%s; TCP keeps serving, retrying every %g-%g s", self._errors.get("rtu"), *RTU_RETRY_S)
        while True:
            await asyncio.sleep(delay)
            if await self._start_rtu(ident):
                log.info("modbus rtu: serial port %s open after retrying", self.settings.rtu.port)
                return
            delay = min(delay * 2, RTU_RETRY_S[1])

    def _update_health(self) -> None:
        h = self._health
        h.ok = not self._errors
        if self._errors:
            h.last_error = "; ".join(self._errors.values())

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        self.registers.publish(snapshot)

    async def stop(self) -> None:
        if self._rtu_task is not None:
            self._rtu_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._rtu_task
            self._rtu_task = None
        await asyncio.sleep(0)  # a reply queued by the write that restarted us goes out first
        for server in (self.tcp, self.rtu):
            if server is not None:
                with contextlib.suppress(Exception):
                    await server.shutdown()
        self.tcp = self.rtu = None


__all__ = ["LiveDatastore", "LiveRegisters", "ModbusOutput", "identity"]
