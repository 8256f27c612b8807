"""3-axis (ISM330DHCX) calibration on the emulator: 6-position tumble, ellipsoid, gyro bias at rest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.calibration.ellipsoid import Ellipsoid3D
from gatewayd.calibration.gyro import GyroBias
from gatewayd.calibration.stage import CalibrationSettings, CalibrationStage
from gatewayd.calibration.windows import Windower
from gatewayd.emulator.scenarios import FixedPose, SlowSweep
from gatewayd.emulator.temperature import TemperatureRamp
from tests.calibration_cases import (
    MODEL_3AXIS,
    best_rotation,
    random_pose_errors,
    random_pose_ups,
    runtime_run,
)
from tests.calibration_rig import rig, tumble

MODEL = MODEL_3AXIS


def test_six_position_max_tilt_error_over_random_orientations() -> None:
    tb, r = tumble(MODEL, dwell_s=4.0)
    r.close()
    fit, residuals = tb.fit()
    assert fit.quality in ("GOOD", "OK")
    assert max(residuals.values()) < 0.1  # mg: 4 s means (54 µg) plus the nonlinearity a line leaves
    stage = CalibrationStage(
        CalibrationSettings(accel_bias_g=tuple(fit.bias_g), accel_matrix=tuple(map(tuple, fit.matrix)))
    )
    before = random_pose_errors(None)
    after = random_pose_errors(stage)
    assert before.max() > 0.3  # ~10 mg offsets and 1 % scale errors: several tenths of a degree raw
    # acceptance bound 0.05 deg; what is left: 1 s means of 387 µg noise (0.003 deg) and the cubic
    # nonlinearity (0.1 % FS typical: 0.25 mg at 1 g, 0.014 deg) a linear model cannot remove
    assert after.max() <= 0.05


def test_ellipsoid_from_many_still_poses_and_refusal_with_few() -> None:
    rng = np.random.default_rng(5)
    tb = Ellipsoid3D(noise_g=387e-6 / math.sqrt(26))
    a_true = np.diag([1.01, 0.99, 1.005]) @ np.array([[1, 0.01, 0.005], [0.0, 1, -0.008], [0, 0, 1]])
    b = np.array([0.01, -0.008, 0.012])
    for _ in range(5):  # five poses: UNKNOWN
        u = rng.normal(size=3)
        tb.add(a_true @ (u / np.linalg.norm(u)) + b)
    assert tb.fit().quality == "UNKNOWN"
    for _ in range(40):
        u = rng.normal(size=3)
        tb.add(a_true @ (u / np.linalg.norm(u)) + b + rng.normal(0, 76e-6, 3))
    fit = tb.fit()
    assert fit.quality == "GOOD", fit.reason
    np.testing.assert_allclose(fit.bias_g, b, atol=1e-4)  # 76 µg point noise over ~20 poses: ~3 sigma
    # triangular frame: M = A^-1 exactly when A is upper-triangular (the convention it assumes)
    np.testing.assert_allclose(fit.matrix, np.linalg.inv(a_true), atol=3e-4)
    # all poses on one great circle: the third axis is unseen, POOR at best
    tb2 = Ellipsoid3D()
    for ang in np.radians(np.arange(0, 360, 20)):
        tb2.add(a_true @ np.array([math.cos(ang), math.sin(ang), 0.0]) + b)
    assert tb2.fit().quality in ("UNKNOWN", "POOR")


def test_gyro_bias_at_rest_within_0_01_dps_after_10_s() -> None:
    r = rig(FixedPose(10.0, -5.0), MODEL, seed=17, gyro_full_scale_dps=250.0)
    gb = GyroBias(noise_dps=5e-3 * math.sqrt(1.6 * 26))
    win = Windower(26)
    for b in r.read(10.0):
        for w in win.feed(b.t, b.accel_g, b.gyro_dps, b.temperature_c):
            gb.update(w, w.n / 52.0)
    assert gb.rest_time_s >= 9.0
    bias = gb.bias_at(25.0)
    assert bias is not None
    # acceptance 0.01 dps; white noise of 32 mdps per sample over 520 samples: 1.4 mdps (1 sigma),
    # plus the gyro sensitivity/cross-axis of a still device (no rate: nothing)
    np.testing.assert_allclose(bias, (0.35, -0.2, 0.12), atol=0.01)
    # moving: not still, the estimate is held
    r2 = rig(SlowSweep((0.0, 0.0), 20.0, 4.0), MODEL, seed=18, gyro_full_scale_dps=250.0)
    for b in r2.read(4.0):
        for w in win.feed(b.t, b.accel_g, b.gyro_dps, b.temperature_c):
            gb.update(w, w.n / 52.0)
    assert not gb.at_rest
    np.testing.assert_allclose(gb.bias_at(25.0), bias, atol=1e-12)


def test_gyro_bias_against_temperature_is_learnt() -> None:
    model = MODEL.replace(gyro_bias_tempco_dps_per_c=(0.004, -0.002, 0.001))
    scn = FixedPose().with_temperature(TemperatureRamp(15.0, 45.0, 120.0))
    r = rig(scn, model, seed=19, gyro_full_scale_dps=250.0, temperature_batch_hz=12.5)
    gb = GyroBias(noise_dps=5e-3 * math.sqrt(1.6 * 26))
    win = Windower(26)
    for b in r.read(120.0):
        for w in win.feed(b.t, b.accel_g, b.gyro_dps, b.temperature_c):
            gb.update(w, w.n / 52.0)
    b0, t0, k = gb.model()
    # slope standard error ~ 1.4 mdps / sqrt(12) per bin / 30 degC: ~1e-5 dps/degC; bound 10x
    np.testing.assert_allclose(k, (0.004, -0.002, 0.001), atol=2e-4)
    np.testing.assert_allclose(
        b0 + k * (40.0 - t0),
        np.array((0.35, -0.2, 0.12)) + np.array((0.004, -0.002, 0.001)) * 15.0,
        atol=0.01,
    )


@pytest.mark.parametrize(("n", "one_plane", "quality"), [(5, False, "UNKNOWN"), (24, True, "POOR")])
def test_runtime_ellipsoid_without_diversity_is_not_applied(n: int, one_plane: bool, quality: str) -> None:
    stage, out = runtime_run(n, one_plane)
    assert out["applied"] is False
    assert out["last_run"]["quality"] == quality, out["last_run"]  # type: ignore[index]
    assert stage.record is None and stage.settings.accel_bias_g == (0.0, 0.0, 0.0)


def test_runtime_ellipsoid_from_still_poses_on_a_typical_device() -> None:
    stage, out = runtime_run(24)
    assert out["applied"] is True and out["quality"] == "GOOD", out
    before = random_pose_errors(None)
    meas, true = random_pose_ups(stage)
    after = random_pose_errors(stage)
    # gravity alone cannot see a rotation of the sensor frame: what the fit leaves is one fixed
    # rotation, as large as the antisymmetric part of the cross-axis the triangular frame does not
    # model (this device: 0.6 % -> 0.35 deg). With it removed, the rest is bias, scale and
    # non-orthogonality left over: 1 s means (0.55 mg / sqrt(104): 0.003 deg) and the cubic
    # nonlinearity (0.014 deg) -> 0.05 deg, the 6-position bound.
    q = best_rotation(meas, true)
    residual = np.degrees(
        np.arccos(np.minimum(1.0, np.sum((meas @ q.T) * true, 1) / np.linalg.norm(meas, axis=1)))
    )
    angle = np.degrees(np.arccos((np.trace(q) - 1.0) / 2.0))
    assert before.max() > 1.0  # ~7 mg offsets, 1 % cross-axis: 1.5 deg raw
    assert after.max() < 0.5 < before.max() / 3  # the shape errors are gone, the frame rotation is not
    assert residual.max() <= 0.05
    assert angle < 0.8  # the largest cross-axis term of the device is 1.4 %
    # the magnitude is right everywhere: |a| = 1 g to the residual of the fit (poses were still)
    np.testing.assert_allclose(np.linalg.norm(meas, axis=1), 1.0, atol=5e-4)  # 0.5 mg: nonlinearity
