"""The cross-key rules of the whole config, collected from the components that own them.

Each component declares its rules beside its settings (a module-level ``rules()`` returning
`gatewayd.config.fields.Rule` objects); this module only lists where they are, adds the two rules of
the gateway-wide sections declared in the schema itself, and checks them in order. It knows no
protocol: a rule about Modbus lives in the Modbus settings module.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gatewayd.calibration import mounting
from gatewayd.config.fields import Rule, get_value, identifier_problem
from gatewayd.config.parse import ConfigProblem, ProblemKind
from gatewayd.config.toml import format_value
from gatewayd.estimators import settings as estimator_settings
from gatewayd.outputs.canopen import settings as canopen_settings
from gatewayd.outputs.j1939.settings import rules as j1939_rules
from gatewayd.outputs.modbus import settings as modbus_settings
from gatewayd.outputs.zenoh.settings import rules as zenoh_rules
from gatewayd.profiles import rules as profile_rules
from gatewayd.sensors import rules as sensor_rules


def _backoff_rule(c: Any) -> str | None:
    d = c.daemon
    if d.recovery_backoff_s <= d.recovery_backoff_max_s:
        return None
    return f"at most daemon.recovery_backoff_max_s = {format_value(d.recovery_backoff_max_s)}"


def _factory_rule(c: Any) -> str | None:
    if c.sensor.bus.kind != "factory":
        return None
    from gatewayd.sensors.open import resolve_factory

    try:
        resolve_factory(c.sensor.bus.factory)
    except ValueError as exc:
        why = str(exc).split(": ", 1)[-1]  # the message without its "key = value: " prefix
        return f"an importable \"module:callable\" that takes no argument ({why})"
    return None


def _replay_file_rule(c: Any) -> str | None:
    emu = c.sensor.emulator
    if c.sensor.bus.kind != "emulator" or emu.scenario != "replay":
        return None
    if not emu.replay_file:
        return "the CSV file the replay scenario plays (it is empty)"
    p = Path(emu.replay_file)
    if not p.is_file():
        return "an existing CSV file (" + ("is a directory" if p.is_dir() else "no such file") + ")"
    if not os.access(p, os.R_OK):
        return "a readable CSV file (permission denied)"
    return None


def _zenoh_file_rule(c: Any) -> str | None:
    z = c.outputs.zenoh
    if not z.enabled or not z.config_file:
        return None
    p = Path(z.config_file)
    if not p.is_file():
        return "an existing zenoh JSON5 file (" + ("is a directory" if p.is_dir() else "no such file") + ")"
    if not os.access(p, os.R_OK):
        return "a readable zenoh JSON5 file (permission denied)"
    return None


def _probe_rules() -> list[Rule]:
    """What check-config can probe without side effects: the factory resolves (imported, not
    called), the replay file is there (stat). So a file check-config accepts does not crash at start
    or on a reload."""
    return [
        Rule("sensor.bus.factory", ("sensor.bus.kind",), "Importable, callable without arguments "
             "(checked, not called).", _factory_rule),
        Rule("sensor.emulator.replay_file", ("sensor.bus.kind", "sensor.emulator.scenario"),
             "An existing, readable file when scenario = \"replay\".", _replay_file_rule),
        Rule("outputs.zenoh.config_file", ("outputs.zenoh.enabled",), "An existing, readable file when set "
             "(stat'ed, parsed by zenoh when the session opens).", _zenoh_file_rule),
    ]


def _gateway_rules() -> list[Rule]:
    """Rules of the sections the schema declares itself ([gateway], [daemon])."""
    return [
        Rule("daemon.recovery_backoff_s", ("daemon.recovery_backoff_max_s",), "At most "
             "daemon.recovery_backoff_max_s.", _backoff_rule),
        Rule("gateway.id", (), "Letters, digits, '-' and '_' only.",
             lambda c: identifier_problem(c.gateway.id)),
    ]


# In checking order: a rule reading a key an earlier rule reported is skipped, so the sensor's own
# rules come before those that read sensor keys.
RULE_SOURCES: tuple[Callable[[], list[Rule]], ...] = (
    sensor_rules.chip_rules,
    estimator_settings.rules,
    sensor_rules.rules,
    _gateway_rules,
    _probe_rules,
    canopen_settings.rules,
    j1939_rules,
    zenoh_rules,
    mounting.rules,
    modbus_settings.rules,
    profile_rules.rules,
)

RULES: tuple[Rule, ...] = tuple(rule for source in RULE_SOURCES for rule in source())
GYRO_KEYS = sensor_rules.GYRO_KEYS


def check_rules(cfg: Any, source: str = "<config>", skip: set[str] | frozenset[str] = frozenset()
                ) -> list[ConfigProblem]:
    """The cross-key problems of a Config; rules touching a key in ``skip`` are not evaluated."""
    out = []
    skip = set(skip)
    for rule in RULES:
        if rule.key in skip or any(k in skip for k in rule.reads):
            continue
        expected = rule.check(cfg)
        if expected is not None:
            skip.add(rule.key)  # later rules reading this key would only repeat the problem
            out.append(ConfigProblem(source, rule.key, get_value(cfg, rule.key), expected, ProblemKind.RULE))
    return out
