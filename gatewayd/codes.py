"""Codes every protocol shares, defined once: enum codes of config keys and the protocol command table.

A protocol that carries a text setting as a number (Modbus holding registers, CANopen objects) uses
the position in `ENUM_CODES`; a protocol command code (Modbus holding register 1, CANopen 2200h.1)
is a row of `PROTOCOL_COMMANDS`, which names the command-layer command it runs. The codes were
published per protocol before they were collected here, so each protocol keeps its own numbering
(a column of the one table); the docs and the protocol handlers derive from this module.

Sits between the pipeline and the outputs: it reads the profiles' own state tables and is imported
by outputs only.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from gatewayd.profiles.leveling import MACHINE_STATES
from gatewayd.profiles.solar import MODES as SOLAR_MODES

ESTIMATOR_MODES: tuple[str, ...] = ("static", "dynamic")
SLOPE_SOURCES: tuple[str, ...] = ("dual_plane", "pitch_roll")

# config key -> its values; the code of a value is its position (append only: codes are published)
ENUM_CODES: dict[str, tuple[Any, ...]] = {
    "estimator.mode": ESTIMATOR_MODES,
    "slope.source": SLOPE_SOURCES,
    "profiles.leveling.state": MACHINE_STATES,
    "profiles.solar.wind_stow": (False, True),
}
SOLAR_MODE_CODES: tuple[str, ...] = SOLAR_MODES  # the solar profile's tracker mode (measured, not a key)


def enum_code(key: str, value: Any) -> int | None:
    """The code of a config value (None: not in the table)."""
    values = ENUM_CODES[key]
    return values.index(value) if value in values else None


SAVE = "@save"  # Gateway.save_parameters, not a named command
RESTORE = "@restore"  # Gateway.restore_parameters


@dataclass(frozen=True, slots=True)
class ProtocolCommand:
    """One command a protocol triggers with a number: what it runs, and its code on each protocol."""

    command: str  # a named command of the command layer, or SAVE / RESTORE
    args: Mapping[str, Any] = field(default_factory=dict)
    modbus: int | None = None  # holding register 1
    modbus_doc: str = ""
    canopen: int | None = None  # 2200h.1
    canopen_doc: str = ""


PROTOCOL_COMMANDS: tuple[ProtocolCommand, ...] = (
    ProtocolCommand(SAVE, {}, 1, "save: make every change written over a protocol persistent "
                    "(state_dir/parameters.toml)"),
    ProtocolCommand(RESTORE, {}, 2, "restore: drop saved and unsaved protocol changes, back to the config "
                    "file"),
    ProtocolCommand("zero_set", {"axis": "both"}, 3, "zero-set both axes (the current slopes read 0)",
                    4, "zero-set both axes"),
    ProtocolCommand("zero_set", {"axis": "longitudinal"}, 4, "zero-set the longitudinal axis (pitch)",
                    5, "zero-set longitudinal"),
    ProtocolCommand("zero_set", {"axis": "lateral"}, 5, "zero-set the lateral axis (roll)",
                    6, "zero-set lateral"),
    ProtocolCommand("calibration_start", {"method": "runtime"}, 6, "start the runtime calibration",
                    1, "start runtime calibration"),
    ProtocolCommand("calibration_stop", {}, 7, "stop the calibration", 2, "stop"),
    ProtocolCommand("calibration_reset", {}, 8, "reset the calibration", 3, "reset"),
    ProtocolCommand("alarm_reset", {}, 9, "release every latched alarm ([profiles])"),
    ProtocolCommand("rollover_clear", {}, 10, "clear the rollover event log and its latches"),
)


def commands_for(protocol: str) -> dict[int, ProtocolCommand]:
    """code -> command of one protocol (``"modbus"`` or ``"canopen"``), in code order."""
    rows = [(getattr(c, protocol), c) for c in PROTOCOL_COMMANDS if getattr(c, protocol) is not None]
    return dict(sorted(rows, key=lambda r: r[0]))


MODBUS_COMMANDS: dict[int, ProtocolCommand] = commands_for("modbus")
CANOPEN_COMMANDS: dict[int, ProtocolCommand] = commands_for("canopen")

__all__ = [
    "CANOPEN_COMMANDS", "ENUM_CODES", "ESTIMATOR_MODES", "MODBUS_COMMANDS", "PROTOCOL_COMMANDS", "RESTORE",
    "SAVE", "SLOPE_SOURCES", "SOLAR_MODE_CODES", "ProtocolCommand", "commands_for", "enum_code",
]
