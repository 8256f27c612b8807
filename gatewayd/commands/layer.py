"""The command layer: the one way a protocol changes anything (config writes, save, named commands).

(`gatewayd.commands.layer`: the layer itself; the calibration and profile commands are declared beside
it in `gatewayd.commands.calibration` and `gatewayd.commands.profiles`.)

Modbus holding registers, CANopen SDO writes and zenoh command queryables all end here, so a value
written over any protocol is validated exactly like the config file (`apply_overrides` runs every
type, range and cross-key rule) and a bad one changes nothing. Outputs get a `Gateway` handle
through `Output.bind`; they never see the driver or the pipeline.

Named commands (zero-set, preset, start calibration, ...) are declared once in `COMMANDS` with
typed, range-checked arguments (`register_command`). Handlers act on the daemon only through the
declared `DaemonHost` interface, which the daemon implements explicitly.

Threads: pymodbus calls from the event loop (use the ``async`` methods); canopen and zenoh call from
their own threads (use `Gateway.call_threadsafe`, which runs the coroutine on the loop and waits).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import enum
import fnmatch
import logging
import math
import time
import tomllib
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from gatewayd import __version__
from gatewayd.config.load import ConfigError, apply_overrides, dumps_toml
from gatewayd.config.schema import Config
from gatewayd.persist import atomic_write_text

if TYPE_CHECKING:
    from gatewayd.calibration.stage import CalibrationStage
    from gatewayd.outputs.snapshot import GatewayStatus
    from gatewayd.profiles.stage import ProfileStage

log = logging.getLogger("gatewayd.commands")

PARAMETERS_FILE = "parameters.toml"  # saved protocol writes, under gateway.state_dir

# The config keys a protocol may write (fnmatch patterns), defined once: `set_config` refuses any
# other key, and parameters.toml (saved protocol writes) loads only these, so a file planted in the
# state directory cannot turn on writes, move a listener or enable zenoh commands. Every key in the
# Modbus holding map, the CANopen object dictionary and the LSS store is in here
# (tests/commands/test_commands.py).
PROTOCOL_WRITABLE_KEYS: tuple[str, ...] = (
    "slope.source", "slope.*.invert", "slope.*.offset_deg", "slope.*.differential_offset_deg",
    "estimator.mode", "estimator.average_samples", "estimator.lowpass_hz",
    "outputs.modbus.tcp.unit_id", "outputs.modbus.rtu.unit_id", "outputs.modbus.rtu.baudrate",
    "outputs.modbus.rtu.parity", "outputs.modbus.rtu.stop_bits", "outputs.modbus.word_order",
    "outputs.canopen.node_id", "outputs.canopen.bitrate", "outputs.canopen.heartbeat_consumers",
    "outputs.canopen.alarm_long_deg", "outputs.canopen.alarm_lat_deg", "outputs.canopen.resolution",
    # CiA 301 communication parameters that 1010h "save" stores (outputs/canopen/comm.py Comm.as_config)
    "outputs.canopen.heartbeat_ms", "outputs.canopen.sync_cob_id", "outputs.canopen.emcy_inhibit_100us",
    "outputs.canopen.error_behaviour", "outputs.canopen.tpdo[0-9].*", "outputs.canopen.tpdo[0-9][0-9].*",
    "profiles.alarms.*.warn", "profiles.alarms.*.trip", "profiles.rollover.margin.warn",
    "profiles.rollover.margin.trip", "profiles.leveling.state", "profiles.solar.wind_stow",
)


def protocol_writable(key: str) -> bool:
    """True if a protocol may write ``key`` (see PROTOCOL_WRITABLE_KEYS)."""
    return any(fnmatch.fnmatchcase(key, pattern) for pattern in PROTOCOL_WRITABLE_KEYS)


class CommandErrorKind(enum.Enum):
    """Maps onto each protocol's own codes (Modbus exception, SDO abort, zenoh error reply)."""

    INVALID_VALUE = "invalid value"  # Modbus 03 ILLEGAL DATA VALUE, SDO 0x06090030/31/32
    UNKNOWN = "unknown command or key"  # Modbus 02 ILLEGAL DATA ADDRESS, SDO 0x06020000
    DENIED = "not allowed now"  # Modbus 04/01, SDO 0x08000022 (device state) or 0x08000020
    FAILED = "failed"  # Modbus 04 SERVER DEVICE FAILURE, SDO 0x08000000


class CommandError(Exception):
    """A refused command; ``problems`` holds the config-file style lines when validation refused it."""

    def __init__(self, kind: CommandErrorKind, message: str, problems: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.kind = kind
        self.problems = problems


@dataclass(frozen=True, slots=True)
class Arg:
    """One argument of a named command: type, range and meaning, checked before the handler runs."""

    name: str
    type: type
    doc: str
    unit: str = ""
    min: float | None = None
    max: float | None = None
    choices: tuple[Any, ...] | None = None
    default: Any = None  # None = required

    def check(self, command: str, value: Any) -> Any:
        where = f"command {command}: argument {self.name} = {value!r}"
        if self.type is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, self.type) or isinstance(value, bool) != (self.type is bool):
            raise CommandError(CommandErrorKind.INVALID_VALUE, f"{where}: expected {self.type.__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise CommandError(CommandErrorKind.INVALID_VALUE, f"{where}: expected a finite number")
        if self.choices is not None and value not in self.choices:
            raise CommandError(CommandErrorKind.INVALID_VALUE, f"{where}: expected one of {self.choices}")
        if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
            raise CommandError(CommandErrorKind.INVALID_VALUE,
                               f"{where}: expected {self.min} to {self.max} {self.unit}".rstrip())
        return value


Handler = Callable[["CommandLayer", Mapping[str, Any]], Awaitable[Mapping[str, Any]]]


@dataclass(frozen=True, slots=True)
class CommandSpec:
    name: str
    doc: str
    args: tuple[Arg, ...]
    handler: Handler
    writes: bool = True  # changes state: refused unless the protocol has writes enabled

    def bind_args(self, args: Mapping[str, Any]) -> dict[str, Any]:
        known = {a.name for a in self.args}
        extra = sorted(set(args) - known)
        if extra:
            raise CommandError(CommandErrorKind.INVALID_VALUE,
                               f"command {self.name}: unknown argument(s) {', '.join(extra)}; "
                               f"expected {', '.join(sorted(known)) or 'none'}")
        out = {}
        for a in self.args:
            if a.name in args:
                out[a.name] = a.check(self.name, args[a.name])
            elif a.default is None:
                raise CommandError(CommandErrorKind.INVALID_VALUE,
                                   f"command {self.name}: missing argument {a.name} ({a.doc})")
            else:
                out[a.name] = a.default
        return out


COMMANDS: dict[str, CommandSpec] = {}


def register_command(spec: CommandSpec) -> CommandSpec:
    """Declare a named command once; every protocol exposes what is registered here."""
    COMMANDS[spec.name] = spec
    return spec


class Gateway(Protocol):
    """What an output may ask of the daemon: the configuration and validated changes. The status is
    not asked for: the daemon pushes it with every result (`gatewayd.outputs.base.Snapshot`)."""

    def config(self) -> Config: ...

    async def set_config(self, changes: Mapping[str, Any], *, source: str) -> list[str]: ...

    async def save_parameters(self, *, source: str) -> Path: ...

    async def restore_parameters(self, *, source: str) -> None: ...

    async def command(self, name: str, args: Mapping[str, Any], *, source: str) -> Mapping[str, Any]: ...

    def call_threadsafe(self, coro: Awaitable[Any], timeout: float = 5.0) -> Any: ...


class DaemonHost(Protocol):
    """The daemon side the command layer and its handlers act on: the one declared way in (the
    daemon subclasses it; kept narrow so tests can host it without a sensor)."""

    config: Config

    def apply(self, new: Config) -> list[str]:
        """Switch to ``new`` (already validated); returns the names of the changed sections."""
        ...

    def status_snapshot(self) -> GatewayStatus:
        """The daemon's status now."""
        ...

    def calibration_stage(self) -> CalibrationStage | None:
        """The running pipeline's calibration stage; None while no sensor is open."""
        ...

    def recent_source(self, axis: str, window_s: float) -> float | None:
        """Mean source angle of ``axis`` over the last ``window_s`` s of valid results (zero-set)."""
        ...

    def profile_stage(self) -> ProfileStage:
        """The daemon's profile stage (alarm states, rollover log)."""
        ...


class CommandLayer:
    """Implements `Gateway` on top of a running daemon.

    ``base`` is the configuration from the file (or the embedded default); protocol writes are kept
    as dotted-key ``overrides`` on top of it, so a SIGHUP reload re-applies them and `save_parameters`
    writes exactly what was changed.
    """

    def __init__(self, host: DaemonHost, base: Config, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self.host = host
        self.base = base
        self.overrides: dict[str, Any] = {}
        self._loop = loop
        self._lock = asyncio.Lock()
        self.started = time.monotonic()

    # --- reading -----------------------------------------------------------------------------------

    def config(self) -> Config:
        return self.host.config

    def status(self) -> GatewayStatus:
        """The daemon's status with the saved-parameters bit (pushed to outputs, and for tools/tests)."""
        s = self.host.status_snapshot()
        s.saved_parameters = self.parameters_path().exists()
        return s

    def parameters_path(self) -> Path:
        return Path(self.host.config.gateway.state_dir) / PARAMETERS_FILE

    # --- writing -----------------------------------------------------------------------------------

    async def set_config(self, changes: Mapping[str, Any], *, source: str) -> list[str]:
        """Validate dotted-key ``changes`` like a config file, then apply them; nothing changes on error."""
        refused = sorted(k for k in changes if not protocol_writable(k))
        if refused:
            raise CommandError(CommandErrorKind.UNKNOWN,
                               f"{', '.join(refused)}: not writable over a protocol (only the keys in "
                               "gatewayd.commands.layer.PROTOCOL_WRITABLE_KEYS; the rest belongs in the "
                               "config file)")
        async with self._lock:
            merged = {**self.overrides, **changes}
            try:
                new = apply_overrides(self.base, merged, source=source)
            except ConfigError as exc:
                lines = tuple(str(p) for p in exc.problems)
                message = "; ".join(lines) or str(exc)
                raise CommandError(CommandErrorKind.INVALID_VALUE, message, lines) from None
            self.overrides = merged
            changed = self.host.apply(new)
            log.info("%s: set %s", source, ", ".join(f"{k} = {v!r}" for k, v in changes.items()))
            return changed

    async def save_parameters(self, *, source: str) -> Path:
        """Persist the protocol writes (CiA 301 1010 "save", the Modbus save command); atomic."""
        path = self.parameters_path()
        text = ("# Written by gatewayd: settings changed over a protocol and saved; applied on top of the\n"
                "# config file at start. Delete this file (or send restore) to return to the file alone.\n"
                + dumps_toml(_nest(self.overrides)))
        try:
            await asyncio.to_thread(atomic_write_text, path, text)
        except OSError as exc:
            raise CommandError(CommandErrorKind.FAILED, f"cannot save parameters to {path}: {exc}") from None
        log.info("%s: saved %d parameter(s) to %s", source, len(self.overrides), path)
        return path

    async def restore_parameters(self, *, source: str) -> None:
        """Back to the config file alone (CiA 301 1011 "load" of defaults): drop saved and unsaved writes."""
        async with self._lock:
            path = self.parameters_path()
            try:
                path.unlink(missing_ok=True)
            except OSError as exc:
                raise CommandError(CommandErrorKind.FAILED, f"cannot remove {path}: {exc}") from None
            self.overrides = {}
            self.host.apply(self.base)
            log.info("%s: parameters restored to the config file", source)

    def rebase(self, base: Config) -> Config:
        """After a SIGHUP reload: the new file plus the protocol writes still valid on top of it."""
        self.base = base
        try:
            return apply_overrides(base, self.overrides, source=str(self.parameters_path()))
        except ConfigError as exc:
            log.error("reload: protocol writes no longer valid on the new file, dropped: %s",
                      "; ".join(str(p) for p in exc.problems))
            self.overrides = {}
            return base

    async def command(self, name: str, args: Mapping[str, Any], *, source: str) -> Mapping[str, Any]:
        spec = COMMANDS.get(name)
        if spec is None:
            raise CommandError(CommandErrorKind.UNKNOWN,
                               f"unknown command {name!r}; known: {', '.join(sorted(COMMANDS)) or 'none'}")
        bound = spec.bind_args(args)
        log.info("%s: command %s %s", source, name, bound or "")
        return await spec.handler(self, bound)

    def call_threadsafe(self, coro: Awaitable[Any], timeout: float = 5.0) -> Any:
        """From a protocol library's own thread (canopen, zenoh): run on the loop and wait for the result."""
        loop = self._loop or asyncio.get_event_loop()
        fut: concurrent.futures.Future[Any] = asyncio.run_coroutine_threadsafe(coro, loop)  # type: ignore[arg-type]
        return fut.result(timeout)


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def load_saved_parameters(base: Config) -> tuple[Config, dict[str, Any], str | None]:
    """At start: the config file plus saved protocol writes. A corrupt or invalid file is reported
    (third item) and ignored, never fatal: the device starts on its config file."""
    path = Path(base.gateway.state_dir) / PARAMETERS_FILE
    if not path.exists():
        return base, {}, None
    try:
        flat = _flatten(tomllib.loads(path.read_text(encoding="utf-8")))
        for key in sorted(k for k in flat if not protocol_writable(k)):
            log.warning("%s: %s = %r refused: not a key a protocol may write (set it in the config file)",
                        path, key, flat.pop(key))
        return apply_overrides(base, flat, source=str(path)), flat, None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        return base, {}, f"{path}: cannot read saved parameters: {exc}"
    except ConfigError as exc:
        return base, {}, "; ".join(str(p) for p in exc.problems)


def firmware_version() -> str:
    return __version__


__all__ = [
    "COMMANDS", "PROTOCOL_WRITABLE_KEYS", "Arg", "CommandError", "CommandErrorKind", "CommandLayer",
    "CommandSpec", "Gateway", "GatewayStatus", "firmware_version", "load_saved_parameters",
    "protocol_writable", "register_command",
]
