"""The calibration parameter record applied per sample, and its plausibility limits.

Shared by the calibration stage (which applies it) and the calibration store (which checks a file
before anything uses it): one definition of what a real sensor can need, below both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gatewayd.config.fields import setting

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

# A sensitivity/cross-axis matrix far from identity is a wrong calibration, not a real sensor: the
# chips' sensitivity error is a few percent and cross-axis a few percent (AN5551 section 4.3-4.4).
MATRIX_DIAGONAL_RANGE = (0.5, 2.0)
MATRIX_OFF_DIAGONAL_MAX = 0.5
ACCEL_BIAS_MAX_G = 0.5
GYRO_BIAS_MAX_DPS = 100.0
# a reference's rotation is the frame rotation a runtime fit cannot see (<= atan(cross-axis max), ~2 deg)
# plus a small yaw of the mounting; 10 deg is an operator who named the wrong angle
FRAME_ROTATION_MAX_DEG = 10.0


@dataclass(frozen=True, slots=True)
class CalibrationSettings:
    """The correction parameters (identity by default)."""

    accel_bias_g: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), doc="Accelerometer bias subtracted before M.", unit="g"
    )
    accel_matrix: tuple[tuple[float, float, float], ...] = setting(
        _IDENTITY, doc="Accelerometer sensitivity / cross-axis matrix M (3x3, rows), x_cal = M (x - b)."
    )
    gyro_bias_dps: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), doc="Gyro zero-rate bias subtracted.", unit="dps"
    )
    accel_reference_temp_c: float = setting(25.0, doc="Temperature the bias and M refer to.", unit="degC")
    accel_bias_tempco_g_per_c: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), doc="Bias slope (AN5551 eq. 11).", unit="g/degC"
    )
    accel_sensitivity_tempco_per_c: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), doc="Sensitivity slope per axis.", unit="1/degC"
    )
    accel_frame_rotation_deg: float = setting(
        0.0, doc="Rotation in the x-y plane applied after M(T) (a 2-axis reference: the frame rotation a "
        "runtime fit cannot see).", unit="deg"
    )


def validate(settings: CalibrationSettings, source: str = "calibration") -> None:
    """Raise ValueError naming the key and value of a correction no real sensor needs."""
    b = np.asarray(settings.accel_bias_g, dtype=float)
    m = np.asarray(settings.accel_matrix, dtype=float)
    gb = np.asarray(settings.gyro_bias_dps, dtype=float)
    if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(np.abs(b) > ACCEL_BIAS_MAX_G):
        raise ValueError(
            f"{source}: accel_bias_g = {settings.accel_bias_g!r}: need 3 finite values "
            f"within +-{ACCEL_BIAS_MAX_G} g"
        )
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"{source}: accel_matrix = {settings.accel_matrix!r}: need a finite 3x3 matrix")
    lo, hi = MATRIX_DIAGONAL_RANGE
    d = np.diag(m)
    off = m - np.diag(d)
    if np.any(d < lo) or np.any(d > hi) or np.any(np.abs(off) > MATRIX_OFF_DIAGONAL_MAX):
        raise ValueError(
            f"{source}: accel_matrix = {settings.accel_matrix!r}: diagonal must lie in "
            f"[{lo}, {hi}] and off-diagonal within +-{MATRIX_OFF_DIAGONAL_MAX}"
        )
    rot = float(settings.accel_frame_rotation_deg)
    if not math.isfinite(rot) or abs(rot) > FRAME_ROTATION_MAX_DEG:
        raise ValueError(
            f"{source}: accel_frame_rotation_deg = {rot!r}: need a finite value within "
            f"+-{FRAME_ROTATION_MAX_DEG:g} deg"
        )
    if gb.shape != (3,) or not np.all(np.isfinite(gb)) or np.any(np.abs(gb) > GYRO_BIAS_MAX_DPS):
        raise ValueError(
            f"{source}: gyro_bias_dps = {settings.gyro_bias_dps!r}: need 3 finite values "
            f"within +-{GYRO_BIAS_MAX_DPS} dps"
        )


def vec3(v: object) -> tuple[float, float, float]:
    """A 3-vector as the record's plain floats (for the store's TOML)."""
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def mat33(m: object) -> tuple[tuple[float, float, float], ...]:
    """A 3x3 matrix as the record's rows of plain floats."""
    return tuple(vec3(r) for r in np.asarray(m, dtype=float).reshape(3, 3))
