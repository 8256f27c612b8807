"""Emulator scenarios through the real register path: physics -> ISM330DHCX chip model -> real driver.

Shared by `benchmarks/fusion.py` and the tests so both measure the same thing. The samples a filter
sees are what the daemon would see: FIFO words decoded by `gatewayd.sensors.ism330dhcx`, timestamps
from the FIFO (25 us ticks), quantised at the configured full scale, start-up settling dropped. The
truth is the scenario evaluated at each sample's exact grid instant (the chip model's own clock).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gatewayd.config.schema import SensorSettings
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.kinematics import PoseScenario
from gatewayd.emulator.physics import SensorPhysics
from gatewayd.emulator.scenarios import Shocks, SolarTrackerDay, Vehicle, Vibration
from gatewayd.sensors.base import SampleBatch, SensorInfo
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.open import make_driver


@dataclass(frozen=True)
class EmulatedRun:
    """Driver output of one scenario: the batches as read, and the truth per sample."""

    name: str
    info: SensorInfo
    batches: list[SampleBatch]
    t: np.ndarray  # driver timestamps (FIFO), s
    accel_g: np.ndarray
    gyro_dps: np.ndarray
    up_true: np.ndarray  # (N, 3), at each sample's true instant


def scenarios() -> dict[str, PoseScenario]:
    """The issue's four emulator scenarios (vehicle, 50 Hz vibration, shocks, tracker with bumps)."""
    return {
        "vehicle (braking, cornering, bumps)": Vehicle(grade_deg=3.0),
        "vibration 50 Hz 0.25 g": Vibration(pitch_deg=10.0, roll_deg=5.0),
        "shocks 10 g every 0.7 s": Shocks(),
        "solar tracker + wind bumps": SolarTrackerDay(time_scale=720.0, start_h=6.0, wind_deg=1.5),
    }


def device_model(seed: int) -> ErrorModel:
    """Accelerometer as after calibration (noise only), gyro as a typical device off the reel.

    Accelerometer offsets would floor every filter alike at ~1-2 deg and are the calibration stage's
    job, not the fusion's; the gyro's typical bias, scale and cross-axis errors are the fusion's job.
    """
    typ = ErrorModel.typical("ism330dhcx", seed=seed)
    return ErrorModel.ideal("ism330dhcx").replace(
        **{f"gyro_{k}": getattr(typ.gyro, k) for k in ("bias_dps", "sensitivity_error", "cross_axis")})


def run_scenario(name: str, scenario: PoseScenario, duration_s: float, *, seed: int = 7,
                 odr_hz: float = 416.0, accel_fs_g: float = 16.0, gyro_fs_dps: float = 2000.0,
                 read_every_s: float = 0.05) -> EmulatedRun:
    """Run ``scenario`` for ``duration_s`` through the chip model and the real driver (manual clock)."""
    settings = SensorSettings(chip="ism330dhcx", address=0x6B, odr_hz=odr_hz, accel_full_scale_g=accel_fs_g,
                              gyro_full_scale_dps=gyro_fs_dps, fifo_watermark=16)
    clock = ManualClock()
    source = SensorPhysics(scenario, device_model(seed), seed=seed)
    bus = make_emulated_bus(settings, clock, source)
    chip = bus.chips[settings.address]
    drv = make_driver(settings, bus, clock)
    info = drv.open()
    batches: list[SampleBatch] = []
    try:
        for _ in range(round(duration_s / read_every_s)):
            clock.advance(read_every_s)
            b = drv.read_batch()
            if len(b):
                batches.append(b)
        t_first, f_xl = chip.sample_instant(0), chip._xl.f  # chip-model ground truth
    finally:
        drv.close()
    t = np.concatenate([b.t for b in batches])
    acc = np.concatenate([b.accel_g for b in batches])
    gyr = np.concatenate([b.gyro_dps for b in batches])
    # the driver's sample times are on the chip model's clock already (it anchors the timestamp counter's
    # zero to the clock, as the kernel's ts_ref does); snap to the sample grid (the tick floor is < 1 tick,
    # far below half a sample period)
    t_true = t_first + np.round((t - t_first) * f_xl) / f_xl
    up = source.truth(t_true).up
    return EmulatedRun(name, info, batches, t, acc, gyr, up)
