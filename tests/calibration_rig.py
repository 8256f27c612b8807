"""Test rig for the calibration tests: the real driver on an emulated chip with a pinned device."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gatewayd.calibration.fixture import Fixture, pose_rotation
from gatewayd.calibration.tumble import Tumble
from gatewayd.calibration.windows import accel_noise_sigma_g
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.physics import SensorPhysics
from gatewayd.sensors.base import SampleBatch, SensorDriver, SensorInfo
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.datasheet import accel_axes
from gatewayd.sensors.open import make_driver
from gatewayd.sensors.settings import EmulatorSettings, SensorSettings

# The IIS2ICLX: AN5551 Table 2 typical errors pinned with opposite signs, 1 % cross-axis
# (x sees 1 % of y, as in test_emulator_physics), 0.02 mg/degC offset drift.
PINNED_2AXIS: dict[str, Any] = dict(
    accel_bias_mg=(8.0, -8.0, 0.0),
    accel_sensitivity_error=(0.02, -0.02, 0.0),
    accel_cross_axis=((0.0, 0.01, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    accel_bias_tempco_mg_per_c=(0.02, -0.02, 0.0),
)


@dataclass
class Rig:
    driver: SensorDriver
    clock: ManualClock
    info: SensorInfo
    physics: SensorPhysics

    def read(self, seconds: float, step: float = 0.5) -> list[SampleBatch]:
        out = []
        for _ in range(max(1, round(seconds / step))):
            self.clock.advance(step)
            b = self.driver.read_batch()
            if len(b):
                out.append(b)
        return out

    def close(self) -> None:
        self.driver.close()


def rig(scenario: Any, model: ErrorModel, seed: int = 3, **sensor: Any) -> Rig:
    settings = SensorSettings(chip=model.chip, emulator=EmulatorSettings(), **sensor)
    clock = ManualClock()
    phys = SensorPhysics(
        scenario, model, seed=seed, lookahead_s=0.0 if isinstance(scenario, Fixture) else 0.5
    )
    bus = make_emulated_bus(settings, clock, phys)
    drv = make_driver(settings, bus, clock)
    info = drv.open()
    return Rig(drv, clock, info, phys)


def concat(batches: list[SampleBatch]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    t = np.concatenate([b.t for b in batches])
    a = np.concatenate([b.accel_g for b in batches])
    g = None if batches[0].gyro_dps is None else np.concatenate([b.gyro_dps for b in batches])
    return t, a, g


def tumble(
    model: ErrorModel,
    names: list[str] | None = None,
    dwell_s: float = 4.0,
    seed: int = 7,
    wrong: dict[str, str] | None = None,
) -> tuple[Tumble, Rig]:
    """Run the multi-position procedure on a fixture: move, settle 3 s, average ``dwell_s``."""
    axes = accel_axes(model.chip)
    fx = Fixture(pose_rotation("0" if axes == 2 else "z_up", axes))
    r = rig(fx, model, seed=seed)
    n = round(dwell_s * r.info.odr_hz)
    tb = Tumble(axes, noise_g=accel_noise_sigma_g(model.chip, r.info.bandwidth_hz) / math.sqrt(n))
    for name in names or tb.required:
        pose = (wrong or {}).get(name, name)
        fx.move_to(r.clock.now(), pose_rotation(pose, axes), 2.0)
        r.read(3.0)
        _, a, _ = concat(r.read(dwell_s))
        tb.record(name, a.mean(axis=0), a.std(axis=0), a.shape[0], 25.0)
    return tb, r


def wrap180(x: np.ndarray) -> np.ndarray:
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def window_means(t: np.ndarray, a: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    k = (t.shape[0] // n) * n
    return t[:k].reshape(-1, n).mean(axis=1), a[:k].reshape(-1, n, a.shape[1]).mean(axis=1)
