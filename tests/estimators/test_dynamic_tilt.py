"""DynamicTilt on synthetic motion: bias convergence at rest, chunking, gaps, gyro saturation, emulator."""

from __future__ import annotations

import math

import numpy as np

from gatewayd.estimators.dynamic import DynamicTilt
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings
from gatewayd.estimators.result import ResultFlag
from gatewayd.sensors.base import SampleBatch, SensorInfo

ODR = 416.0
RNG = np.random.default_rng(3)
ACC_NOISE_G = 0.0016  # ISM330DHCX ~80 ug/sqrt(Hz) at ODR/2 bandwidth: ~1.2 mg rms, rounded up
GYRO_NOISE_DPS = 0.07  # 5 mdps/sqrt(Hz) * sqrt(208 Hz)


def info(gyro_fs: float = 2000.0) -> SensorInfo:
    return SensorInfo(chip="ism330dhcx", bus="test", address=0x6B, accel_axes=3, has_gyro=True, odr_hz=ODR,
                      accel_full_scale_g=4.0, accel_sensitivity_g_per_lsb=0.122e-3,
                      gyro_full_scale_dps=gyro_fs, gyro_sensitivity_dps_per_lsb=0.07)


def rotate(v: np.ndarray, axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Rodrigues: rotate vector v about unit axis by each angle (rad)."""
    k = axis / np.linalg.norm(axis)
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1 - c)


def synth(duration_s: float, rate_dps: np.ndarray, bias_dps: np.ndarray, up0: np.ndarray,
          rest_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Constant body rate after `rest_s` of rest; gravity in the sensor frame turns as u' = u x w."""
    n = int(duration_s * ODR)
    t = np.arange(n) / ODR
    moving = np.clip(t - rest_s, 0.0, None)
    w = np.asarray(rate_dps, float)
    wn = np.linalg.norm(w)
    up = np.tile(up0 / np.linalg.norm(up0), (n, 1)) if wn == 0 else rotate(up0 / np.linalg.norm(up0), -w,
                                                                            np.radians(wn * moving))
    gyro = np.where((t >= rest_s)[:, None], w, 0.0) + bias_dps + RNG.normal(0, GYRO_NOISE_DPS, (n, 3))
    acc = up + RNG.normal(0, ACC_NOISE_G, (n, 3))
    return t, acc, gyro, up


def err_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, 1), -1, 1)))


def run(f: DynamicTilt, t, acc, gyro, step: int = 50):
    outs = [f.update(SampleBatch(t=t[i:i + step], accel_g=acc[i:i + step], gyro_dps=gyro[i:i + step]))
            for i in range(0, len(t), step)]
    return outs


def cat(outs, name):
    return np.concatenate([getattr(o, name) for o in outs])


def test_gyro_bias_converges_at_rest_and_tilt_is_exact():
    bias = np.array([0.8, -0.5, 1.2])
    t, acc, gyro, up = synth(20.0, np.zeros(3), bias, np.array([0.3, -0.2, 0.93]))
    f = DynamicTilt(DynamicTiltSettings(), info())
    outs = run(f, t, acc, gyro)
    d = f.diagnostics()
    # Rest detector (1.5 s) then the at-rest bias update averages ~18 s of 0.07 dps noise: the estimate
    # should be within a few mdps; 0.02 dps leaves room and still catches a broken bias path (1 dps).
    assert np.allclose(d.gyro_bias_dps, bias, atol=0.02), d.gyro_bias_dps
    assert d.at_rest
    flags = cat(outs, "flags")
    assert flags[-1] & ResultFlag.AT_REST and flags[-1] & ResultFlag.DYNAMIC
    assert not flags[-1] & ResultFlag.SETTLING
    # At rest the direct path (block-mean accelerometer, 0.1 deg trust) holds the tilt: 1.6 mg of noise
    # is 0.09 deg per sample, averaged over many 14-sample blocks it is ~0.01 deg (measured max 0.013
    # after 2 s; 0.21 deg in the first 2 s while 1.2 dps of bias is unlearnt). 0.05 deg catches the old
    # 0.05-0.25 deg wander of the low-pass-only filter, and a wrong bias sign or frame (degrees).
    e = err_deg(cat(outs, "up"), up)
    assert e[int(2 * ODR):].max() < 0.05
    assert np.allclose(cat(outs, "gyro_bias_dps")[-1], bias, atol=0.02)


def test_rotation_with_bias_tracks_and_outputs_are_consistent():
    t, acc, gyro, up = synth(30.0, np.array([20.0, 35.0, -15.0]), np.array([0.5, -0.4, 0.3]),
                             np.array([0.0, 0.0, 1.0]), rest_s=10.0)
    f = DynamicTilt(DynamicTiltSettings(), info())
    outs = run(f, t, acc, gyro)
    e = err_deg(cat(outs, "up"), up)
    # bias learnt in the 10 s rest; pure rotation, no external acceleration: the gyro carries the tilt,
    # the residual is the 0.07 dps noise integrated plus 1.6 mg accel noise; 0.3 deg catches a sign or
    # frame error (those give tens of degrees within seconds at 45 dps)
    assert e[int(10 * ODR):].max() < 0.3
    b = outs[-1]
    q = b.quaternion
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    ux, uy, uz = b.up.T
    assert np.allclose(b.pitch_deg, np.degrees(np.arcsin(ux)))
    assert np.allclose(b.roll_deg, np.degrees(np.arctan2(uy, uz)))
    assert np.allclose(b.inclination_deg, np.degrees(np.arccos(uz)))
    r = b.latest()
    assert r.mode == "dynamic" and r.valid and r.quaternion is not None and r.gyro_bias_dps is not None
    assert 0.0 < r.error_deg < 2.0


def test_result_does_not_depend_on_chunking():
    t, acc, gyro, _ = synth(12.0, np.array([10.0, -25.0, 5.0]), np.array([0.3, 0.2, -0.1]),
                            np.array([0.2, 0.1, 0.97]), rest_s=3.0)
    ref = None
    for step in (1, 7, 64, len(t)):
        if step == 1:
            t1, a1, g1 = t[:1500], acc[:1500], gyro[:1500]  # per-sample calls are slow: a prefix
        else:
            t1, a1, g1 = t, acc, gyro
        f = DynamicTilt(DynamicTiltSettings(), info())
        outs = run(f, t1, a1, g1, step)
        q = cat(outs, "quaternion")
        if ref is None:
            ref = q
        # the same arithmetic in the same order whatever the batch boundaries: bit-identical
        assert np.array_equal(q[:len(ref)], ref[:len(q)])


def test_timestamp_gap_is_bridged_and_long_gap_restarts():
    t, acc, gyro, up = synth(16.0, np.array([0.0, 30.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                             rest_s=4.0)
    cut = slice(int(8 * ODR), int(8.1 * ODR))  # 0.1 s of samples lost while rotating at 30 dps
    keep = np.ones(len(t), bool)
    keep[cut] = False
    f = DynamicTilt(DynamicTiltSettings(), info())
    outs = run(f, t[keep], acc[keep], gyro[keep])
    flags = cat(outs, "flags")
    gap_rows = np.flatnonzero(flags & ResultFlag.TIMESTAMP_GAP)
    assert len(gap_rows) == 1 and gap_rows[0] == cut.start
    e = err_deg(cat(outs, "up"), up[keep])
    # constant rate across the gap: the zero-order hold over 0.1 s is exact but for noise
    assert e[cut.start:].max() < 0.3
    assert f.diagnostics().restarts == 0

    cut2 = slice(int(8 * ODR), int(10 * ODR))  # 2 s > max_gap_s: unknown motion (60 deg turned)
    keep = np.ones(len(t), bool)
    keep[cut2] = False
    f = DynamicTilt(DynamicTiltSettings(), info())
    outs = run(f, t[keep], acc[keep], gyro[keep])
    assert f.diagnostics().restarts == 1
    e = err_deg(cat(outs, "up"), up[keep])
    # restarted from the accelerometer: no external acceleration here, so it is right at once (<0.5 deg)
    assert e[cut2.start + 5:].max() < 0.5


def test_gyro_saturation_is_flagged_and_recovered():
    fs = 250.0
    n = int(20 * ODR)
    t = np.arange(n) / ODR
    # 2 s of rest, then a 0.5 s spin at 600 dps about x (beyond a 250 dps full scale), then rest
    rate = np.where((t >= 5.0) & (t < 5.5), 600.0, 0.0)
    ang = np.radians(np.cumsum(rate) / ODR)
    up = rotate(np.array([0.0, 0.0, 1.0]), np.array([-1.0, 0.0, 0.0]), ang)
    acc = up + RNG.normal(0, ACC_NOISE_G, (n, 3))
    gyro = np.zeros((n, 3))
    gyro[:, 0] = np.minimum(rate, fs)  # the chip clips at full scale
    gyro += RNG.normal(0, GYRO_NOISE_DPS, (n, 3))
    f = DynamicTilt(DynamicTiltSettings(), info(gyro_fs=fs))
    outs = run(f, t, acc, gyro)
    flags = cat(outs, "flags")
    sat = (flags & ResultFlag.SATURATED) != 0
    assert sat[int(5.0 * ODR) + 2:int(5.5 * ODR) - 2].all() and not sat[:int(5 * ODR)].any()
    assert bool(outs[-1].valid[-1])
    e = err_deg(cat(outs, "up"), up)
    # not vacuous: the clipped gyro misses (600 - 250) dps * 0.5 s = 175 deg of the turn
    missed = np.radians(np.cumsum(gyro[:, 0]) / ODR)[int(5.6 * ODR)] - ang[int(5.6 * ODR)]
    assert abs(np.degrees(missed)) > 170.0
    # The missed angle enters the covariance at the first clean Kalman block (1/30 s after the clip),
    # the accelerometer is quiet at rest, so the direct path re-levels at once: within 0.2 s of the
    # clip the error is the at-rest noise level (1.6 mg ~ 0.1 deg per sample, averaged); 0.5 deg
    # catches a slow re-level (the old defect: ~6 deg after 4.5 s).
    assert e[int(5.7 * ODR):].max() < 0.5, e[int(5.7 * ODR):].max()
    # the missed rotation must not be taken for gyro bias (the old defect: -3.9 dps at the next rest);
    # the rest update averages ~14 s of 0.07 dps noise: a few mdps, 0.02 dps bound
    assert np.abs(f.gyro_bias_dps).max() < 0.02, f.gyro_bias_dps


def test_vibration_scenario_from_emulator_physics():
    from gatewayd.emulator import scenarios as motion
    from gatewayd.emulator.errors import ErrorModel
    from gatewayd.emulator.physics import SensorPhysics

    scn = motion.Vibration(pitch_deg=10.0, roll_deg=5.0)  # 50 Hz, 0.25 g vertical
    typ = ErrorModel.typical("ism330dhcx", seed=8)
    model = ErrorModel.ideal("ism330dhcx").replace(
        **{f"gyro_{k}": getattr(typ.gyro, k) for k in ("bias_dps", "sensitivity_error", "cross_axis")})
    phys = SensorPhysics(scn, model, seed=8)
    t = np.arange(int(30 * ODR)) / ODR
    s = phys.sample(t, ODR)
    f = DynamicTilt(DynamicTiltSettings(), info())
    outs = run(f, t, s.accel_g, s.gyro_dps, step=256)
    e = err_deg(cat(outs, "up"), phys.truth(t).up)
    rmse = math.sqrt(np.mean(e[int(10 * ODR):] ** 2))
    # The vibration never lets the rest detector fire, so the gyro bias is learnt in motion only;
    # benchmarks/fusion.py measures ~0.9 deg (60 s run). 1.5 deg catches a regression to the
    # no-bias behaviour (~5 deg with this device's bias).
    assert rmse < 1.5, rmse
    assert (cat(outs, "flags")[int(10 * ODR):] & ResultFlag.EXTERNAL_ACCEL).mean() > 0.9
