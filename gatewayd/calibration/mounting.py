"""Mounting: the rotation from the sensor frame to the machine frame (axis remap, then alignment).

Applied after the accelerometer correction, so a calibration belongs to the chip (it survives a
re-mount) and the mounting belongs to the machine. On a 2-axis sensor only remaps within x, y and
the yaw alignment (a rotation in the sensing plane) make sense: anything else would need the z axis
the chip does not have.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gatewayd.calibration.settings import MountingSettings
from gatewayd.config.fields import Rule
from gatewayd.sensors.datasheet import accel_axes

_AXIS = {"x": 0, "y": 1, "z": 2}


def remap_matrix(m: MountingSettings) -> np.ndarray:
    """Rows: machine x, y, z as signed sensor axes. ValueError unless it is a proper rotation."""
    r = np.zeros((3, 3))
    for row, name in enumerate((m.x, m.y, m.z)):
        r[row, _AXIS[name[-1]]] = -1.0 if name.startswith("-") else 1.0
    if not np.allclose(r @ r.T, np.eye(3)) or round(float(np.linalg.det(r))) != 1:
        raise ValueError(
            f"calibration.mounting: x = {m.x!r}, y = {m.y!r}, z = {m.z!r} is not a right-handed "
            "axis remap (each sensor axis once, determinant +1)"
        )
    return r


def alignment_matrix(m: MountingSettings) -> np.ndarray:
    """Small rotation, machine frame: R = Rz(yaw) Ry(pitch) Rx(roll), applied to vectors."""
    cr, sr = math.cos(math.radians(m.roll_deg)), math.sin(math.radians(m.roll_deg))
    cp, sp = math.cos(math.radians(m.pitch_deg)), math.sin(math.radians(m.pitch_deg))
    cy, sy = math.cos(math.radians(m.yaw_deg)), math.sin(math.radians(m.yaw_deg))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def mounting_matrix(m: MountingSettings, accel_axes: int = 3) -> np.ndarray:
    """x_machine = R x_sensor. For a 2-axis sensor R must keep z out of x and y."""
    r = alignment_matrix(m) @ remap_matrix(m)
    if accel_axes == 2 and (np.any(np.abs(r[:2, 2]) > 1e-12) or np.any(np.abs(r[2, :2]) > 1e-12)):
        raise ValueError(
            'calibration.mounting: a 2-axis sensor has no z axis: remap only x and y (z = "z") '
            "and align only with yaw_deg (roll_deg = pitch_deg = 0)"
        )
    return r


def is_identity(m: MountingSettings) -> bool:
    return (m.x, m.y, m.z) == ("x", "y", "z") and m.roll_deg == m.pitch_deg == m.yaw_deg == 0.0


def _mounting_rule(c: Any) -> str | None:
    try:
        mounting_matrix(c.calibration.mounting, accel_axes(c.sensor.chip))
    except ValueError as exc:
        return str(exc).partition(": ")[2]
    return None


def rules() -> list[Rule]:
    """Cross-key rule of [calibration.mounting] (collected by gatewayd.config.rules)."""
    reads = ("calibration.mounting.y", "calibration.mounting.z", "sensor.chip")
    return [Rule("calibration.mounting.x", reads,
                 "With y and z: a right-handed axis remap; on a 2-axis chip only x/y remaps and yaw "
                 "alignment.", _mounting_rule)]
