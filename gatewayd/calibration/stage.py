"""`CalibrationStage`: the calibration step between the driver and the estimator, Fusion-shaped.

It applies one correction per sample, x_cal = M (x_raw - bias) on the accelerometer (the MotionAC2 /
MotionDI form: bias in g, M the sensitivity and cross-axis matrix, identity by default) and
g_cal = g_raw - gyro_bias on the gyro. How the parameters are found (tumble, runtime, temperature) is
the calibration issue's; this stage only holds them, applies them and flags their state.

On a 2-axis sensor only the upper-left 2x2 of M and the x, y biases apply, and z stays NaN: a NaN z
times M[0, 2] = 0 would otherwise turn every corrected x into NaN.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from gatewayd.config.fields import setting
from gatewayd.estimators.result import ResultFlag
from gatewayd.sensors.base import SampleBatch, SensorInfo

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

# A sensitivity/cross-axis matrix far from identity is a wrong calibration, not a real sensor: the
# chips' sensitivity error is a few percent and cross-axis a few percent (AN5551 section 4.3-4.4).
MATRIX_DIAGONAL_RANGE = (0.5, 2.0)
MATRIX_OFF_DIAGONAL_MAX = 0.5
ACCEL_BIAS_MAX_G = 0.5
GYRO_BIAS_MAX_DPS = 100.0


@dataclass(frozen=True, slots=True)
class CalibrationSettings:
    """The correction parameters (identity by default)."""

    accel_bias_g: tuple[float, float, float] = setting((0.0, 0.0, 0.0), doc="Accelerometer bias "
                                                       "subtracted before M.", unit="g")
    accel_matrix: tuple[tuple[float, float, float], ...] = setting(
        _IDENTITY, doc="Accelerometer sensitivity / cross-axis matrix M (3x3, rows), x_cal = M (x - b).")
    gyro_bias_dps: tuple[float, float, float] = setting((0.0, 0.0, 0.0), doc="Gyro zero-rate bias "
                                                        "subtracted.", unit="dps")


def validate(settings: CalibrationSettings, source: str = "calibration") -> None:
    """Raise ValueError naming the key and value of a correction no real sensor needs."""
    b = np.asarray(settings.accel_bias_g, dtype=float)
    m = np.asarray(settings.accel_matrix, dtype=float)
    gb = np.asarray(settings.gyro_bias_dps, dtype=float)
    if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(np.abs(b) > ACCEL_BIAS_MAX_G):
        raise ValueError(f"{source}: accel_bias_g = {settings.accel_bias_g!r}: need 3 finite values "
                         f"within +-{ACCEL_BIAS_MAX_G} g")
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{source}: accel_matrix = {settings.accel_matrix!r}: need a finite 3x3 matrix")
    lo, hi = MATRIX_DIAGONAL_RANGE
    d = np.diag(m)
    off = m - np.diag(d)
    if np.any(d < lo) or np.any(d > hi) or np.any(np.abs(off) > MATRIX_OFF_DIAGONAL_MAX):
        raise ValueError(f"{source}: accel_matrix = {settings.accel_matrix!r}: diagonal must lie in "
                         f"[{lo}, {hi}] and off-diagonal within +-{MATRIX_OFF_DIAGONAL_MAX}")
    if gb.shape != (3,) or not np.all(np.isfinite(gb)) or np.any(np.abs(gb) > GYRO_BIAS_MAX_DPS):
        raise ValueError(f"{source}: gyro_bias_dps = {settings.gyro_bias_dps!r}: need 3 finite values "
                         f"within +-{GYRO_BIAS_MAX_DPS} dps")


class CalibrationStage:
    """Applies the correction to every batch; `flags` are ORed into the estimator's results."""

    def __init__(self, settings: CalibrationSettings | None = None, info: SensorInfo | None = None) -> None:
        self.info = info
        self.calibrating = False  # hook: a calibration procedure is collecting samples
        self.invalid_reason = ""  # hook: the stored calibration failed its checks
        self.set_settings(settings or CalibrationSettings())

    def set_settings(self, settings: CalibrationSettings, source: str = "calibration") -> None:
        """Validate and install new parameters (raises ValueError naming the bad key)."""
        validate(settings, source)
        self.settings = settings
        self._bias = np.asarray(settings.accel_bias_g, dtype=float)
        self._mt = np.asarray(settings.accel_matrix, dtype=float).T  # rows @ M.T = (M @ x) per row
        self._gbias = np.asarray(settings.gyro_bias_dps, dtype=float)
        self._identity = (not self._bias.any() and np.array_equal(self._mt, np.eye(3))
                          and not self._gbias.any())
        self.invalid_reason = ""

    def mark_invalid(self, reason: str) -> None:
        """Hook for the calibration store: results carry CALIBRATION_INVALID until new settings arrive."""
        self.invalid_reason = reason or "calibration invalid"

    @property
    def flags(self) -> ResultFlag:
        f = ResultFlag.NONE
        if self.calibrating:
            f |= ResultFlag.CALIBRATING
        if self.invalid_reason:
            f |= ResultFlag.CALIBRATION_INVALID
        return f

    @property
    def internal_states(self) -> dict[str, object]:
        return {"identity": self._identity, "calibrating": self.calibrating,
                "invalid_reason": self.invalid_reason}

    def update(self, batch: SampleBatch) -> SampleBatch:
        """The corrected batch (the same object when the correction is the identity)."""
        if self._identity or len(batch) == 0:
            return batch
        a = np.asarray(batch.accel_g, dtype=float)
        if batch.accel_axes == 2:
            out = np.full_like(a, math.nan)
            out[:, :2] = (a[:, :2] - self._bias[:2]) @ self._mt[:2, :2]
        else:
            out = (a - self._bias) @ self._mt
        gyro = batch.gyro_dps
        if gyro is not None and self._gbias.any():
            gyro = np.asarray(gyro, dtype=float) - self._gbias
        return dataclasses.replace(batch, accel_g=out, gyro_dps=gyro)
