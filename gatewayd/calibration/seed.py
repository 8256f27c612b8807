"""The gyro seed: what the calibration stage hands the dynamic estimator, and how it keeps learning.

The gyro bias belongs to the dynamic estimator's state (DynamicTilt estimates it while it runs), so
the stage does not keep subtracting it; it hands it over. At the first batch with gyro data after a
start or a re-arm, `GyroSeeding.feed` makes a `GyroSeed`: R b_g(T_0) in the machine frame with its
uncertainty, b_g the stored bias or the learnt bias-against-temperature model (MotionGT) at the die
temperature of that moment. It travels with that batch (`CalibratedBatch.gyro_seed`) to the
pipeline, which passes it to the estimator's ``set_gyro_bias``. That batch is corrected with the
whole b_g (so no sample runs uncorrected before the estimator holds the seed); from the next batch
on only d(T) = b_g(T) - b_g(T_0), the change the temperature model predicts since the seed, so the
EKF's bias state stays the bias at T_0 however the die warms while the machine moves. The at-rest
estimator (`GyroBias`) keeps learning whenever the device is still; `GyroSeeding.record` is what the
stage writes to the store.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gatewayd.calibration.gyro import GyroBias
from gatewayd.calibration.params import vec3
from gatewayd.calibration.settings import GyroCalibrationSettings
from gatewayd.calibration.store import GyroCalibration
from gatewayd.calibration.windows import Windower
from gatewayd.estimators.an5551 import noise_rms_g
from gatewayd.sensors.base import SampleBatch, SensorInfo
from gatewayd.sensors.datasheet import gyro_noise_density_dps

# Least uncertainty handed to the EKF with a seed: a stored bias is from another day (turn-on
# repeatability, ageing) and a learnt model is a line through bins, so never trust it below this.
GYRO_SEED_SIGMA_MIN_DPS = 0.005


class GyroSeed(NamedTuple):
    """The estimator's starting gyro bias: ``estimator.set_gyro_bias(*seed)``."""

    bias_dps: tuple[float, float, float]  # machine frame
    sigma_dps: float  # 1-sigma uncertainty


@dataclass(frozen=True, slots=True)
class CalibratedBatch(SampleBatch):
    """What `CalibrationStage.update` returns: the corrected samples and, once, the gyro seed.

    ``gyro_seed`` is set on the one batch after a start or a re-arm that made the seed, None on every
    other: whoever runs the estimator passes it on (``estimator.set_gyro_bias(*batch.gyro_seed)``)
    after that batch.
    """

    gyro_seed: GyroSeed | None = None

    @classmethod
    def of(cls, batch: SampleBatch, seed: GyroSeed | None) -> CalibratedBatch:
        """``batch``'s fields with ``seed``."""
        fields = {f.name: getattr(batch, f.name) for f in dataclasses.fields(SampleBatch)}
        return cls(**fields, gyro_seed=seed)


class GyroSeeding:
    """The stage's gyro side: at-rest learning, the seed, the part of the bias the stage subtracts."""

    def __init__(self, settings: GyroCalibrationSettings, info: SensorInfo) -> None:
        self.settings = settings
        self.info = info
        self.bias: GyroBias
        self.windower: Windower
        self.reset_learning()
        self.last_save_t: float | None = None  # sensor time of the last store write
        self.dirty = False  # still windows since the last store write
        self._armed = True  # the next batch with gyro data makes a seed
        self._seed_bias: np.ndarray | None = None  # sensor frame, what the seed carries
        self._seed_temp = math.nan

    def reset_learning(self) -> None:
        """Forget what was learnt at rest (a calibration reset); the seed already handed stays."""
        bw = self.info.bandwidth_hz
        # the at-rest uncertainty: gyro noise density (parameter file) at the bandwidth, AN5551 eq. 13
        noise = noise_rms_g(gyro_noise_density_dps(self.info.chip), bw)  # same law, in dps
        self.bias = GyroBias(self.settings, noise_dps=noise)
        self.windower = Windower(round(self.settings.window_s * self.info.odr_hz))

    def rearm(self) -> None:
        """The estimator was reset: make a new seed at the next batch."""
        self._armed = True
        self._seed_bias = None

    def feed(self, batch: SampleBatch, mount: np.ndarray) -> tuple[np.ndarray | None, GyroSeed | None]:
        """Learn at rest; returns (what to subtract from this batch's gyro, sensor frame, or None;
        the seed this batch made, or None)."""
        if batch.gyro_dps is None:
            return None, None
        g = self.bias
        temp = batch.temperature_c
        for w in self.windower.feed(
            batch.t, np.asarray(batch.accel_g, float), np.asarray(batch.gyro_dps, float), temp
        ):
            if g.update(w, w.n / self.info.odr_hz):
                self.dirty = True
        seed = None
        if self._armed:
            self._armed = False
            b = g.bias_at(temp)
            if b is not None:  # the stored bias / learnt model at this temperature
                self._seed_bias, self._seed_temp = b, temp
                seed = GyroSeed(vec3(mount @ b), max(float(g.sigma_dps), GYRO_SEED_SIGMA_MIN_DPS))
        if self._seed_bias is None:
            return None, seed
        if seed is not None:  # the estimator gets the seed after this batch: correct this one here
            return self._seed_bias, seed
        return g.model_delta(self._seed_temp, temp), None

    def save_due(self, t_now: float, save_interval_s: float) -> bool:
        """True (once per interval of sensor time) when there is something new to write to the store."""
        if self.last_save_t is None:
            self.last_save_t = t_now
        if self.dirty and t_now - self.last_save_t >= save_interval_s:
            self.last_save_t = t_now
            self.dirty = False
            return True
        return False

    def record(self) -> GyroCalibration | None:
        """The store's gyro part: the learnt model, else the at-rest bias; None before any still window."""
        g = self.bias
        if g.weight_s <= 0:
            return None
        model = g.model()
        if model is not None:
            b0, t0, k = model
        else:
            t0 = g.temperature_c if math.isfinite(g.temperature_c) else 25.0
            b0, k = g.bias, np.zeros(3)
        return GyroCalibration(
            bias_dps=vec3(b0),
            reference_temp_c=float(t0),
            tempco_dps_per_c=vec3(k),
            sigma_dps=float(max(g.sigma_dps, 1e-4)),
            table=g.table_rows(),
        )
