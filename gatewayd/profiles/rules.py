"""Cross-key rules of [profiles] (`rules()`, collected by gatewayd.config.rules)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from gatewayd.config.fields import Rule, get_value
from gatewayd.profiles.alarms import threshold_order_problem
from gatewayd.profiles.leveling import MACHINE_STATES, support_names_problem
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


def _window_rule(w: str) -> Callable[[Any], str | None]:
    def check(c: Any) -> str | None:
        win = getattr(c.profiles.leveling, w)
        return None if win.trip_deg >= win.warn_deg else f"at least warn_deg = {win.warn_deg:g}"
    return check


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
    for w in MACHINE_STATES:
        out.append(rule(f"profiles.leveling.{w}.trip_deg", (f"profiles.leveling.{w}.warn_deg",),
                        "At least warn_deg of the same window.", _window_rule(w)))
    out.append(rule("profiles.leveling.enabled", (), "Support names ([[profiles.leveling.supports]] name) "
                    "unique.", lambda c: support_names_problem(c.profiles.leveling)))
    out.append(
        rule(
            "profiles.solar.clock_start_utc",
            ("profiles.solar.engine",),
            'An ISO 8601 UTC date-time; engine = "pvlib" needs pvlib installed.',
            lambda c: clock_problem(c.profiles.solar),
        )
    )
    return out


def rules() -> list[Rule]:
    """The [profiles] rules."""
    return profile_rules(Rule, get_value)
