"""Calibration benchmark: tilt error before and after each method, on the emulator (one command).

    python benchmarks/calibration.py

IIS2ICLX with the issue's pinned AN5551 Table 2 errors (+8/-8 mg, +2/-2 %, 1 % cross-axis, 0.02 mg/degC)
stepped round the circle (5 deg steps, 1 s means): uncalibrated, 4-point tumble, runtime from a
1 deg/s turn, tumble + temperature compensation over a -40..105 degC sweep, and tempcos learnt at
run time. ISM330DHCX typical device: 6-position and runtime ellipsoid over 24 random orientations
(the ellipsoid also with its unobservable frame rotation removed). Prints a table, writes
benchmarks/results/calibration.json and docs/calibration-error.png (error against angle).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import calibration_cases as cases  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
from calibration_rig import rig, tumble  # noqa: E402

from gatewayd.calibration.stage import CalibrationSettings, CalibrationStage  # noqa: E402
from gatewayd.calibration.store import AccelCalibration  # noqa: E402
from gatewayd.calibration.temperature import TemperatureCalibration  # noqa: E402
from gatewayd.emulator.scenarios import FixedPose, PlaneRotation  # noqa: E402
from gatewayd.emulator.temperature import PiecewiseTemperature, TemperatureSweep  # noqa: E402


def main() -> int:
    t_start = time.perf_counter()
    rows: list[dict[str, object]] = []
    curves: dict[str, np.ndarray] = {}
    angles = np.arange(0.0, 360.0, cases.STEP_DEG)

    def add(name: str, errs: np.ndarray, bound: float | None, curve: bool = True) -> None:
        rows.append(
            {
                "case": name,
                "max_error_deg": float(np.max(np.abs(errs))),
                "rms_error_deg": float(np.sqrt(np.mean(errs**2))),
                "bound_deg": bound,
            }
        )
        if curve:
            curves[name] = errs

    pred = cases.predicted_max_error_deg()
    add("IIS2ICLX uncalibrated", cases.circle_errors(None), pred * 1.1)
    tb, r = tumble(cases.MODEL_2AXIS)
    r.close()
    fit, _ = tb.fit()
    base = {"bias_g": tuple(fit.bias_g), "matrix": tuple(map(tuple, fit.matrix))}
    add("IIS2ICLX 4-point tumble", cases.circle_errors(cases.stage_for(AccelCalibration(**base))), 0.02)
    st = cases.runtime_stage()
    st.start_runtime()
    rr = rig(PlaneRotation(rate_dps=1.0), cases.MODEL_2AXIS, seed=5)
    for b in rr.read(360.0):
        st.update(b)
    st.stop_runtime()
    add("IIS2ICLX runtime (1 deg/s turn)", cases.circle_errors(st), 0.05)
    sweep = TemperatureSweep(period_s=144.0)
    add(
        "IIS2ICLX tumble, -40..105 degC, no temp. comp.",
        cases.circle_errors(cases.stage_for(AccelCalibration(**base)), sweep),
        None,
    )
    tc = TemperatureCalibration()
    for temp in (-40.0, 105.0):
        from calibration_rig import concat

        rr = rig(FixedPose(0.0, 90.0).with_temperature(temp), cases.MODEL_2AXIS, seed=9,
                 temperature_batch_hz=12.5)
        _, a, _ = concat(rr.read(10.0))
        tc.add(temp, a.mean(axis=0))
    kb, _ = tc.fit()
    add(
        "IIS2ICLX tumble + 2-point temp. comp., -40..105 degC",
        cases.circle_errors(cases.stage_for(AccelCalibration(**base, bias_tempco_g_per_c=tuple(kb))), sweep),
        0.05,
    )
    st = cases.runtime_stage(collection_s=1200.0)
    st.start_runtime()
    plateaus = PiecewiseTemperature((0.0, 360.0, 370.0, 720.0, 730.0), (-20.0, -20.0, 25.0, 25.0, 70.0))
    rr = rig(PlaneRotation(rate_dps=1.0).with_temperature(plateaus), cases.MODEL_2AXIS, seed=5,
             temperature_batch_hz=12.5)
    for b in rr.read(3 * 360.0):
        st.update(b)
    st.stop_runtime()
    add("IIS2ICLX runtime, tempcos learnt (3 turns), -40..105 degC", cases.circle_errors(st, sweep), 0.05)
    tb3, r3 = tumble(cases.MODEL_3AXIS)
    r3.close()
    f3, _ = tb3.fit()
    s3 = CalibrationStage(
        CalibrationSettings(accel_bias_g=tuple(f3.bias_g), accel_matrix=tuple(map(tuple, f3.matrix)))
    )
    add("ISM330DHCX uncalibrated, 24 random poses", cases.random_pose_errors(None), None, curve=False)
    add("ISM330DHCX 6-position, 24 random poses", cases.random_pose_errors(s3), 0.05, curve=False)
    s3r, _ = cases.runtime_run(24)
    add("ISM330DHCX runtime ellipsoid, 24 random poses", cases.random_pose_errors(s3r), None, curve=False)
    meas, true = cases.random_pose_ups(s3r)
    q = cases.best_rotation(meas, true)
    cos = np.sum((meas @ q.T) * true, 1) / np.linalg.norm(meas, axis=1)
    add("ISM330DHCX runtime ellipsoid, frame rotation removed", np.degrees(np.arccos(np.minimum(1.0, cos))),
        0.05, curve=False)

    print(f"{'case':<56} {'max deg':>9} {'rms deg':>9} {'bound':>8}")
    for row in rows:
        b = row["bound_deg"]
        print(
            f"{row['case']:<56} {row['max_error_deg']:>9.4f} {row['rms_error_deg']:>9.4f} "
            f"{'' if b is None else f'{b:.3f}':>8}"
        )
    out = ROOT / "benchmarks" / "results" / "calibration.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {"rows": rows, "predicted_uncalibrated_max_deg": pred, "wall_s": time.perf_counter() - t_start},
            indent=2,
        )
        + "\n"
    )
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax1.plot(angles, curves["IIS2ICLX uncalibrated"], label="uncalibrated")
    ax1.set_ylabel("tilt error, deg")
    ax1.set_title("IIS2ICLX, AN5551 Table 2 typical errors: tilt error over the circle")
    ax1.legend()
    ax1.grid(alpha=0.3)
    for name, errs in curves.items():
        if name != "IIS2ICLX uncalibrated":
            ax2.plot(angles, errs, label=name.replace("IIS2ICLX ", ""))
    ax2.axhline(0.02, color="k", ls=":", lw=0.8)
    ax2.axhline(-0.02, color="k", ls=":", lw=0.8)
    ax2.set_xlabel("angle in the sensing plane, deg")
    ax2.set_ylabel("tilt error, deg")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    png = ROOT / "docs" / "calibration-error.png"
    fig.savefig(png, dpi=110)
    print(f"wrote {out.relative_to(ROOT)} and {png.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
