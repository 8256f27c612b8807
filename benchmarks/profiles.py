"""Cost of the profile stage per sample, and the noise of the quantities it derives.

    python benchmarks/profiles.py [--seconds 20]

Writes benchmarks/results/profiles.json and prints a table.

1. **Stage cost.** `ProfileStage.update` on FIFO batches of 16 rows (833 Hz), for: nothing enabled
   (the stage returns the batch untouched), the five angle limits, each profile alone, and everything
   at once. Wall time per sample with ``perf_counter``; at 833 Hz, 1 us/sample = 0.083 % of a core.
2. **Roll-rate and margin noise at rest.** An emulated ISM330DHCX ("typical" errors) at rest on a
   10 deg side slope through the real driver, the dynamic estimator and the stage (rollover on):
   standard deviation of the roll rate and of the stability margin; and the builtin solar target
   against pvlib over a day (max difference).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "profiles.json"


def _batch(n: int, t0: float, odr: float) -> Any:
    from gatewayd.estimators.result import TiltBatch

    t = t0 + np.arange(n) / odr
    a = np.full(n, 2.0) + 0.01 * np.sin(t)
    up = np.tile([0.03, 0.02, 0.999], (n, 1))
    angles = {
        k: a.copy()
        for k in (
            "pitch_deg",
            "roll_deg",
            "inclination_deg",
            "theta_deg",
            "psi_deg",
            "phi_deg",
            "tilt_asin_deg",
            "tilt_acos_deg",
            "tilt_atan_deg",
        )
    }
    return TiltBatch(
        t=t,
        up=up,
        error_deg=np.full(n, 0.01),
        flags=np.zeros(n, dtype=np.int64),
        temperature_c=25.0,
        first_count=0,
        slope_long_deg=a.copy(),
        slope_lat_deg=a.copy(),
        **angles,
    )


def stage_cost(seconds: float) -> list[dict[str, Any]]:
    from gatewayd.profiles.alarms import AlarmSettings
    from gatewayd.profiles.leveling import LevelingSettings, SupportPoint
    from gatewayd.profiles.rollover import RolloverSettings
    from gatewayd.profiles.settings import AngleAlarms, ProfileSettings
    from gatewayd.profiles.solar import SolarSettings
    from gatewayd.profiles.stage import ProfileStage

    on = AlarmSettings(enabled=True)
    limits = AngleAlarms(on, on, on, on, on)
    lev = LevelingSettings(
        enabled=True, supports=tuple(SupportPoint(f"s{i}", i - 2.0, (-1) ** i) for i in range(4))
    )
    cases = {
        "nothing enabled": ProfileSettings(),
        "5 angle limits": ProfileSettings(alarms=limits),
        "leveling (4 supports)": ProfileSettings(leveling=lev),
        "rollover": ProfileSettings(rollover=RolloverSettings(enabled=True)),
        "solar (builtin, 1 s target)": ProfileSettings(solar=SolarSettings(enabled=True)),
        "everything": ProfileSettings(
            alarms=limits,
            leveling=lev,
            rollover=RolloverSettings(enabled=True),
            solar=SolarSettings(enabled=True),
        ),
    }
    odr, n = 833.0, 16
    rows = []
    for name, settings in cases.items():
        stage = ProfileStage(settings, None)
        batches = [_batch(n, i * n / odr, odr) for i in range(int(seconds * odr / n))]
        t0 = time.perf_counter()
        for b in batches:
            stage.update(b)
        dt = time.perf_counter() - t0
        us = dt / (len(batches) * n) * 1e6
        rows.append(
            {"case": name, "us_per_sample": round(us, 2), "core_pct_at_833hz": round(us * odr / 1e4, 2)}
        )
    return rows


def rest_noise(seconds: float) -> dict[str, Any]:
    from gatewayd.config.load import apply_overrides
    from gatewayd.config.schema import Config
    from gatewayd.emulator import make_emulated_bus
    from gatewayd.pipeline import Pipeline
    from gatewayd.profiles.stage import ProfileStage
    from gatewayd.sensors.clock import ManualClock
    from gatewayd.sensors.open import make_driver

    cfg = apply_overrides(
        Config(),
        {
            "sensor.chip": "ism330dhcx",
            "sensor.odr_hz": 104.0,
            "estimator.mode": "dynamic",
            "sensor.emulator.scenario": "fixed",
            "sensor.emulator.roll_deg": 10.0,
            "sensor.emulator.errors": "typical",
            "profiles.rollover.enabled": True,
        },
        "<bench>",
    )
    clock = ManualClock()
    bus = make_emulated_bus(cfg.sensor, clock)
    drv = make_driver(cfg.sensor, bus, clock)
    info = drv.open()
    pipe, stage = Pipeline(cfg, info), ProfileStage(cfg.profiles, None, cfg.slope)
    rate, margin = [], []
    steps = int(seconds / 0.1)
    for _ in range(steps):
        clock.advance(0.1)
        b = drv.read_batch()
        if len(b) == 0:
            continue
        tb = stage.update(pipe.update(b))
        for p in tb.profile or ():
            if p.rollover is not None and p.t > 5.0:  # after the EKF settled
                rate.append(p.rollover.roll_rate_dps)
                margin.append(p.rollover.margin_pct)
    drv.close()
    r, m = np.array(rate), np.array(margin)
    return {
        "samples": int(r.size),
        "roll_rate_std_dps": round(float(np.nanstd(r)), 4),
        "roll_rate_mean_dps": round(float(np.nanmean(r)), 4),
        "margin_std_pct": round(float(np.nanstd(m)), 4),
        "margin_mean_pct": round(float(np.nanmean(m)), 3),
    }


def solar_vs_pvlib() -> dict[str, Any]:
    try:
        import pvlib
    except ImportError:
        return {"skipped": "pvlib not installed (pip install 'gatewayd[solar]')"}
    from gatewayd.profiles.solar import SolarSettings, parse_utc, pvlib_angles, sun_position, tracker_angles

    out = {}
    for day in ("2026-03-20", "2026-06-21", "2026-12-21"):
        s = SolarSettings(enabled=True)
        t = parse_utc(f"{day}T00:00:00Z") + np.arange(0.0, 86400.0, 30.0)
        zen, az = sun_position(t, s.latitude_deg, s.longitude_deg)
        ours, _ = tracker_angles(zen, az, s)
        ref = pvlib_angles(t, s)[0]
        ok = np.isfinite(ref) & np.isfinite(ours)
        out[day] = round(float(np.max(np.abs(ours[ok] - ref[ok]))), 4)
    return {"max_target_diff_deg": out, "pvlib": pvlib.__version__}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="sensor seconds per case")
    args = ap.parse_args()
    cost = stage_cost(args.seconds)
    noise = rest_noise(max(args.seconds, 15.0))
    solar = solar_vs_pvlib()
    doc = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "stage_cost": cost,
        "rest_noise": noise,
        "solar": solar,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"{'case':32} {'us/sample':>10} {'% core @833 Hz':>15}")
    for r in cost:
        print(f"{r['case']:32} {r['us_per_sample']:>10.2f} {r['core_pct_at_833hz']:>15.2f}")
    print(f"\nat rest, 10 deg side slope, ISM330DHCX dynamic 104 Hz: {noise}")
    print(f"solar target, builtin vs pvlib: {solar}")
    print(f"\nwrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
