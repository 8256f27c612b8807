"""Gyro bias through the real path: emulated ISM330DHCX -> driver -> Pipeline (stage -> DynamicTilt).

The stage hands the stored / learnt bias to the EKF (`DynamicTilt.set_gyro_bias`) at start, in the
machine frame, and learns bias against temperature at rest (MotionGT) into the store.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd.calibration import store
from gatewayd.calibration.stage import identity_of
from gatewayd.calibration.store import CalibrationRecord, GyroCalibration
from gatewayd.config.load import loads_config
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.scenarios import FixedPose
from gatewayd.emulator.temperature import TemperatureRamp
from gatewayd.pipeline import Pipeline
from tests.calibration_rig import rig

BIAS = np.array([0.35, -0.2, 0.12])  # dps at 25 degC, pinned (no random walk: the checks are exact)
TEMPCO = np.array([0.004, -0.002, 0.001])  # dps/degC (datasheet: +-0.005 dps/degC typical)
MODEL = ErrorModel.typical(
    "ism330dhcx", seed=4, gyro_bias_dps=tuple(BIAS), gyro_bias_tempco_dps_per_c=0.0,
    gyro_bias_rw_dps_per_rt_s=0.0,
)
MOUNT_90Z = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x = -y, y = x


def config(state: Path, extra: str = "") -> object:
    return loads_config(
        f"""
[gateway]
state_dir = "{state}"
[sensor]
chip = "ism330dhcx"
odr_hz = 52
gyro_full_scale_dps = 250
temperature_batch_hz = 12.5
[sensor.bus]
kind = "emulator"
[estimator]
mode = "dynamic"
{extra}
""",
        "<test>",
    )


def run(pipe: Pipeline, r: object, seconds: float) -> list[object]:
    return [pipe.update(b) for b in r.read(seconds)]  # type: ignore[attr-defined]


def test_a_stored_bias_starts_in_the_ekf_in_the_machine_frame(tmp_path: Path) -> None:
    mounting = '[calibration.mounting]\nx = "-y"\ny = "x"\n'
    cfg = config(tmp_path, mounting)
    # the part turned 90 deg about z in the machine, the machine still
    r = rig(FixedPose(5.0, -3.0), MODEL, seed=31, odr_hz=52.0, gyro_full_scale_dps=250.0)
    store.save(
        tmp_path,
        CalibrationRecord(identity_of(r.info), gyro=GyroCalibration(bias_dps=tuple(BIAS), sigma_dps=0.002)),
    )
    pipe = Pipeline(cfg, r.info)  # type: ignore[arg-type]
    assert pipe.calibration.status()["state"] == "uncalibrated"  # a gyro-only record: no accel cal
    first = run(pipe, r, 0.5)
    want = MOUNT_90Z @ BIAS
    np.testing.assert_allclose(pipe.estimator.gyro_bias_dps, want, atol=1e-9)  # exactly the seed
    # 20 s at rest: the seeded EKF keeps the bias (its own estimate moves by noise only: 32 mdps per
    # sample over 1000 samples, 1 mdps) and the results report it. 0.01 dps: the at-rest bound.
    res = run(pipe, r, 20.0)
    # the seed is handed over once (CalibratedBatch.gyro_seed of the first batch), never again
    assert pipe.calibration.gyro_seed is None
    np.testing.assert_allclose(pipe.estimator.gyro_bias_dps, want, atol=0.01)
    np.testing.assert_allclose(res[-1].gyro_bias_dps[-1], want, atol=0.01)
    assert np.isfinite(first[-1].pitch_deg).all()
    r.close()
    # without a store the EKF starts from zero: the seed is what made the difference
    r2 = rig(FixedPose(5.0, -3.0), MODEL, seed=31, odr_hz=52.0, gyro_full_scale_dps=250.0)
    pipe2 = Pipeline(config(tmp_path / "none", mounting), r2.info)  # type: ignore[arg-type]
    run(pipe2, r2, 0.5)
    assert np.max(np.abs(np.asarray(pipe2.estimator.gyro_bias_dps) - want)) > 0.1
    r2.close()


def test_the_learnt_bias_against_temperature_is_stored_and_seeds_the_ekf_after_a_restart(
    tmp_path: Path,
) -> None:
    model = MODEL.replace(gyro_bias_tempco_dps_per_c=tuple(TEMPCO))
    cfg = config(tmp_path, "[calibration.gyro]\nsave_interval_s = 10\n")
    # at rest while the die warms 15 -> 45 degC over 120 s
    scn = FixedPose(5.0, -3.0).with_temperature(TemperatureRamp(15.0, 45.0, 120.0))
    r = rig(scn, model, seed=33, odr_hz=52.0, gyro_full_scale_dps=250.0, temperature_batch_hz=12.5)
    pipe = Pipeline(cfg, r.info)  # type: ignore[arg-type]
    assert pipe.calibration.gyro_seed is None and not store.store_path(tmp_path).exists()
    run(pipe, r, 121.0)
    r.close()
    rec = store.load(tmp_path, identity_of(r.info))
    assert rec is not None and rec.gyro is not None and rec.method == "none"
    # slope standard error: 26-sample window means of 32 mdps noise (6 mdps) in 6 bins of 5 degC
    # over 30 degC: ~1e-5 dps/degC; 2e-4 is 20 sigma and a twentieth of the tempco itself
    np.testing.assert_allclose(rec.gyro.tempco_dps_per_c, TEMPCO, atol=2e-4)
    assert len(rec.gyro.table) >= 5
    # restart at 40 degC: the EKF starts with the model's bias at 40 degC
    b40 = BIAS + TEMPCO * 15.0
    scn2 = FixedPose(-8.0, 4.0).with_temperature(TemperatureRamp(40.0, 20.0, 60.0))
    r2 = rig(scn2, model, seed=34, odr_hz=52.0, gyro_full_scale_dps=250.0, temperature_batch_hz=12.5)
    pipe2 = Pipeline(cfg, r2.info)  # type: ignore[arg-type]
    run(pipe2, r2, 0.5)
    # the model at 40 degC: intercept error ~2 mdps + slope error * 15 degC; 0.01 dps bound (the
    # issue's at-rest bound) holds where the bias moved 0.06 dps from 25 degC
    np.testing.assert_allclose(pipe2.estimator.gyro_bias_dps, b40, atol=0.01)
    assert np.max(np.abs(np.asarray(pipe2.estimator.gyro_bias_dps) - BIAS)) > 0.05
    # while it cools to 20 degC the stage feeds the EKF g - (b(T) - b(40)): the EKF's bias state
    # stays b(40) (within 0.01 dps, its at-rest noise and the model's error) instead of following
    # the 0.1 dps the die temperature moves the raw bias
    res = run(pipe2, r2, 60.0)
    r2.close()
    np.testing.assert_allclose(pipe2.estimator.gyro_bias_dps, b40, atol=0.01)
    assert res[-1].temperature_c == pytest.approx(20.0, abs=1.0)
    assert math.isfinite(float(res[-1].pitch_deg[-1]))
