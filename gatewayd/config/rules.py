"""The cross-key rules of the whole config, collected from the components that own them.

Each component declares its rules beside its settings (a module-level ``rules()`` returning
`gatewayd.config.fields.Rule` objects); this module only lists where they are, adds the two rules of
the gateway-wide sections declared in the schema itself, and checks them in order. It knows no
protocol: a rule about Modbus lives in the Modbus settings module.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gatewayd.calibration import mounting
from gatewayd.config.fields import Rule, get_value, identifier_problem
from gatewayd.config.parse import ConfigProblem, ProblemKind
from gatewayd.config.toml import format_value
from gatewayd.estimators import settings as estimator_settings
from gatewayd.outputs.canopen import settings as canopen_settings
from gatewayd.outputs.j1939.settings import rules as j1939_rules
from gatewayd.outputs.modbus import settings as modbus_settings
from gatewayd.outputs.zenoh_settings import rules as zenoh_rules
from gatewayd.profiles import rules as profile_rules
from gatewayd.sensors import rules as sensor_rules


def _backoff_rule(c: Any) -> str | None:
    d = c.daemon
    if d.recovery_backoff_s <= d.recovery_backoff_max_s:
        return None
    return f"at most daemon.recovery_backoff_max_s = {format_value(d.recovery_backoff_max_s)}"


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
