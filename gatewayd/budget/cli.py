"""`gatewayd budget`: the command over `gatewayd.budget` (``add_arguments`` + ``main``, as
`gatewayd.cli.PLUGIN_COMMANDS` expects).

``--sensor`` takes what a user has at hand: a packaged part name, a sensor parameter file (``[part]``,
``[accel.*]``, ``[gyro.*]`` tables, as gatewayd/data/sensors/*.toml), or the gateway config itself. A
TOML file with a ``[sensor]`` or ``[gateway]`` table is a gateway config: it is loaded and checked as
``gatewayd run`` would, and its ``sensor.chip``, ``sensor.odr_hz`` and ``sensor.accel_full_scale_g``
are the budget's (``--odr`` and ``--full-scale``, when given, still win). The command sits in the
runtime layer because the config loader is above the budget's own layer.
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from gatewayd.budget import (
    CALIBRATIONS,
    DEFAULT_ACCURACY_DEG,
    FORMULAS,
    VRE_CONDITION_G_RMS,
    BudgetSettings,
    compute_budget,
    render_text,
)

DEFAULT_ODR_HZ = BudgetSettings().odr_hz
GATEWAY_TABLES = ("sensor", "gateway")  # a TOML file with one of these is a gateway config
SENSOR_HINT = ("--sensor takes a part name, a sensor parameter file ([part], [accel.*] tables) or a gateway "
               "config ([sensor] or [gateway] table)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Tilt error to expect from each error source of AN5551 (analytic and Monte Carlo "
                          "on the emulator's error model), and their worst case and RSS before and after "
                          "calibration.")
    parser.add_argument("--sensor", required=True, metavar="NAME|FILE.toml",
                        help="iis2iclx, ism330dhcx, iis3dhhc, a sensor parameter file ([part], [accel.*] "
                        "tables, as gatewayd/data/sensors/*.toml), or a gateway config (a file with a "
                        "[sensor] or [gateway] table: its sensor.chip, odr_hz and accel_full_scale_g)")
    parser.add_argument("--odr", type=float, metavar="HZ",
                        help=f"output data rate (default: the gateway config's, else {DEFAULT_ODR_HZ:g})")
    parser.add_argument("--full-scale", type=float, metavar="G",
                        help="accelerometer full scale (default: the gateway config's, else the smallest "
                        ">= 1.05 g)")
    parser.add_argument("--average", type=int, default=1, metavar="N", help="moving-average window (eq. 10)")
    parser.add_argument("--temperature-range", type=float, nargs=2, metavar=("LO", "HI"),
                        help="°C (default: the part's operating range)")
    parser.add_argument("--angle", type=float, metavar="DEG",
                        help="one tilt angle (default: worst over 0..90)")
    parser.add_argument("--formula", choices=FORMULAS, default="atan",
                        help="atan = atan2(X, Y), 2 axes (default); asin = asin(X), single axis")
    parser.add_argument("--calibrated", choices=CALIBRATIONS, default="none",
                        help="the calibration you plan: its rows show as removed")
    parser.add_argument("--vibration", type=float, default=VRE_CONDITION_G_RMS, metavar="G_RMS",
                        help=f"vibration for the VRE row (default {VRE_CONDITION_G_RMS:g}, AN5551's "
                        "condition)")
    parser.add_argument("--samples", type=int, default=400, metavar="N", help="Monte Carlo devices per row")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--accuracy", type=float, default=DEFAULT_ACCURACY_DEG, metavar="DEG",
                        help="the accuracy runtime calibration is held to: give your config's "
                        "[calibration.runtime] accuracy_deg (default: the setting's default, "
                        f"{DEFAULT_ACCURACY_DEG:g})")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def is_gateway_config(path: str) -> bool:
    """A readable TOML file with a [sensor] or [gateway] table; anything else (a part name, a
    parameter file, a file that cannot be read or parsed) goes to the sensor-file reader, whose
    errors name the file."""
    if not path.endswith(".toml") and "/" not in path:
        return False  # a packaged part name
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return any(isinstance(data.get(t), dict) for t in GATEWAY_TABLES)


def _from_gateway_config(path: str) -> tuple[str, float, float] | None:
    """(chip, odr_hz, accel_full_scale_g) of a gateway config, its problems printed if it is wrong."""
    from gatewayd.config.load import ConfigError, load_config

    try:
        cfg: Any = load_config(path)
    except ConfigError as exc:
        for problem in getattr(exc, "problems", None) or [exc]:
            print(f"gatewayd budget: {problem}", file=sys.stderr)
        print(f"gatewayd budget: --sensor {path}: read as a gateway config (it has a [sensor] or "
              "[gateway] table)", file=sys.stderr)
        return None
    s = cfg.sensor
    return s.chip, float(s.odr_hz), float(s.accel_full_scale_g)


def main(args: argparse.Namespace) -> int:
    accuracy = float(args.accuracy)
    if not 0.001 <= accuracy <= 10.0:  # the range of [calibration.runtime] accuracy_deg
        print(f"gatewayd budget: --accuracy {accuracy:g}: expected 0.001 to 10 deg", file=sys.stderr)
        return 2
    sensor, odr_hz, full_scale_g = args.sensor, args.odr, args.full_scale
    if is_gateway_config(args.sensor):
        found = _from_gateway_config(args.sensor)
        if found is None:
            return 2
        sensor, config_odr, config_fs = found
        odr_hz = config_odr if odr_hz is None else odr_hz
        full_scale_g = config_fs if full_scale_g is None else full_scale_g
        print(f"gatewayd budget: {args.sensor} (gateway config): {sensor}, {odr_hz:g} Hz, "
              f"±{full_scale_g:g} g", file=sys.stderr)
    settings = BudgetSettings(
        odr_hz=DEFAULT_ODR_HZ if odr_hz is None else odr_hz, full_scale_g=full_scale_g, average=args.average,
        temperature_range_c=tuple(args.temperature_range) if args.temperature_range else None,
        angle_deg=args.angle, formula=args.formula, calibrated=args.calibrated,
        vibration_g_rms=args.vibration, samples=args.samples, seed=args.seed,
        accuracy_deg=accuracy)
    try:
        budget = compute_budget(sensor, settings)
    except ValueError as exc:
        about_sensor = args.sensor in str(exc) or str(exc).startswith("unknown sensor")
        hint = f" ({SENSOR_HINT})" if about_sensor and sensor == args.sensor else ""
        print(f"gatewayd budget: {exc}{hint}", file=sys.stderr)
        return 2
    for w in budget.warnings:
        print(f"gatewayd budget: warning: {w}", file=sys.stderr)
    if args.json:
        json.dump(budget.to_json(), sys.stdout, indent=2, ensure_ascii=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(render_text(budget))
    return 0
