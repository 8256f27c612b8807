"""Calibration benchmark over a drawn population of devices (issue 15): median, 95th percentile, worst.

    python benchmarks/calibration.py [--devices N]

IIS2ICLX devices ``ErrorModel.typical("iis2iclx", seed)`` for N seeds (default 100): every AN5551
Table 2 / §4 term drawn per device from gatewayd/data/sensors/iis2iclx.toml. Each procedure runs through
the register-level emulator and the real driver (tests/calibration_population.py): the 4-point
tumble at 25 degC, AN5551's 2-point temperature run at -40 and 105 degC in one pose and in two poses,
the 2-axis runtime fit over a stepped turn (and with a zero-set at 0 deg); and the same seeds as
ISM330DHCX devices (``ErrorModel.typical("ism330dhcx", seed)``) through the 6-position tumble. The error
of each device is measured independently of the estimate: its model's reading at every 5 deg of a full
turn at -40, 25 and 105 degC through the stage's correction, worst |eq. 3 error| (ISM330DHCX: the worst
angle between the corrected reading and the true up over 500 random orientations at 25 degC). Terms:
the tumble and temperature rows again with one term removed from every device, to show its share.
Prints the table, writes benchmarks/results/calibration.json and docs/calibration-error.png (the
distributions).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from gatewayd.calibration.runtime2d import (  # noqa: E402
    cross_axis_max,
    unobservable_rotation_bound_deg,
    unobservable_rotation_typical_deg,
)
from gatewayd.emulator.errors import SPECS  # noqa: E402
from tests import calibration_population as pop  # noqa: E402

ISM = "ism330dhcx"
BOUNDS = {  # issue 15: at the 95th percentile, or on every device (runtime: the stated bound)
    "tumble, 25 degC": ("p95", 0.02),
    "ISM330DHCX 6-position tumble, 25 degC": ("p95", 0.02),
    "runtime 2-axis + calibration_reference 0 deg, 25 degC": ("worst", 0.05),
    "runtime, turns -40/25/105 degC, zero-set, learnt drift": ("p95", 0.05),
    "tumble + 2-pose temp. fit, -40..105 degC": ("p95", 0.05),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=1000)
    args = ap.parse_args()
    t_start = time.perf_counter()
    seeds = range(args.first_seed, args.first_seed + args.devices)
    runtime_bound = unobservable_rotation_bound_deg(cross_axis_max(pop.CHIP))
    runtime_typical = unobservable_rotation_typical_deg(SPECS[pop.CHIP]["accel.cross_axis"].value)
    cols: dict[str, list[float]] = {}
    worse: list[int] = []

    def put(name: str, v: float) -> None:
        cols.setdefault(name, []).append(v)

    for seed in seeds:
        m = pop.device(seed)
        base = pop.tumble_calibration(m, "driver", seed)
        try:  # one pose: refused (its slopes mix offset and sensitivity drift)
            one = pop.temperature_fit(m, ["0"], "driver", seed)
        except ValueError:
            one = None
        two = pop.temperature_fit(m, ["0", "90"], "driver", seed)
        tumbled = pop.stage_for(base)
        put("uncalibrated", pop.worst_error_deg(m, None))
        put("tumble, 25 degC", pop.worst_error_deg(m, tumbled, [25.0]))
        unc = pop.worst_error_deg(m, tumbled)
        c1 = unc if one is None else pop.worst_error_deg(m, pop.stage_for(pop.with_tempcos(base, one)))
        put("tumble, -40..105 degC, no temp. comp.", unc)
        put("tumble + 1-pose temp. fit (refused), -40..105 degC", c1)
        c2 = pop.worst_error_deg(m, pop.stage_for(pop.with_tempcos(base, two)))
        put("tumble + 2-pose temp. fit, -40..105 degC", c2)
        if max(c1, c2) > unc + 2e-4:  # no compensation may make a device worse (2e-4: the means' noise)
            worse.append(seed)
        put("tumble at 25 degC, end of life (age 1)", pop.worst_error_deg(pop.device(seed, accel_age=1.0),
                                                                         tumbled, [25.0]))
        # terms: the same procedure on the device without one term
        m_nl = pop.device(seed, accel_nonlinearity=0.0)
        put("  term: tumble without nonlinearity", pop.worst_error_deg(
            m_nl, pop.stage_for(pop.tumble_calibration(m_nl, "driver", seed)), [25.0]))
        m_st = pop.device(seed, accel_sensitivity_tempco_per_c=0.0)
        b_st = pop.tumble_calibration(m_st, "driver", seed)
        put("  term: 2-pose temp. without sensitivity tempco", pop.worst_error_deg(m_st, pop.stage_for(
            pop.with_tempcos(b_st, pop.temperature_fit(m_st, ["0", "90"], "driver", seed)))))
        st = pop.runtime_calibration(m, seed)
        put("runtime 2-axis (stepped turn), 25 degC", pop.worst_error_deg(m, st, [25.0]))
        put("runtime 2-axis + zero-set at 0 deg, 25 degC",
            pop.worst_error_deg(m, st, [25.0], zero_at_deg=0.0))
        pop.reference_at(st, m, seed, 0.0)
        put("runtime 2-axis + calibration_reference 0 deg, 25 degC", pop.worst_error_deg(m, st, [25.0]))
        # runtime with learnt drift: a turn at each of -40, 25, 105 degC in the stage's stream
        stt = pop.runtime_calibration(m, seed, temps=pop.TEMPS_C)
        assert stt.record is not None
        learnt = pop.worst_error_deg(m, stt, zero_at_deg=0.0)
        dropped = pop.worst_error_deg(m, pop.stage_for(dataclasses.replace(
            stt.record.accel, bias_tempco_g_per_c=(0.0,) * 3, sensitivity_tempco_per_c=(0.0,) * 3)),
            zero_at_deg=0.0)
        put("runtime, turns -40/25/105 degC, zero-set, drift dropped", dropped)
        put("runtime, turns -40/25/105 degC, zero-set, learnt drift", learnt)
        if learnt > dropped + 2e-4:
            worse.append(seed)
        # the 6-axis part: the 6-position tumble through its driver, worst over random orientations
        ism = pop.device(seed, chip=ISM)
        put("ISM330DHCX uncalibrated, 25 degC", pop.worst_tilt_error_3d_deg(ism, None))
        put("ISM330DHCX 6-position tumble, 25 degC", pop.worst_tilt_error_3d_deg(
            ism, pop.stage_for(pop.tumble_calibration(ism, "driver", seed), ISM)))
    rows = []
    for name, vals in cols.items():
        s = pop.Stats.of(vals)
        kind, bound = BOUNDS.get(name, (None, None))
        if name.startswith("runtime 2-axis (stepped"):
            kind, bound = "worst", runtime_bound
        met = None if bound is None else bool(getattr(s, kind) <= bound)
        rows.append({"case": name, "median_deg": s.median, "p95_deg": s.p95, "worst_deg": s.worst,
                     "devices": s.n, "bound_deg": bound, "bound_on": kind, "met": met})
    print(f"IIS2ICLX (and ISM330DHCX rows), {args.devices} devices drawn from the data file (seeds "
          f"{seeds.start}.."
          f"{seeds.stop - 1}), driver on the register-level emulator; worst |error| over a full turn "
          "(x -40/25/105 degC)")
    print(f"{'procedure / term':<56} {'median':>8} {'95th':>8} {'worst':>8} {'bound':>14}")
    for r in rows:
        b = "" if r["bound_deg"] is None else f"{r['bound_on']} <= {r['bound_deg']:.3f}" + (
            "" if r["met"] else " FAIL")
        print(f"{r['case']:<56} {r['median_deg']:>8.4f} {r['p95_deg']:>8.4f} {r['worst_deg']:>8.4f} {b:>14}")
    print(f"runtime 2-axis: frame rotation not observable, {runtime_typical:.3f} deg at 1 sigma of the "
          f"cross-axis, stated bound {runtime_bound:.3f} deg (atan(max) + allowance); temperature "
          f"compensation (temperature fit or learnt runtime drift) worse than uncompensated on {len(worse)} "
          f"of {args.devices} devices")
    out = ROOT / "benchmarks" / "results" / "calibration.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "chip": pop.CHIP, "chips": [pop.CHIP, ISM], "devices": args.devices,
        "seeds": [seeds.start, seeds.stop - 1],
        "rows": rows, "runtime_unobservable_typical_deg": runtime_typical,
        "runtime_unobservable_bound_deg": runtime_bound, "one_pose_worse_devices": worse,
        "wall_s": time.perf_counter() - t_start}, indent=2) + "\n")
    fig, ax = plt.subplots(figsize=(9, 5))
    names = [r["case"] for r in rows if not r["case"].startswith("uncal")]
    ax.boxplot([cols[n] for n in names], orientation="horizontal", whis=(0, 95))
    ax.set_yticks(range(1, len(names) + 1), [n.strip() for n in names], fontsize=7)
    ax.set_xscale("log")
    ax.axvline(0.02, color="k", ls=":", lw=0.8)
    ax.axvline(0.05, color="k", ls="--", lw=0.8)
    ax.set_xlabel("worst tilt error over the turn, deg (box: quartiles, whiskers: min..95th)")
    ax.set_title(f"IIS2ICLX, {args.devices} drawn devices: error after each procedure")
    fig.tight_layout()
    png = ROOT / "docs" / "calibration-error.png"
    fig.savefig(png, dpi=110)
    wall = time.perf_counter() - t_start
    print(f"wrote {out.relative_to(ROOT)} and {png.relative_to(ROOT)} ({wall:.0f} s)")
    ok = all(r["met"] in (None, True) for r in rows) and not worse
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
