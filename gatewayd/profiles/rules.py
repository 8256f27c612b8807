"""Cross-key rules of [profiles] (added to gatewayd.config.load.RULES by one line)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gatewayd.profiles.alarms import threshold_order_problem
from gatewayd.profiles.leveling import level_window_problem
from gatewayd.profiles.settings import ALARM_SOURCES
from gatewayd.profiles.solar import clock_problem

ALARM_KEYS = (
    *(f"profiles.alarms.{n}" for n, _ in ALARM_SOURCES),
    "profiles.rollover.margin",
    "profiles.rollover.roll_rate",
    "profiles.solar.error",
)


def _alarm_rule(key: str, get_value: Callable[[Any, str], Any]) -> Callable[[Any], str | None]:
    return lambda c: threshold_order_problem(get_value(c, key))


def profile_rules(rule: Any, get_value: Callable[[Any, str], Any]) -> list[Any]:
    """``rule`` is load.Rule; ``get_value(config, dotted key)`` reads a section or key."""
    out = [
        rule(
            f"{k}.trip",
            (f"{k}.warn", f"{k}.direction"),
            "At or beyond warn in the alarm's direction (abs/above: trip >= warn; below: trip <= warn).",
            _alarm_rule(k, get_value),
        )
        for k in ALARM_KEYS
    ]
    out.append(
        rule(
            "profiles.leveling.supports",
            ("profiles.leveling.deployed.trip_deg", "profiles.leveling.stowed.trip_deg"),
            "Support names unique; each window's trip_deg at least its warn_deg.",
            lambda c: level_window_problem(c.profiles.leveling),
        )
    )
    out.append(
        rule(
            "profiles.solar.clock_start_utc",
            ("profiles.solar.engine",),
            'An ISO 8601 UTC date-time; engine = "pvlib" needs pvlib installed.',
            lambda c: clock_problem(c.profiles.solar),
        )
    )
    return out
