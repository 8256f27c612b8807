"""2-axis (IIS2ICLX) calibration accuracy on the emulator: the issue's acceptance numbers.

Device: AN5551 Table 2 typical errors pinned (calibration_rig.PINNED_2AXIS). Errors are static: a
fixture steps the sensor round the circle and each pose is a 1 s mean (AN5551 eq. 10 takes the
97 µg per-sample noise to 13 µg), so the numbers measure the calibration, not the noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from gatewayd.calibration.store import AccelCalibration
from gatewayd.calibration.tumble import TumbleError
from gatewayd.emulator.scenarios import FixedPose, PlaneRotation, PoseTrajectory
from gatewayd.emulator.temperature import PiecewiseTemperature, TemperatureSweep
from gatewayd.geometry import plane_matrix
from tests.calibration_cases import (
    MODEL_2AXIS,
    circle_errors,
    predicted_max_error_deg,
    runtime_stage,
    stage_for,
)
from tests.calibration_rig import concat, rig, tumble

RATE_DPS = 1.0  # slow enough that a 0.5 s window moves gravity by 0.5 deg (std ~2.5 mg < still limit)
MODEL = MODEL_2AXIS


def test_uncalibrated_error_matches_the_note() -> None:
    pred = predicted_max_error_deg()  # 2.12 deg for these errors
    err = np.max(np.abs(circle_errors(None)))
    assert err == pytest.approx(pred, rel=0.10)  # acceptance: within 10 % of the prediction
    assert pred == pytest.approx(2.12, abs=0.01)  # pins the model itself


def test_four_point_tumble_max_error_within_0_02_deg() -> None:
    tb, r = tumble(MODEL)
    r.close()
    fit, residuals = tb.fit()
    assert fit.quality == "GOOD"
    # 4 positions, 6 unknowns: residuals are noise (19 µg per 4 s mean) and nonlinearity (none here)
    assert max(residuals.values()) < 0.1
    np.testing.assert_allclose(fit.bias_g[:2], (0.008, -0.008), atol=2e-5)  # 5 sigma of a 4-mean of 4 s
    stage = stage_for(AccelCalibration(bias_g=tuple(fit.bias_g), matrix=tuple(map(tuple, fit.matrix))))
    err = np.max(np.abs(circle_errors(stage)))
    assert err <= 0.02  # acceptance bound


def test_tumble_refuses_a_step_in_the_wrong_pose() -> None:
    with pytest.raises(TumbleError, match=r"180: the sensor reads 17[89].[0-9] deg away.*looks like 0"):
        tumble(MODEL, names=["0", "90", "180"], dwell_s=1.0, wrong={"180": "0"})


def test_runtime_calibration_from_a_slow_turn_max_error_within_0_05_deg() -> None:
    stage = runtime_stage()
    stage.start_runtime()
    scn = PlaneRotation(rate_dps=RATE_DPS)
    r = rig(scn, MODEL, seed=5)
    for b in r.read(360.0):
        stage.update(b)
    out = stage.stop_runtime()
    assert out["applied"] and out["quality"] == "GOOD", out
    err = np.max(np.abs(circle_errors(stage)))
    assert err <= 0.05  # acceptance bound (measured ~0.01)


def test_runtime_with_too_little_diversity_is_not_applied() -> None:
    stage = runtime_stage()
    stage.start_runtime()
    scn = PoseTrajectory.from_keyframes([0, 60, 120], plane_matrix([0.0, 40.0, 0.0]))  # +-20 deg only
    r = rig(scn, MODEL, seed=6)
    for b in r.read(120.0):
        stage.update(b)
    out = stage.stop_runtime()
    assert not out["applied"]
    assert out["last_run"]["quality"] in ("UNKNOWN", "POOR")
    assert stage.record is None and stage.settings.accel_bias_g == (0.0, 0.0, 0.0)


def test_temperature_compensation_over_the_full_range() -> None:
    """Tumble at 25 degC, then AN5551's 2-point slope (eq. 11) at -40 and 105 degC; error over a turn in
    a -40..105 degC sweep. One pose (Y up) is refused (y reads 1 g: its slope mixes offset and
    sensitivity drift; x's "0 g" carries its cross-axis share); a second pose (X up) fits both axes."""
    tb, r = tumble(MODEL)
    r.close()
    fit, _ = tb.fit()
    from gatewayd.calibration.temperature import TemperatureCalibration

    tc = TemperatureCalibration(reference_temp_c=25.0)
    for pose, (pitch, roll) in (("0", (0.0, 90.0)), ("90", (90.0, 0.0))):
        for temp in (-40.0, 105.0):
            rr = rig(FixedPose(pitch, roll).with_temperature(temp), MODEL, seed=9, temperature_batch_hz=12.5)
            _, a, _ = concat(rr.read(10.0))
            tc.add(temp, a.mean(axis=0), pose)
        if pose == "0":
            with pytest.raises(ValueError, match="need 2 poses 90 deg apart"):
                tc.report()
    two = tc.report()
    assert two.fitted[:2] == ("offset+sensitivity", "offset+sensitivity") and two.complete
    np.testing.assert_allclose(two.bias_tempco_g_per_c[:2], (2e-5, -2e-5), atol=1e-6)  # 10 s means
    base = dict(bias_g=tuple(fit.bias_g), matrix=tuple(map(tuple, fit.matrix)))
    stages = {"none": stage_for(AccelCalibration(**base))}
    for name, rep in (("two", two),):
        stages[name] = stage_for(AccelCalibration(
            **base, bias_tempco_g_per_c=tuple(rep.bias_tempco_g_per_c),
            sensitivity_tempco_per_c=tuple(rep.sensitivity_tempco_per_c)))
    # worst over the full turn at each end of the range (the same noise for every stage: circle_errors
    # keys it by time). "No worse" is over angle x temperature: a sweep that sees each angle at one
    # temperature only is not the device's error (an offset's error flips sign under a 180 deg turn)
    err = {name: max(float(np.max(np.abs(circle_errors(st, temp)))) for temp in (-40.0, 105.0))
           for name, st in stages.items()}
    assert err["none"] > 0.1  # 1.6 mg at 105 degC on each axis with opposite signs: 0.13 deg uncompensated
    assert err["two"] <= err["none"]  # no compensation makes the device worse
    assert err["two"] <= 0.05  # acceptance bound
    sweep = TemperatureSweep(period_s=144.0)  # one -40..105 degC cycle over the 144 s turn
    assert float(np.max(np.abs(circle_errors(stages["two"], sweep)))) <= 0.05


def test_runtime_calibration_learns_temperature_coefficients_per_bin() -> None:
    """Three slow turns at -20, 25 and 70 degC (a tracker through the seasons): the runtime fit per
    10 degC bin, then a line through the bins, gives the 0.02 mg/degC offset drift; applied, it
    holds the -40..105 degC sweep within the acceptance bound."""
    stage = runtime_stage(collection_s=1200.0)
    stage.start_runtime()
    plateaus = PiecewiseTemperature((0.0, 360.0, 370.0, 720.0, 730.0), (-20.0, -20.0, 25.0, 25.0, 70.0))
    scn = PlaneRotation(rate_dps=RATE_DPS).with_temperature(plateaus)
    r = rig(scn, MODEL, seed=5, temperature_batch_hz=12.5)
    for b in r.read(3 * 360.0):
        stage.update(b)
    out = stage.stop_runtime()
    # OK, not GOOD: the all-points residual carries the +-1.8 mg the offsets drift over the bins
    assert out["applied"] and out["quality"] in ("OK", "GOOD"), out
    rec = stage.record
    assert rec is not None and rec.method == "runtime2d"
    # per-bin bias: ~144 still windows of 13 µg noise per turn -> ~2 µg; over 90 degC the slope's
    # error is ~3e-8 g/degC; 2e-6 bound = 10 % of the drift
    np.testing.assert_allclose(rec.accel.bias_tempco_g_per_c[:2], (2e-5, -2e-5), atol=2e-6)
    np.testing.assert_allclose(rec.accel.bias_g[:2], (0.008, -0.008), atol=2e-5)  # at 25 degC
    sweep = TemperatureSweep(period_s=144.0)
    err = np.max(np.abs(circle_errors(stage, sweep)))
    assert err <= 0.05  # acceptance bound over -40..105 degC
