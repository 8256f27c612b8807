"""The calibration's named commands, registered in the command layer (every protocol exposes them).

- ``zero_set {axis: "both"|"longitudinal"|"lateral"}``: the current slope reads 0 on that axis;
- ``preset {axis: "longitudinal"|"lateral", value_deg}``: the current slope reads ``value_deg``
  (CiA 410 6012h/6022h: the slope offset 6013h/6023h becomes preset - current angle);
- ``calibration_start {method: "runtime"}``, ``calibration_stop {}``, ``calibration_reset {}``;
- ``tumble_start {}``, ``tumble_step {position}``, ``tumble_cancel {}``: the guided multi-position
  calibration in the running daemon (`gatewayd.calibration.tumble_session`): a step records the still
  mean of the raw stream in that position (waiting up to ``timeout_s`` for stillness), the last step
  fits, and a result of OK or better is applied and stored like ``gatewayd calibrate tumble``'s.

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


def _tumble(layer: CommandLayer) -> Any:
    tumble = _stage(layer).tumble
    if tumble is None or not tumble.active:
        raise CommandError(CommandErrorKind.DENIED, "no tumble running: send tumble_start first")
    return tumble


async def tumble_start(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    from gatewayd.calibration.tumble_session import TumbleSession

    stage = _stage(gateway)
    if stage.info is None:
        raise CommandError(CommandErrorKind.DENIED, "no sensor information yet")
    if stage.calibrating:
        raise CommandError(CommandErrorKind.DENIED, "a runtime calibration is running: stop it first")
    stage.tumble = TumbleSession(stage.info)
    stage.tumble.message = "tumble started"
    return stage.tumble.status()


async def tumble_step(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    from gatewayd.calibration.tumble_session import STILL_STD_G, TumbleError

    session = _tumble(gateway)
    try:
        name = session.canonical(args["position"])
    except TumbleError as exc:
        raise CommandError(CommandErrorKind.INVALID_VALUE, str(exc)) from None
    loop = asyncio.get_running_loop()
    end = loop.time() + args["timeout_s"]
    while True:
        w = session.window()
        if w is not None and session.still(w):
            break
        if loop.time() >= end:
            std = "no full window yet" if w is None else \
                f"std {[round(float(v) * 1e3, 2) for v in w.std_g[: session.info.accel_axes]]} mg"
            raise CommandError(CommandErrorKind.DENIED,
                               f"position {name}: not still for {session.dwell_s:g} s within "
                               f"{args['timeout_s']:g} s ({std}; needs < {STILL_STD_G * 1e3:g} mg)")
        await asyncio.sleep(0.1)
    if session is not _stage(gateway).tumble or not session.active:
        raise CommandError(CommandErrorKind.DENIED, "the tumble was cancelled or restarted meanwhile")
    try:
        session.record(name, w)
    except TumbleError as exc:
        raise CommandError(CommandErrorKind.DENIED, str(exc)) from None
    session.message = f"position {name} recorded ({len(session.done)}/{len(session.tumble.required)})"
    if session.result is not None:
        await _finish_tumble(gateway, session)
    return {"done": session.done, "next": session.next, "result": session.result_doc(),
            "message": session.message}


async def _finish_tumble(gateway: CommandLayer, session: Any) -> None:
    """Apply and store a result of OK or better through the stage, as the CLI tumble stores it."""
    from gatewayd.calibration.stage import identity_of
    from gatewayd.calibration.store import StoreError

    stage = _stage(gateway)
    fit = session.result
    if not fit.usable:
        session.message = f"tumble result quality {fit.quality} ({fit.reason}): not applied"
        return
    # the learnt gyro model is kept: the stage writes it into its record as it saves it
    gyro = stage.record.gyro if stage.record is not None else None
    rec = session.to_record(identity_of(stage.info), gyro)
    try:
        await asyncio.to_thread(stage.apply_record, rec)  # writes the store (fsync)
    except (OSError, StoreError) as exc:
        session.message = f"tumble result quality {fit.quality}: not saved: {exc}"
        raise CommandError(CommandErrorKind.FAILED, session.message) from None
    session.applied = True
    session.message = f"tumble result quality {fit.quality}, residual {fit.residual_mg:.3f} mg: applied"


async def tumble_cancel(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = _stage(gateway)
    was = stage.tumble is not None and stage.tumble.active
    stage.tumble = None
    return {"cancelled": was}


async def calibration_reset(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    stage = _stage(gateway)
    try:
        return await asyncio.to_thread(stage.reset)
    except OSError as exc:
        raise CommandError(CommandErrorKind.FAILED, f"calibration store not removed: {exc}") from None


async def calibration_reference(gateway: CommandLayer, args: Mapping[str, Any]) -> Mapping[str, Any]:
    """2-axis: the device stands still at the known angle: the frame rotation a runtime turn cannot see
    is measured, applied and stored (`CalibrationStage.reference`, `gatewayd.calibration.reference`)."""
    from gatewayd.calibration.reference import ReferenceError

    stage = _stage(gateway)
    try:
        return await asyncio.to_thread(stage.reference, float(args["angle_deg"]), bool(args["reversal"]))
    except ReferenceError as exc:
        raise CommandError(CommandErrorKind.DENIED, str(exc)) from None
    except OSError as exc:
        raise CommandError(CommandErrorKind.FAILED, f"reference not saved: {exc}") from None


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
    CommandSpec(
        "tumble_start",
        "Start the guided multi-position calibration (4 positions about Z on a 2-axis chip, 6 on 3-axis).",
        (),
        tumble_start,
    ),
    CommandSpec(
        "tumble_step",
        "Record the still raw reading in this position; the last one fits and applies an OK/GOOD result.",
        (
            Arg("position", str, "tumble position (2-axis: 0, 90, 180, 270; 3-axis: x_up ... z_down)"),
            Arg("timeout_s", float, "how long to wait for stillness", unit="s", min=0.0, max=60.0,
                default=10.0),
        ),
        tumble_step,
    ),
    CommandSpec("tumble_cancel", "Abandon the guided tumble (nothing is applied).", (), tumble_cancel),
    CommandSpec(
        "calibration_reference",
        "2-axis: the device is still at the known eq. 3 angle angle_deg (atan2(X, Y), machine frame): remove "
        "the frame rotation a runtime turn cannot see (stored in the calibration record). reversal: this "
        "pose is the previous reference's turned by 180 deg (offset cancelled).",
        (
            Arg("angle_deg", float, "the known angle", unit="deg", min=-360.0, max=360.0),
            Arg("reversal", bool, "this pose is the previous reference + 180 deg", default=False),
        ),
        calibration_reference,
    ),
)

for _spec in SPECS:
    register_command(_spec)


def calibration_status(stage: CalibrationStage | None) -> dict[str, Any]:
    """GatewayStatus.calibration for the daemon: the stage's status, or why there is none yet."""
    if stage is None:
        return {"state": "no sensor", "quality": "UNKNOWN", "valid": False, "reason": "sensor not open yet"}
    try:
        out = stage.status()
        if stage.tumble is not None:
            out["tumble"] = stage.tumble.status()
        elif stage.info is not None:
            from gatewayd.calibration.tumble_session import idle_status

            out["tumble"] = idle_status(stage.info.accel_axes)
        return out
    except Exception as exc:  # a status read must never take the daemon down
        return {"state": "error", "quality": "UNKNOWN", "valid": False, "reason": repr(exc)}
