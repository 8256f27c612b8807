"""The profiles' named commands: thresholds, machine state, wind stow, latch reset, the rollover log.

Threshold and state commands go through `CommandLayer.set_config` (validated like the config file);
the others act on the daemon's profile stage through `DaemonHost.profile_stage`. Registered when
`gatewayd.commands` is imported.
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from typing import Any

from gatewayd.commands.layer import Arg, CommandLayer, CommandSpec, register_command
from gatewayd.profiles.leveling import MACHINE_STATES
from gatewayd.profiles.settings import ALARM_SOURCES


async def _alarm_reset(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    layer.host.profile_stage().reset_alarms()
    return {"reset": True}


async def _rollover_clear(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = layer.host.profile_stage()
    await asyncio.to_thread(stage.rollover.clear)
    return {"cleared": True}


async def _rollover_events(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    return {"events": list(layer.host.profile_stage().rollover.log.events)}


# the config table of each alarm a command can set (the leveling alarm follows its machine-state window)
ALARM_TABLES: dict[str, str] = {
    **{n: f"profiles.alarms.{n}" for n, _ in ALARM_SOURCES},
    "rollover": "profiles.rollover.margin",
    "roll_rate": "profiles.rollover.roll_rate",
    "tracking_error": "profiles.solar.error",
}
KEEP = -1.0  # optional argument not given: the setting stays


async def _alarm_set(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    """Thresholds over any command channel, applied through set_config (validated like the file)."""
    table = ALARM_TABLES[args["alarm"]]
    changes: dict[str, Any] = {f"{table}.warn": args["warn"], f"{table}.trip": args["trip"]}
    for k in ("hysteresis", "activation_delay_s", "release_delay_s"):
        if args[k] != KEEP:
            changes[f"{table}.{k}"] = args[k]
    if args["enabled"] != "keep":
        changes[f"{table}.enabled"] = args["enabled"] == "on"
    await layer.set_config(changes, source=f"command alarm_set {args['alarm']}")
    return {"set": changes}


async def _leveling_state(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    await layer.set_config({"profiles.leveling.state": args["state"]}, source="command leveling_state")
    return {"state": args["state"]}


async def _wind_stow(layer: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    await layer.set_config({"profiles.solar.wind_stow": args["on"]}, source="command wind_stow")
    return {"wind_stow": args["on"]}


def _register() -> None:
    opt = {"min": -1.0, "max": 3600.0, "default": KEEP}
    register_command(
        CommandSpec(
            "alarm_set",
            "Set an alarm's thresholds (and optionally hysteresis, delays, "
            "on/off); validated like the config file.",
            (
                Arg("alarm", str, "Which alarm.", choices=tuple(ALARM_TABLES)),
                Arg("warn", float, "Warning threshold (the alarm's unit).", min=-1e6, max=1e6),
                Arg("trip", float, "Trip threshold.", min=-1e6, max=1e6),
                Arg("hysteresis", float, "Hysteresis; -1 = unchanged.", min=-1.0, max=1e6, default=KEEP),
                Arg("activation_delay_s", float, "Activation delay; -1 = unchanged.", unit="s", **opt),
                Arg("release_delay_s", float, "Release delay; -1 = unchanged.", unit="s", **opt),
                Arg("enabled", str, "on, off or keep.", choices=("on", "off", "keep"), default="keep"),
            ),
            _alarm_set,
        )
    )
    register_command(
        CommandSpec(
            "leveling_state",
            "Select the leveling window (machine state).",
            (Arg("state", str, "Machine state.", choices=MACHINE_STATES),),
            _leveling_state,
        )
    )
    register_command(
        CommandSpec(
            "wind_stow",
            "Wind-stow input of the solar tracker.",
            (Arg("on", bool, "true = stow."),),
            _wind_stow,
        )
    )

    register_command(
        CommandSpec(
            "alarm_reset", "Release every latched alarm (levels then follow the values).", (), _alarm_reset
        )
    )
    register_command(
        CommandSpec(
            "rollover_clear", "Empty the rollover event log and release its latches.", (), _rollover_clear
        )
    )
    register_command(
        CommandSpec(
            "rollover_events",
            "The rollover event log (time, angles, rates, margin).",
            (),
            _rollover_events,
            writes=False,
        )
    )



_register()
