"""`gatewayd budget`: the AN5551 error budget (sections 4 and 6) for a part and a configuration.

The computation is in `gatewayd.budget.model` (`compute_budget`); this module is the command:
``add_arguments(parser)`` and ``main(args) -> int`` as `gatewayd.cli.PLUGIN_COMMANDS` expects.
"""

from __future__ import annotations

import argparse
import json
import sys

from gatewayd.budget.model import (
    CALIBRATIONS,
    FORMULAS,
    ROW_KEYS,
    VRE_CONDITION_G_RMS,
    Budget,
    BudgetSettings,
    Row,
    compute_budget,
)
from gatewayd.budget.report import render_text
from gatewayd.calibration.runtime2d import DEFAULT_ACCURACY_DEG

__all__ = ["CALIBRATIONS", "FORMULAS", "ROW_KEYS", "Budget", "BudgetSettings", "Row", "add_arguments",
           "compute_budget", "main", "render_text"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("Tilt error to expect from each error source of AN5551 (analytic and Monte Carlo "
                          "on the emulator's error model), and their worst case and RSS before and after "
                          "calibration.")
    parser.add_argument("--sensor", required=True, metavar="NAME|FILE.toml",
                        help="iis2iclx, ism330dhcx, iis3dhhc or a sensor parameter file")
    parser.add_argument("--odr", type=float, default=52.0, metavar="HZ", help="output data rate (default 52)")
    parser.add_argument("--full-scale", type=float, metavar="G",
                        help="accelerometer full scale (default: the smallest >= 1.05 g)")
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


def main(args: argparse.Namespace) -> int:
    accuracy = float(args.accuracy)
    if not 0.001 <= accuracy <= 10.0:  # the range of [calibration.runtime] accuracy_deg
        print(f"gatewayd budget: --accuracy {accuracy:g}: expected 0.001 to 10 deg", file=sys.stderr)
        return 2
    settings = BudgetSettings(
        odr_hz=args.odr, full_scale_g=args.full_scale, average=args.average,
        temperature_range_c=tuple(args.temperature_range) if args.temperature_range else None,
        angle_deg=args.angle, formula=args.formula, calibrated=args.calibrated,
        vibration_g_rms=args.vibration, samples=args.samples, seed=args.seed,
        accuracy_deg=accuracy)
    try:
        budget = compute_budget(args.sensor, settings)
    except ValueError as exc:
        print(f"gatewayd budget: {exc}", file=sys.stderr)
        return 2
    for w in budget.warnings:
        print(f"gatewayd budget: warning: {w}", file=sys.stderr)
    if args.json:
        json.dump(budget.to_json(), sys.stdout, indent=2, ensure_ascii=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(render_text(budget))
    return 0
