"""The result records estimators hand to outputs: `TiltBatch` (vectorised) and `TiltResult` (one sample).

Estimators work on whole FIFO batches with numpy, so they return a `TiltBatch` of arrays; outputs
take one `TiltResult` at a time (usually the latest). Angle definitions follow AN5551 and the
replay contract of the foundation issue:

- ``up``: unit up-vector in the sensor frame (the normalised reading of an ideal accelerometer at
  rest); on a 2-axis sensor ``up_z = +sqrt(1 - x^2 - y^2)`` (the note's [0, 90] degree phi range).
- ``pitch = asin(up_x)``, ``roll = atan2(up_y, up_z)``, ``inclination = acos(up_z)`` (eq. 8).
- ``theta = asin(up_x)``, ``psi = asin(up_y)``, ``phi = asin(sqrt(up_x^2 + up_y^2))`` (eq. 4-7).
- single-plane tilt about the sensor Z axis, all three of eq. 3: ``tilt_asin = asin(X)``,
  ``tilt_acos = acos(Y)``, ``tilt_atan = atan2(X, Y)`` (the plane of a 2-axis sensor mounted upright).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntFlag
from typing import Any

import numpy as np


class ResultFlag(IntFlag):
    """Why a result is not (fully) trustworthy. ``valid`` is False whenever an INVALIDATING flag is set."""

    NONE = 0
    SENSOR_FAULT = 0x0001  # driver error, NACK, reset, wrong identity: no fresh data
    SATURATED = 0x0002  # a raw axis hit full scale
    FIFO_OVERRUN = 0x0004  # samples were lost
    SETTLING = 0x0008  # filter or estimator still settling after start
    STALE = 0x0010  # no new sample within the configured timeout
    NOT_AT_REST = 0x0020  # |a| far from 1 g: static tilt is disturbed by external acceleration
    CALIBRATING = 0x0040
    CALIBRATION_INVALID = 0x0080
    TEMPERATURE_RANGE = 0x0100
    DYNAMIC = 0x0200  # informational: produced by the dynamic estimator
    TIMESTAMP_GAP = 0x0400
    STUCK = 0x0800
    EXTERNAL_ACCEL = 0x1000  # dynamic: external (linear) acceleration detected
    AT_REST = 0x2000  # dynamic mode: rest detected (gyro bias being learnt); informational
    # 2 axes: x^2 + y^2 over 1 g but within the rest tolerance: (x, y) rescaled to unit length (phi 90,
    # up_z 0); informational (beyond the tolerance it is NOT_AT_REST)
    OVER_1G = 0x4000


# The short label of every flag, defined once beside the flags: the protocol docs (Modbus input
# register 5, CANopen 2100h.6, zenoh) are generated from `ResultFlag` and this table.
FLAG_LABELS: dict[ResultFlag, str] = {
    ResultFlag.SENSOR_FAULT: "sensor fault",
    ResultFlag.SATURATED: "saturated",
    ResultFlag.FIFO_OVERRUN: "FIFO overrun",
    ResultFlag.SETTLING: "settling",
    ResultFlag.STALE: "stale",
    ResultFlag.NOT_AT_REST: "not at rest",
    ResultFlag.CALIBRATING: "calibrating",
    ResultFlag.CALIBRATION_INVALID: "calibration invalid",
    ResultFlag.TEMPERATURE_RANGE: "temperature range",
    ResultFlag.DYNAMIC: "dynamic",
    ResultFlag.TIMESTAMP_GAP: "timestamp gap",
    ResultFlag.STUCK: "stuck",
    ResultFlag.EXTERNAL_ACCEL: "external acceleration",
    ResultFlag.AT_REST: "at rest",
    ResultFlag.OVER_1G: "2-axis reading over 1 g (rescaled)",
}


# A sentence per flag for people (the web page, docs/flags.md): same table, longer words.
FLAG_DESCRIPTIONS: dict[ResultFlag, str] = {
    ResultFlag.SENSOR_FAULT: "sensor fault: no fresh data from the chip",
    ResultFlag.SATURATED: "an axis hit the accelerometer's full scale",
    ResultFlag.FIFO_OVERRUN: "samples were lost in the chip's FIFO",
    ResultFlag.SETTLING: "filters still settling after start",
    ResultFlag.STALE: "no new sample within the read timeout",
    ResultFlag.NOT_AT_REST: "moving or shaken: static tilt disturbed",
    ResultFlag.CALIBRATING: "calibration collecting",
    ResultFlag.CALIBRATION_INVALID: "stored calibration refused",
    ResultFlag.TEMPERATURE_RANGE: "die temperature out of range",
    ResultFlag.DYNAMIC: "dynamic (gyro + accelerometer) estimate",
    ResultFlag.TIMESTAMP_GAP: "gap in the chip's timestamps",
    ResultFlag.STUCK: "output stuck: same reading repeated",
    ResultFlag.EXTERNAL_ACCEL: "external acceleration detected",
    ResultFlag.AT_REST: "at rest (gyro bias learning)",
    ResultFlag.OVER_1G: "2-axis reading just over 1 g, rescaled to unit length",
}


def flag_items() -> tuple[ResultFlag, ...]:
    """Every single flag, lowest bit first (NONE left out)."""
    return tuple(f for f in ResultFlag if f)


def flag_names_text() -> str:
    """``"SENSOR_FAULT 0x1, SATURATED 0x2, ..."``: flag names with masks, for register docs."""
    return ", ".join(f"{f.name} 0x{int(f):X}" for f in flag_items())


def flag_labels_text() -> str:
    """``"0x0001 sensor fault, 0x0002 saturated, ..."``: masks with labels, for object docs."""
    return ", ".join(f"0x{int(f):04X} {FLAG_LABELS[f]}" for f in flag_items())


INVALIDATING = (
    ResultFlag.SENSOR_FAULT
    | ResultFlag.SATURATED
    | ResultFlag.SETTLING
    | ResultFlag.STALE
    | ResultFlag.CALIBRATION_INVALID
    | ResultFlag.TEMPERATURE_RANGE
    | ResultFlag.STUCK
)

ANGLE_FIELDS = (
    "pitch_deg", "roll_deg", "inclination_deg", "theta_deg", "psi_deg", "phi_deg",
    "tilt_asin_deg", "tilt_acos_deg", "tilt_atan_deg",
)


@dataclass(frozen=True, slots=True)
class TiltResult:
    """One estimate, as every output sees it."""

    t: float  # s, sensor time
    pitch_deg: float
    roll_deg: float
    inclination_deg: float
    theta_deg: float
    psi_deg: float
    phi_deg: float
    tilt_asin_deg: float
    tilt_acos_deg: float
    tilt_atan_deg: float
    up: tuple[float, float, float]
    temperature_c: float
    error_deg: float  # estimated 1-sigma angle error (noise and known error sources)
    valid: bool
    flags: ResultFlag
    sample_count: int  # samples consumed since start (monotonic, wraps only at 2**63)
    mode: str = "static"  # "static" | "dynamic"
    quaternion: tuple[float, float, float, float] | None = None  # w, x, y, z (dynamic mode)
    gyro_bias_dps: tuple[float, float, float] | None = None
    # CiA 410 slope axes after the slope stage (source angle, inversion, offset, differential offset)
    slope_long_deg: float = math.nan
    slope_lat_deg: float = math.nan
    # dynamic mode: the accelerometer reading split into gravity (= up, 1 g) and linear acceleration, g
    gravity_g: tuple[float, float, float] | None = None
    linear_accel_g: tuple[float, float, float] | None = None
    # alarm states and application-profile quantities (gatewayd.profiles.stage.ProfileReport), if any
    profile: Any = None

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, ResultFlag):
                v = int(v)
            elif isinstance(v, float) and not math.isfinite(v):
                v = None
            elif hasattr(v, "as_dict"):
                v = v.as_dict()
            elif isinstance(v, tuple):
                v = [None if isinstance(x, float) and not math.isfinite(x) else x for x in v]
            out[f.name] = v
        out["flag_names"] = [f.name for f in ResultFlag if f and f in self.flags]
        return out


@dataclass(frozen=True, slots=True)
class TiltBatch:
    """Per-sample arrays for one `SampleBatch` (length N); `at(i)` and `latest()` give `TiltResult`."""

    t: np.ndarray
    up: np.ndarray  # (N, 3)
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    inclination_deg: np.ndarray
    theta_deg: np.ndarray
    psi_deg: np.ndarray
    phi_deg: np.ndarray
    tilt_asin_deg: np.ndarray
    tilt_acos_deg: np.ndarray
    tilt_atan_deg: np.ndarray
    error_deg: np.ndarray
    flags: np.ndarray  # (N,) int, ResultFlag bits
    temperature_c: float
    first_count: int  # sample_count of row 0
    mode: str = "static"
    quaternion: np.ndarray | None = None  # (N, 4)
    gyro_bias_dps: np.ndarray | None = None  # (N, 3)
    slope_long_deg: np.ndarray | None = None  # (N,), set by the slope stage of the pipeline
    slope_lat_deg: np.ndarray | None = None
    gravity_g: np.ndarray | None = None  # (N, 3), dynamic mode
    linear_accel_g: np.ndarray | None = None  # (N, 3), dynamic mode
    profile: tuple[Any, ...] | None = None  # (N,) ProfileReport per row, set by the profile stage

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def valid(self) -> np.ndarray:
        return (self.flags & int(INVALIDATING)) == 0

    def at(self, i: int) -> TiltResult:
        n = len(self)
        if i < 0:
            i += n
        flags = ResultFlag(int(self.flags[i]))
        return TiltResult(
            t=float(self.t[i]),
            pitch_deg=float(self.pitch_deg[i]),
            roll_deg=float(self.roll_deg[i]),
            inclination_deg=float(self.inclination_deg[i]),
            theta_deg=float(self.theta_deg[i]),
            psi_deg=float(self.psi_deg[i]),
            phi_deg=float(self.phi_deg[i]),
            tilt_asin_deg=float(self.tilt_asin_deg[i]),
            tilt_acos_deg=float(self.tilt_acos_deg[i]),
            tilt_atan_deg=float(self.tilt_atan_deg[i]),
            up=(float(self.up[i, 0]), float(self.up[i, 1]), float(self.up[i, 2])),
            temperature_c=float(self.temperature_c),
            error_deg=float(self.error_deg[i]),
            valid=not (flags & INVALIDATING),
            flags=flags,
            sample_count=self.first_count + i,
            mode=self.mode,
            quaternion=None if self.quaternion is None else tuple(float(v) for v in self.quaternion[i]),
            gyro_bias_dps=None if self.gyro_bias_dps is None
            else tuple(float(v) for v in self.gyro_bias_dps[i]),
            slope_long_deg=math.nan if self.slope_long_deg is None else float(self.slope_long_deg[i]),
            slope_lat_deg=math.nan if self.slope_lat_deg is None else float(self.slope_lat_deg[i]),
            gravity_g=None if self.gravity_g is None else tuple(float(v) for v in self.gravity_g[i]),
            linear_accel_g=None if self.linear_accel_g is None
            else tuple(float(v) for v in self.linear_accel_g[i]),
            profile=None if self.profile is None else self.profile[i],
        )

    def latest(self) -> TiltResult:
        return self.at(-1)
