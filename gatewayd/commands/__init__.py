"""The command layer (`layer`) and the named commands declared on it (`calibration`, `profiles`).

Importing this package registers every named command, so each protocol exposes the same set.
"""

from gatewayd.commands import calibration, profiles
from gatewayd.commands.layer import (
    COMMANDS,
    PARAMETERS_FILE,
    PROTOCOL_WRITABLE_KEYS,
    Arg,
    CommandError,
    CommandErrorKind,
    CommandLayer,
    CommandSpec,
    DaemonHost,
    Gateway,
    Handler,
    firmware_version,
    load_saved_parameters,
    protocol_writable,
    register_command,
)

__all__ = [
    "COMMANDS",
    "PARAMETERS_FILE",
    "PROTOCOL_WRITABLE_KEYS",
    "Arg",
    "CommandError",
    "CommandErrorKind",
    "CommandLayer",
    "CommandSpec",
    "DaemonHost",
    "Gateway",
    "Handler",
    "calibration",
    "firmware_version",
    "load_saved_parameters",
    "profiles",
    "protocol_writable",
    "register_command",
]
