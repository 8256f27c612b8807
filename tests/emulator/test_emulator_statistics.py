"""The physics' statistics END TO END: SensorPhysics -> chip model -> bus -> the real driver.

What the analog-level tests (test_emulator_physics.py) show must survive the chip's quantisation and
FIFO and the driver's decoding. Bounds: a mean of n samples has standard error sigma/sqrt(n), an RMS
1/sqrt(2n) relative; quantisation adds LSB^2/12 of variance and, dithered by >= 1 LSB of noise, no
bias beyond ~0.1 LSB. Bounds are >= 4 standard errors; the runs are seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.physics import SensorPhysics
from gatewayd.emulator.scenarios import FixedPose, SlowSweep
from gatewayd.emulator.temperature import TemperatureRamp
from gatewayd.sensors.base import SampleBatch
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.open import make_driver
from gatewayd.sensors.settings import EmulatorSettings, SensorSettings

LSB_G = {0.5: 0.015e-3, 2.0: 0.061e-3}  # IIS2ICLX mg/LSB at 0.5 g and 2 g (registers.ACCEL_FS)


def acquire(physics: SensorPhysics, seconds: float, step: float = 0.25, **kw: object) -> list[SampleBatch]:
    """Open the real driver on an emulated chip fed by ``physics``; read a batch every ``step``."""
    chip = physics.chip
    settings = SensorSettings(chip=chip, emulator=EmulatorSettings(), **kw)
    clock = ManualClock()
    bus = make_emulated_bus(settings, clock, physics)
    drv = make_driver(settings, bus, clock)
    drv.open()
    out = []
    for _ in range(round(seconds / step)):
        clock.advance(step)
        out.append(drv.read_batch())
    drv.close()
    return out


def mean_tol(sigma: float, n: int, lsb: float) -> float:
    """5 standard errors of a mean of n samples plus the 0.1 LSB a dithered quantiser may leave."""
    return 5 * sigma / math.sqrt(n) + 0.1 * lsb


def accel_of(batches: list[SampleBatch]) -> np.ndarray:
    return np.concatenate([b.accel_g for b in batches])


def test_noise_rms_through_the_driver_at_52_and_833_hz() -> None:
    for odr, seconds, step in ((52.0, 300.0, 1.0), (833.0, 20.0, 0.1)):
        phys = SensorPhysics(FixedPose(), ErrorModel.ideal("iis2iclx"), seed=3)
        a = accel_of(acquire(phys, seconds, step, odr_hz=odr, accel_full_scale_g=0.5))
        n = a.shape[0]
        assert n == pytest.approx(odr * seconds - 2, abs=2)  # every sample but the 2 settling ones
        sigma = 15e-6 * math.sqrt(1.6 * odr / 2.0)  # AN5551 eq. 13: 96.7 µg at 52 Hz, 387 µg at 833 Hz
        expect = math.hypot(sigma, LSB_G[0.5] / math.sqrt(12.0))  # plus quantisation at 15 µg/LSB
        rms = a[:, :2].std(axis=0)
        # n = 15600 / 16660: RMS standard error 0.57 %; bound 3 %
        np.testing.assert_allclose(rms, expect, rtol=0.03)
        np.testing.assert_allclose(a[:, :2].mean(axis=0), 0.0, atol=mean_tol(sigma, n, LSB_G[0.5]))
        assert np.all(np.isnan(a[:, 2]))  # 2-axis part: no z


@pytest.mark.parametrize(("pitch", "roll", "axis", "sign"), [(90, 0, 0, 1), (-90, 0, 0, -1), (0, 90, 1, 1),
                                                              (0, -90, 1, -1)])
def test_pinned_offset_and_sensitivity_through_the_driver(pitch: float, roll: float, axis: int,
                                                          sign: int) -> None:
    """The calibration issue's device: +8/-8 mg offsets, +2 %/-2 % sensitivity, at the four 1 g poses."""
    model = ErrorModel.ideal("iis2iclx", accel_bias_mg=(8.0, -8.0, 0.0),
                             accel_sensitivity_error=(0.02, -0.02, 0.0))
    phys = SensorPhysics(FixedPose(pitch, roll), model, seed=5)
    a = accel_of(acquire(phys, 40.0, 0.5))  # 2 g full scale: 1.028 g fits
    n = a.shape[0]
    gain = (1.02, 0.98)[axis]
    expect = np.array([0.008, -0.008])
    expect[axis] += sign * gain
    sigma = 15e-6 * math.sqrt(1.6 * 26.0)
    # mean of n ~ 2080 samples: 5 standard errors (11 µg) plus 0.1 LSB residual quantisation bias
    np.testing.assert_allclose(a[:, :2].mean(axis=0), expect, atol=mean_tol(sigma, n, LSB_G[2.0]))


def test_offset_temperature_drift_through_the_driver() -> None:
    """0.02 mg/°C (AN5551 typical) over a 25 -> 105 °C ramp: slope recovered from the driver's data."""
    scn = FixedPose().with_temperature(TemperatureRamp(25.0, 105.0, 80.0))
    model = ErrorModel.ideal("iis2iclx", accel_bias_tempco_mg_per_c=(0.02, -0.02, 0.0))
    batches = acquire(SensorPhysics(scn, model, seed=8), 80.0, 0.25, accel_full_scale_g=0.5,
                      temperature_batch_hz=52.0)
    temp = np.concatenate([np.full(len(b), b.temperature_c) for b in batches])
    a = accel_of(batches)
    assert temp.min() < 26.0 and temp.max() > 104.0  # the die temperature made it through the FIFO
    slope = np.polyfit(temp, a[:, 0], 1)[0] * 1e3, np.polyfit(temp, a[:, 1], 1)[0] * 1e3
    # slope standard error: sigma / (sqrt(n) std(T)) = 0.097 mg / (64 * 23 °C) = 6.6e-5 mg/°C; the
    # batch temperature lags its samples by < 0.25 s (0.25 °C, a constant offset: no slope error).
    # Bound 3 % = 9 standard errors.
    np.testing.assert_allclose(slope, (0.02, -0.02), rtol=0.03)
    # total drift at 105 °C: AN5551 §5's ±1.6 mg
    hot = temp > 104.5
    assert a[hot, 0].mean() * 1e3 == pytest.approx(1.6, abs=0.05)


def test_gyro_noise_and_bias_through_the_ism330dhcx_driver() -> None:
    model = ErrorModel.ideal("ism330dhcx", gyro_bias_dps=(0.5, -0.25, 1.0))
    phys = SensorPhysics(FixedPose(), model, seed=4)
    batches = acquire(phys, 150.0, 0.5, gyro_full_scale_dps=250.0)
    g = np.concatenate([b.gyro_dps for b in batches])
    a = accel_of(batches)
    n = g.shape[0]
    sig_g = 5e-3 * math.sqrt(1.6 * 26.0)  # 32.2 mdps at 52 Hz
    lsb_g = 8.75e-3  # 250 dps full scale
    np.testing.assert_allclose(g.std(axis=0), math.hypot(sig_g, lsb_g / math.sqrt(12)), rtol=0.04)
    np.testing.assert_allclose(g.mean(axis=0), (0.5, -0.25, 1.0), atol=mean_tol(sig_g, n, lsb_g))
    sig_a = 60e-6 * math.sqrt(1.6 * 26.0)  # 387 µg, 2 g full scale (61 µg/LSB)
    np.testing.assert_allclose(a.std(axis=0), math.hypot(sig_a, LSB_G[2.0] / math.sqrt(12)), rtol=0.04)
    np.testing.assert_allclose(a.mean(axis=0), (0, 0, 1), atol=mean_tol(sig_a, n, LSB_G[2.0]))


def test_typical_device_reads_what_its_error_model_predicts() -> None:
    model = ErrorModel.typical("iis2iclx", 21)
    scn = FixedPose(20.0, -30.0)
    phys = SensorPhysics(scn, model, seed=21)
    a = accel_of(acquire(phys, 40.0, 0.5))
    tr = scn.truth(np.zeros(1))
    predicted = model.accel.apply(tr.specific_force_g, tr.temperature_c)[0, :2]
    truth = tr.specific_force_g[0, :2]
    n = a.shape[0]
    sigma = 15e-6 * math.sqrt(1.6 * 26.0)
    np.testing.assert_allclose(a[:, :2].mean(axis=0), predicted, atol=mean_tol(sigma, n, LSB_G[2.0]))
    # and the device is visibly not ideal: 8 mg offset and 2 % gain are 1-sigma draws
    assert np.max(np.abs(a[:, :2].mean(axis=0) - truth)) > 1e-3


def test_same_seed_same_samples_whatever_the_read_cadence() -> None:
    scn = SlowSweep((0.0, 0.0), 20.0, 15.0)

    def run(seed: int, step: float) -> np.ndarray:
        phys = SensorPhysics(scn, ErrorModel.typical("ism330dhcx", 2), seed=seed)
        batches = acquire(phys, 12.0, step, odr_hz=104.0)
        return np.hstack([accel_of(batches), np.concatenate([b.gyro_dps for b in batches])])

    a = run(7, 0.2)
    b = run(7, 0.3)  # other FIFO reads, so other chunks of sample() calls
    n = min(a.shape[0], b.shape[0])
    assert n > 1200
    np.testing.assert_array_equal(a[:n], b[:n])  # bit-identical raw words after decoding
    c = run(8, 0.2)
    assert np.std(c[:n, 0] - a[:n, 0]) > 1e-4  # another seed: other noise
