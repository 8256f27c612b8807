"""The records the stage's procedures store (a runtime fit's, one with a reference applied), the
settings a record makes and the identity a sensor's record is keyed by.

Kept apart from the stage (which applies and saves them) so the stage stays the stream and the
commands; the fields and their meaning are `gatewayd.calibration.store`'s.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from gatewayd.calibration.params import CalibrationSettings, mat33, vec3
from gatewayd.calibration.runtime2d import FitResult
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, GyroCalibration, SensorIdentity
from gatewayd.sensors.base import SensorInfo


def runtime_record(fit: FitResult, sensor: SensorIdentity, accel_axes: int, gyro: GyroCalibration | None,
                   accuracy_deg: float) -> CalibrationRecord:
    """A runtime fit's record; its notes say what the fit cannot see and whether that exceeds the
    configured accuracy (``reference_needed``: a `calibration_reference` or zero-set is proposed)."""
    notes: dict[str, Any] = {"points": fit.points, "coverage": fit.coverage_deg}
    if math.isfinite(fit.unobservable_deg):
        notes.update(unobservable_deg=round(fit.unobservable_deg, 4), unobservable=fit.reason,
                     accuracy_deg=accuracy_deg, reference_needed=fit.unobservable_deg > accuracy_deg)
    return CalibrationRecord(
        sensor=sensor,
        method="runtime2d" if accel_axes == 2 else "ellipsoid",
        quality=fit.quality,
        residual_mg=fit.residual_mg,
        accel=AccelCalibration(
            bias_g=vec3(fit.bias_g),
            matrix=mat33(fit.matrix),
            reference_temp_c=fit.temperature_c if math.isfinite(fit.temperature_c) else 25.0,
            bias_tempco_g_per_c=vec3(fit.bias_tempco_g_per_c),
            sensitivity_tempco_per_c=vec3(fit.sensitivity_tempco_per_c),
        ),
        gyro=gyro,
        notes=notes,
    )


def with_reference(base: CalibrationRecord, rotation_deg: float, note: dict[str, Any]) -> CalibrationRecord:
    """``base`` with the frame rotation a reference found (and the reference in its notes)."""
    return dataclasses.replace(base, accel=dataclasses.replace(base.accel, frame_rotation_deg=rotation_deg),
                               notes={**base.notes, "reference": note}, created="")


def settings_from_record(rec: CalibrationRecord) -> CalibrationSettings:
    a = rec.accel
    return CalibrationSettings(
        accel_bias_g=a.bias_g,
        accel_matrix=a.matrix,
        # the stored gyro bias is the at-rest estimator's prior and the dynamic estimator's seed,
        # not a fixed subtraction (the EKF owns the bias state: see the module docstring)
        accel_reference_temp_c=a.reference_temp_c,
        accel_bias_tempco_g_per_c=a.bias_tempco_g_per_c,
        accel_sensitivity_tempco_per_c=a.sensitivity_tempco_per_c,
        accel_frame_rotation_deg=a.frame_rotation_deg,
    )


def identity_of(info: SensorInfo) -> SensorIdentity:

    return SensorIdentity(info.chip, info.bus, int(info.address))
