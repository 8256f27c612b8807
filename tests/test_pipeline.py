"""Pipeline: calibration -> estimator, estimator choice, fault results; and the real driver + emulator."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd import pipeline as pl
from gatewayd.calibration.stage import CalibrationSettings, CalibrationStage
from gatewayd.config.schema import Config, EstimatorSettings
from gatewayd.estimators.dynamic import DynamicTilt
from gatewayd.estimators.result import ResultFlag
from gatewayd.estimators.static import StaticTilt
from gatewayd.sensors.base import SampleBatch, SensorInfo

ROOT = Path(__file__).resolve().parent.parent


def info(axes: int = 3) -> SensorInfo:
    chip = "ism330dhcx" if axes == 3 else "iis2iclx"
    return SensorInfo(chip=chip, bus="test", address=0x6A, accel_axes=axes, has_gyro=axes == 3, odr_hz=104.0,
                      accel_full_scale_g=2.0, accel_sensitivity_g_per_lsb=0.061e-3, gyro_full_scale_dps=500.0)


def up_of(pitch_deg: float, roll_deg: float) -> np.ndarray:
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([math.sin(p), math.cos(p) * math.sin(r), math.cos(p) * math.cos(r)])


def test_make_estimator_static() -> None:
    assert isinstance(pl.make_estimator(EstimatorSettings(), info(2)), StaticTilt)


def test_make_estimator_dynamic_with_a_gyro() -> None:
    est = pl.make_estimator(EstimatorSettings(mode="dynamic"), info(3))
    assert isinstance(est, DynamicTilt)  # the EKF is part of every build: no availability probe


def test_dynamic_needs_a_gyro() -> None:
    with pytest.raises(ValueError, match="gyro"):
        pl.make_estimator(EstimatorSettings(mode="dynamic"), info(2))


def test_unknown_mode() -> None:
    with pytest.raises(ValueError, match=r"estimator\.mode"):
        pl.make_estimator(EstimatorSettings(mode="magic"), info(3))


def test_pipeline_mode_override() -> None:
    p = pl.Pipeline(Config(), info(3), mode="static")
    assert p.mode == "static" and isinstance(p.estimator, StaticTilt)


def test_calibration_bias_and_matrix_are_applied() -> None:
    # x_raw = M^-1 u + b: the stage must give back u, and so the pose
    u = up_of(25.0, -40.0)
    m = np.array([[1.02, 0.01, 0.0], [0.0, 0.98, -0.02], [0.01, 0.0, 1.01]])
    b = np.array([0.012, -0.008, 0.02])
    raw = np.linalg.solve(m, u) + b
    cal = CalibrationSettings(accel_bias_g=tuple(b), accel_matrix=tuple(map(tuple, m)),
                              gyro_bias_dps=(0.5, -0.25, 1.0))
    p = pl.Pipeline(Config(), info(3), calibration=CalibrationStage(cal, info(3)))
    res = p.update(SampleBatch(t=np.arange(3) / 104.0, accel_g=np.tile(raw, (3, 1)),
                               gyro_dps=np.tile([0.5, -0.25, 1.0], (3, 1))))
    np.testing.assert_allclose(res.pitch_deg, 25.0, atol=1e-9)
    np.testing.assert_allclose(res.roll_deg, -40.0, atol=1e-9)
    out = CalibrationStage(cal, info(3)).update(SampleBatch(t=np.zeros(1), accel_g=raw[None],
                                                            gyro_dps=np.array([[0.5, -0.25, 1.0]])))
    np.testing.assert_allclose(out.gyro_dps, 0.0, atol=1e-12)


def test_calibration_2axis_keeps_nan_z_out() -> None:
    m = ((1.02, 0.01, 0.3), (0.0, 0.98, 0.3), (0.0, 0.0, 1.0))  # z coefficients must not matter
    stage = CalibrationStage(CalibrationSettings(accel_bias_g=(0.01, 0.0, 0.0), accel_matrix=m), info(2))
    out = stage.update(SampleBatch(t=np.zeros(1), accel_g=np.array([[0.51, 0.2, np.nan]]), accel_axes=2))
    np.testing.assert_allclose(out.accel_g[0, :2], [1.02 * 0.5 + 0.01 * 0.2, 0.98 * 0.2])
    assert math.isnan(out.accel_g[0, 2])


def test_calibration_flags_reach_every_row(tmp_path: Path) -> None:
    # a state directory of its own: the default /var/lib/gatewayd may hold another part's store, or be
    # unreadable to this user (then the stage rightly flags CALIBRATION_INVALID)
    cfg = Config()
    cfg = dataclasses.replace(cfg, gateway=dataclasses.replace(cfg.gateway, state_dir=str(tmp_path)))
    p = pl.Pipeline(cfg, info(3))
    b = SampleBatch(t=np.arange(4) / 104.0, accel_g=np.tile(up_of(0, 0), (4, 1)))
    assert np.all(p.update(b).flags == 0)
    p.calibration.calibrating = True
    assert np.all(p.update(b).flags == int(ResultFlag.CALIBRATING))
    assert np.all(p.update(b).valid)  # calibrating is informational
    p.calibration.calibrating = False
    p.calibration.mark_invalid("stored calibration checksum mismatch")
    res = p.update(b)
    assert np.all(res.flags == int(ResultFlag.CALIBRATION_INVALID)) and not res.valid.any()
    p.calibration.set_settings(CalibrationSettings())
    assert np.all(p.update(b).flags == 0)


@pytest.mark.parametrize(("key", "value"), [
    ("accel_bias_g", (0.6, 0.0, 0.0)),
    ("accel_bias_g", (math.nan, 0.0, 0.0)),
    ("accel_matrix", ((3.0, 0, 0), (0, 1, 0), (0, 0, 1))),
    ("accel_matrix", ((1.0, 0.9, 0), (0, 1, 0), (0, 0, 1))),
    ("accel_matrix", ((1.0, 0.0), (0.0, 1.0))),
    ("gyro_bias_dps", (0.0, 200.0, 0.0)),
])
def test_calibration_rejects_implausible_values(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        CalibrationStage(dataclasses.replace(CalibrationSettings(), **{key: value}))


def test_fault_result_is_invalid_everywhere() -> None:
    res = pl.fault_result([1.0, 1.5], 42, ResultFlag.STALE, mode="static", temperature_c=31.0)
    assert len(res) == 2 and not res.valid.any()
    assert np.all(res.flags == int(ResultFlag.SENSOR_FAULT | ResultFlag.STALE))
    latest = res.latest()
    assert math.isnan(latest.pitch_deg) and math.isnan(latest.error_deg) and latest.sample_count == 43
    d = latest.as_dict()
    assert d["pitch_deg"] is None and d["up"] == [None, None, None]
    assert "SENSOR_FAULT" in d["flag_names"] and d["temperature_c"] == 31.0
    one = pl.fault_result(math.nan, 0)
    assert len(one) == 1 and one.latest().flags == ResultFlag.SENSOR_FAULT


def test_real_driver_on_emulator_matches_pose() -> None:
    """The whole chain with real parts: emulated IIS2ICLX registers -> driver FIFO decode -> pipeline."""
    from gatewayd.config.load import load_config
    from gatewayd.sensors.clock import ManualClock
    from gatewayd.sensors.open import make_driver, open_bus

    cfg = load_config(ROOT / "config" / "examples" / "emulator-fixed.toml")  # pitch 10, roll -20, ideal
    clock = ManualClock()
    driver = make_driver(cfg.sensor, open_bus(cfg.sensor, clock), clock)
    p = pl.Pipeline(cfg, driver.open())
    results = []
    for _ in range(40):  # 10 s of emulated time at 104 Hz
        clock.advance(0.25)
        results.append(p.update(driver.read_batch()))
    pitch = np.concatenate([r.pitch_deg for r in results])
    roll = np.concatenate([r.roll_deg for r in results])
    err = np.concatenate([r.error_deg for r in results])
    valid = np.concatenate([r.valid for r in results])
    assert len(pitch) > 900 and valid.all()
    # "ideal" errors: white noise and quantisation only. error_deg is the 1-sigma of the worst direction;
    # 6 sigma per sample over ~1000 samples and two angles is exceeded with probability ~1e-5
    assert np.all(np.abs(pitch - 10.0) <= 6 * err)
    assert np.all(np.abs(roll + 20.0) <= 6 * err)
    # no bias: the means are within 5 standard errors of the pose
    n = len(pitch)
    assert abs(pitch.mean() - 10.0) <= 5 * err.mean() / math.sqrt(n)
    assert abs(roll.mean() + 20.0) <= 5 * err.mean() / math.sqrt(n)


def test_slope_axes_follow_the_cia410_arithmetic() -> None:
    # theta = asin(X), psi = asin(Y) (AN5551 eq. 4-5); pitch = asin(X), roll = atan2(Y, Z) (eq. 8).
    # X = 0.5 -> theta = pitch = 30 deg; Y = sin(20 deg) with Z = cos(20 deg) cos(30 deg) -> psi = 20 deg.
    from gatewayd.config.schema import SlopeAxisSettings, SlopeSettings
    from gatewayd.estimators.result import TiltBatch
    from gatewayd.pipeline import slope_axes

    one = lambda v: np.array([float(v)])  # noqa: E731
    tb = TiltBatch(t=one(0), up=np.zeros((1, 3)), pitch_deg=one(30), roll_deg=one(22.8),
                   inclination_deg=one(0), theta_deg=one(30), psi_deg=one(20), phi_deg=one(0),
                   tilt_asin_deg=one(0),
                   tilt_acos_deg=one(0), tilt_atan_deg=one(0), error_deg=one(0),
                   flags=np.zeros(1, dtype=np.int64), temperature_c=25.0, first_count=0)
    long_deg, lat_deg = slope_axes(tb, SlopeSettings())
    assert (long_deg[0], lat_deg[0]) == (30.0, 20.0)
    s = SlopeSettings(source="pitch_roll",
                      longitudinal=SlopeAxisSettings(invert=True, offset_deg=5.0),
                      lateral=SlopeAxisSettings(offset_deg=-2.0, differential_offset_deg=0.5))
    long_deg, lat_deg = slope_axes(tb, s)
    assert long_deg[0] == -30.0 + 5.0 and lat_deg[0] == pytest.approx(22.8 - 2.0 + 0.5)


def test_reconfigure_rebuilds_only_what_the_change_touches() -> None:
    # A slope write (zero-set, preset, an SDO offset) must keep the calibration stage (a runtime run in
    # progress, the learnt gyro bias) and the estimator's filter state; an estimator change rebuilds it.
    cfg = Config()
    p = pl.Pipeline(cfg, info(3))
    stage, est = p.calibration, p.estimator
    slope = dataclasses.replace(cfg.slope, longitudinal=dataclasses.replace(cfg.slope.longitudinal,
                                                                               offset_deg=-3.0))
    assert p.reconfigure(dataclasses.replace(cfg, slope=slope)) == []
    assert p.calibration is stage and p.estimator is est and p.config.slope.longitudinal.offset_deg == -3.0
    a = np.tile(up_of(10.0, 0.0), (32, 1))
    tb = p.update(SampleBatch(t=np.arange(32) / 104.0, accel_g=a, accel_axes=3))
    assert tb.slope_long_deg[-1] == pytest.approx(tb.theta_deg[-1] - 3.0)  # the new offset is in effect
    est_cfg = dataclasses.replace(cfg, slope=slope,
                                  estimator=dataclasses.replace(cfg.estimator, average_samples=4))
    assert p.reconfigure(est_cfg) == ["estimator"]
    assert p.calibration is stage and p.estimator is not est and p.estimator.settings.average_samples == 4
