"""The calibration's named commands, registered in the command layer (every protocol exposes them).

- ``zero_set {axis: "both"|"longitudinal"|"lateral"}``: the current slope reads 0 on that axis;
- ``preset {axis: "longitudinal"|"lateral", value_deg}``: the current slope reads ``value_deg``
  (CiA 410 6012h/6022h: the slope offset 6013h/6023h becomes preset - current angle);
- ``calibration_start {method: "runtime"}``, ``calibration_stop {}``, ``calibration_reset {}``.

Zero-set and preset write ``slope.<axis>.offset_deg`` through `CommandLayer.set_config`, so they are
validated like the config file, kept as protocol writes and persisted by the save command. The
current reading is the mean of the pipeline's recent source angles (`DaemonHost.recent_source`), not
a single noisy sample. Registered when `gatewayd.commands` is imported.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from gatewayd.commands.layer import (
    Arg,
    CommandError,
    CommandErrorKind,
    CommandLayer,
    CommandSpec,
    register_command,
)

if TYPE_CHECKING:
    from gatewayd.calibration.stage import CalibrationStage

AXES = ("longitudinal", "lateral")
TEACH_WINDOW_S = 0.5  # seconds of recent readings averaged for zero-set / preset


def _stage(layer: CommandLayer) -> CalibrationStage:
    stage = layer.host.calibration_stage()
    if stage is None:
        raise CommandError(
            CommandErrorKind.DENIED, "no sensor running yet: calibration commands need live data"
        )
    return stage


def _current_source(layer: CommandLayer, axis: str) -> float:
    """Mean source angle (before invert/offsets) of the recent valid results on ``axis``."""
    _stage(layer)
    value = layer.host.recent_source(axis, TEACH_WINDOW_S)
    if value is None or not math.isfinite(value):
        raise CommandError(
            CommandErrorKind.DENIED,
            f"no valid {axis} reading in the last {TEACH_WINDOW_S:g} s "
            "(sensor fault, settling or not at rest?)",
        )
    return float(value)


async def _set_offsets(gateway: CommandLayer, targets: Mapping[str, float], source: str) -> dict[str, Any]:
    cfg = gateway.config()
    changes: dict[str, float] = {}
    before: dict[str, float] = {}
    for axis, value in targets.items():
        ax = getattr(cfg.slope, axis)
        src = _current_source(gateway, axis)
        sign = -1.0 if ax.invert else 1.0
        offset = value - sign * src - ax.differential_offset_deg
        before[axis] = sign * src + ax.offset_deg + ax.differential_offset_deg
        changes[f"slope.{axis}.offset_deg"] = round(offset, 6)
    await gateway.set_config(changes, source=source)
    return {
        "offset_deg": {k.split(".")[1]: v for k, v in changes.items()},
        "reading_before_deg": before,
        "reading_deg": dict(targets),
    }


async def zero_set(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    axes = AXES if args["axis"] == "both" else (args["axis"],)
    return await _set_offsets(gateway, {a: 0.0 for a in axes}, "zero_set")


async def preset(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    return await _set_offsets(gateway, {args["axis"]: float(args["value_deg"])}, "preset")


async def calibration_start(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = _stage(gateway)
    try:
        return stage.start_runtime(args["method"])
    except RuntimeError as exc:
        raise CommandError(CommandErrorKind.DENIED, str(exc)) from None


async def calibration_stop(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = _stage(gateway)
    try:
        return await asyncio.to_thread(stage.stop_runtime)  # may write the store (fsync)
    except OSError as exc:
        raise CommandError(CommandErrorKind.FAILED, f"calibration result not saved: {exc}") from None


async def calibration_reset(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = _stage(gateway)
    try:
        return await asyncio.to_thread(stage.reset)
    except OSError as exc:
        raise CommandError(CommandErrorKind.FAILED, f"calibration store not removed: {exc}") from None


SPECS = (
    CommandSpec(
        "zero_set",
        "Teach zero: the current slope reads 0 on the axis (writes slope.<axis>.offset_deg).",
        (Arg("axis", str, "which slope axis", choices=("both", *AXES), default="both"),),
        zero_set,
    ),
    CommandSpec(
        "preset",
        "CiA 410 preset (6012h/6022h): the current slope reads value_deg on the axis.",
        (
            Arg("axis", str, "which slope axis", choices=AXES),
            Arg(
                "value_deg",
                float,
                "the value the current slope shall read",
                unit="deg",
                min=-360.0,
                max=360.0,
            ),
        ),
        preset,
    ),
    CommandSpec(
        "calibration_start",
        "Start collecting for a runtime accelerometer calibration.",
        (Arg("method", str, "procedure", choices=("runtime",), default="runtime"),),
        calibration_start,
    ),
    CommandSpec(
        "calibration_stop",
        "Stop collecting; apply and store the result if its quality is OK or better.",
        (),
        calibration_stop,
    ),
    CommandSpec(
        "calibration_reset", "Forget the calibration and delete the stored record.", (), calibration_reset
    ),
)

for _spec in SPECS:
    register_command(_spec)


def calibration_status(stage: CalibrationStage | None) -> dict[str, Any]:
    """GatewayStatus.calibration for the daemon: the stage's status, or why there is none yet."""
    if stage is None:
        return {"state": "no sensor", "quality": "UNKNOWN", "valid": False, "reason": "sensor not open yet"}
    try:
        return stage.status()
    except Exception as exc:  # a status read must never take the daemon down
        return {"state": "error", "quality": "UNKNOWN", "valid": False, "reason": repr(exc)}
