"""True motion for the emulator: scenarios that say where the sensor points and how it moves.

A scenario is a pure, vectorised function of time: ``truth(t)`` gives the specific force, angular
rate, up-vector and die temperature in the *sensor frame* at every instant of ``t``. Because it is
pure, the physics can evaluate it lazily in any chunking (and at sub-sample instants for its
anti-alias average) with identical results.

Conventions (they match `gatewayd.estimators.result`):

- The attitude is a rotation matrix ``C(t)`` mapping world vectors (world z up) into the sensor
  frame: ``v_sensor = C @ v_world``. The up-vector is ``C @ [0, 0, 1]``.
- ``pose_matrix(pitch, roll, yaw) = Rx(roll) @ Ry(pitch) @ Rz(yaw)`` gives
  ``up = [sin(pitch), cos(pitch)·sin(roll), cos(pitch)·cos(roll)]``, so ``pitch = asin(up_x)`` and
  ``roll = atan2(up_y, up_z)``.
- Specific force (what an ideal accelerometer reads) is ``C @ (z_world + a_world / g)`` in g: +1 g
  along up at rest.
- The sensor-frame rate follows from ``dC/dt = -[w x] C``; `PoseScenario` computes it by a central
  difference of ``C`` (rotation-vector log of ``C(t+h) C(t-h)^T``), so it is consistent with the
  orientation history by construction, whatever the scenario.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from gatewayd.emulator.source import MotionTruth

if TYPE_CHECKING:
    from gatewayd.sensors.settings import EmulatorSettings

G0 = 9.80665  # m/s^2 per g (standard gravity)
REFERENCE_TEMPERATURE_C = 25.0
_Z = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------------------------
# Rotation helpers (vectorised over a leading axis)


def times(t: np.ndarray | float | Sequence[float]) -> np.ndarray:
    """``t`` as a 1-D float array (a scalar becomes length 1); rejects 2-D input with a clear error."""
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"times must be a 1-D array, got shape {arr.shape}")
    return arr


def rot_x(a: np.ndarray) -> np.ndarray:
    """Frame rotation about x by ``a`` rad, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0] = 1.0
    out[:, 1, 1], out[:, 1, 2] = c, s
    out[:, 2, 1], out[:, 2, 2] = -s, c
    return out


def rot_y(a: np.ndarray) -> np.ndarray:
    """Frame rotation about y such that ``rot_y(p) @ z = [sin p, 0, cos p]``, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 2] = c, s
    out[:, 1, 1] = 1.0
    out[:, 2, 0], out[:, 2, 2] = -s, c
    return out


def rot_z(a: np.ndarray) -> np.ndarray:
    """Frame rotation about z by ``a`` rad, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 1] = c, s
    out[:, 1, 0], out[:, 1, 1] = -s, c
    out[:, 2, 2] = 1.0
    return out


def pose_matrix(pitch_deg: np.ndarray | float, roll_deg: np.ndarray | float,
                yaw_deg: np.ndarray | float = 0.0) -> np.ndarray:
    """World-to-sensor rotation(s) for pitch/roll/yaw in degrees, shape (N, 3, 3)."""
    p, r, y = np.broadcast_arrays(np.atleast_1d(np.radians(pitch_deg)), np.atleast_1d(np.radians(roll_deg)),
                                  np.atleast_1d(np.radians(yaw_deg)))
    return rot_x(r) @ rot_y(p) @ rot_z(y)


def up_from_angles(pitch_deg: np.ndarray | float, roll_deg: np.ndarray | float) -> np.ndarray:
    """Unit up-vector(s) for pitch/roll in degrees, (N, 3)."""
    p, r = np.radians(np.atleast_1d(pitch_deg)), np.radians(np.atleast_1d(roll_deg))
    return np.stack([np.sin(p), np.cos(p) * np.sin(r), np.cos(p) * np.cos(r)], axis=-1)


def angles_from_up(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pitch_deg, roll_deg) of (N, 3) up-vectors: pitch = asin(up_x), roll = atan2(up_y, up_z)."""
    u = up / np.linalg.norm(up, axis=-1, keepdims=True)
    return np.degrees(np.arcsin(np.clip(u[..., 0], -1.0, 1.0))), np.degrees(np.arctan2(u[..., 1], u[..., 2]))


def _quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w, x, y, z), w >= 0 (Shepperd)."""
    n = m.shape[0]
    q = np.empty((n, 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    i = k == 0
    if i.any():
        s = np.sqrt(1.0 + tr[i]) * 2.0
        q[i] = np.stack([0.25 * s, (m[i, 2, 1] - m[i, 1, 2]) / s, (m[i, 0, 2] - m[i, 2, 0]) / s,
                         (m[i, 1, 0] - m[i, 0, 1]) / s], axis=1)
    i = k == 1
    if i.any():
        s = np.sqrt(1.0 + m[i, 0, 0] - m[i, 1, 1] - m[i, 2, 2]) * 2.0
        q[i] = np.stack([(m[i, 2, 1] - m[i, 1, 2]) / s, 0.25 * s, (m[i, 0, 1] + m[i, 1, 0]) / s,
                         (m[i, 0, 2] + m[i, 2, 0]) / s], axis=1)
    i = k == 2
    if i.any():
        s = np.sqrt(1.0 + m[i, 1, 1] - m[i, 0, 0] - m[i, 2, 2]) * 2.0
        q[i] = np.stack([(m[i, 0, 2] - m[i, 2, 0]) / s, (m[i, 0, 1] + m[i, 1, 0]) / s, 0.25 * s,
                         (m[i, 1, 2] + m[i, 2, 1]) / s], axis=1)
    i = k == 3
    if i.any():
        s = np.sqrt(1.0 + m[i, 2, 2] - m[i, 0, 0] - m[i, 1, 1]) * 2.0
        q[i] = np.stack([(m[i, 1, 0] - m[i, 0, 1]) / s, (m[i, 0, 2] + m[i, 2, 0]) / s,
                         (m[i, 1, 2] + m[i, 2, 1]) / s, 0.25 * s], axis=1)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotvec_from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, rad) of (N, 3, 3) matrices (active rotation convention)."""
    q = _quat_from_matrix(m)
    v = q[:, 1:]
    sin_half = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(sin_half, q[:, 0])
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-300), 2.0)
    return v * scale[:, None]


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices (Rodrigues)."""
    v = np.atleast_2d(v)
    th = np.linalg.norm(v, axis=1)
    k = v / np.where(th > 1e-300, th, 1.0)[:, None]
    kx = np.zeros((v.shape[0], 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3)[None] + s * kx + c * (kx @ kx)


def _rate_from_pair(c_plus: np.ndarray, c_minus: np.ndarray, h: float) -> np.ndarray:
    """Sensor-frame rate (dps) from C(t+h) and C(t-h): ``dC/dt = -[w x] C`` -> ``w = -log(C+ C-^T) / 2h``.

    The rotation between the two is small, so the log is taken from the skew part with an exact
    angle (atan2 of sin and cos), valid up to 180 degrees.
    """
    d = c_plus @ np.swapaxes(c_minus, 1, 2)
    v = 0.5 * np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], axis=1)
    s = np.linalg.norm(v, axis=1)
    ang = np.arctan2(s, 0.5 * (d[:, 0, 0] + d[:, 1, 1] + d[:, 2, 2] - 1.0))
    scale = np.where(s > 1e-15, ang / np.maximum(s, 1e-300), 1.0)
    return np.degrees(-v * scale[:, None] / (2.0 * h))


# --------------------------------------------------------------------------------------------
# Temperature profiles


@runtime_checkable
class TemperatureProfile(Protocol):
    """Die temperature (degrees C) as a pure function of time."""

    def __call__(self, t: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, slots=True)
class ConstantTemperature:
    celsius: float = REFERENCE_TEMPERATURE_C

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.full(np.shape(t), float(self.celsius))


@dataclass(frozen=True, slots=True)
class TemperatureRamp:
    """Linear from ``start_c`` at ``t0_s`` to ``end_c`` at ``t0_s + duration_s``, held outside."""

    start_c: float
    end_c: float
    duration_s: float
    t0_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"TemperatureRamp.duration_s must be > 0, got {self.duration_s}")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        s = np.clip((np.asarray(t, float) - self.t0_s) / self.duration_s, 0.0, 1.0)
        return self.start_c + (self.end_c - self.start_c) * s


@dataclass(frozen=True, slots=True)
class TemperatureSweep:
    """Triangle sweep over the operating range (default -40..105 degrees C, both chips' range).

    Starts at ``start_c`` heading up, turns at ``high_c``, down to ``low_c``, and repeats every
    ``period_s``: what a climate chamber run for a temperature calibration looks like.
    """

    period_s: float = 3600.0
    low_c: float = -40.0
    high_c: float = 105.0
    start_c: float = REFERENCE_TEMPERATURE_C

    def __post_init__(self) -> None:
        if not (self.period_s > 0 and self.low_c < self.high_c and self.low_c <= self.start_c <= self.high_c):
            raise ValueError(f"TemperatureSweep needs period_s > 0 and low_c <= start_c <= high_c < ..., "
                             f"got {self}")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        span = self.high_c - self.low_c
        # phase 0..1: 0 = low, 0.5 = high; start where the upward leg passes start_c
        phase0 = 0.5 * (self.start_c - self.low_c) / span
        ph = np.mod(phase0 + np.asarray(t, float) / self.period_s, 1.0)
        tri = np.where(ph < 0.5, 2.0 * ph, 2.0 - 2.0 * ph)
        return self.low_c + span * tri


@dataclass(frozen=True, slots=True)
class PiecewiseTemperature:
    """Linear interpolation through (time, temperature) points, held before/after: steps, dwells, ramps."""

    times_s: tuple[float, ...]
    temps_c: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.times_s) != len(self.temps_c) or len(self.times_s) < 1:
            raise ValueError("PiecewiseTemperature needs equally many times and temperatures (>= 1)")
        if np.any(np.diff(self.times_s) < 0):
            raise ValueError(f"PiecewiseTemperature times must not decrease: {self.times_s}")

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(t, float), self.times_s, self.temps_c)


@dataclass(frozen=True, slots=True)
class DiurnalTemperature:
    """Day/night cycle (cosine) peaking at ``peak_h``; ``time_scale`` compresses the day (as the tracker)."""

    min_c: float = 10.0
    max_c: float = 45.0
    peak_h: float = 14.0
    start_h: float = 6.0
    time_scale: float = 1.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        hours = self.start_h + np.asarray(t, float) * self.time_scale / 3600.0
        mid, amp = 0.5 * (self.max_c + self.min_c), 0.5 * (self.max_c - self.min_c)
        return mid + amp * np.cos(2.0 * np.pi * (hours - self.peak_h) / 24.0)


def as_profile(temperature: float | TemperatureProfile) -> TemperatureProfile:
    """A number becomes a `ConstantTemperature`; a profile is returned as is."""
    if isinstance(temperature, int | float):
        return ConstantTemperature(float(temperature))
    return temperature


# --------------------------------------------------------------------------------------------
# Scenarios


class Scenario(Protocol):
    """True motion in the sensor frame, a pure vectorised function of time (seconds)."""

    def truth(self, t: np.ndarray) -> MotionTruth: ...


class PoseScenario(ABC):
    """A scenario defined by its attitude ``C(t)`` (plus optional linear acceleration and temperature).

    Subclasses give ``rotation``; the rate is the central difference of ``C`` over ``±RATE_STEP_S``
    (error O(h^2 · angular jerk), below 1e-6 dps for every scenario here), unless overridden
    analytically.
    """

    RATE_STEP_S = 1e-4

    @abstractmethod
    def rotation(self, t: np.ndarray) -> np.ndarray:
        """World-to-sensor rotation matrices, (N, 3, 3)."""

    def linear_accel_world_g(self, t: np.ndarray) -> np.ndarray | None:
        """Non-gravitational acceleration of the sensor in the world frame, g, (N, 3); None = at rest."""
        return None

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        return np.full(t.shape, REFERENCE_TEMPERATURE_C)

    def rotation_and_accel(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``rotation(t)`` and ``linear_accel_world_g(t)`` in one go (override to share work)."""
        return self.rotation(t), self.linear_accel_world_g(t)

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        """Sensor-frame angular rate, dps, (N, 3)."""
        n = t.shape[0]
        c = self.rotation(np.concatenate([t + self.RATE_STEP_S, t - self.RATE_STEP_S]))
        return _rate_from_pair(c[:n], c[n:], self.RATE_STEP_S)

    def specific_force_g(self, t: np.ndarray) -> np.ndarray:
        """Specific force alone (no rate: cheaper), sensor frame, g, (N, 3)."""
        c, a = self.rotation_and_accel(t)
        up = c[:, :, 2]
        return up.copy() if a is None else up + np.einsum("nij,nj->ni", c, a)

    def mean_rate_dps(self, t: np.ndarray, width_s: float) -> np.ndarray:
        """Mean sensor-frame rate over ``[t - width/2, t + width/2]`` (the rotation across the window).

        Scenarios with an analytic rate return it at t (their rates are smooth or constant).
        """
        if type(self).angular_rate_dps is not PoseScenario.angular_rate_dps:
            return self.angular_rate_dps(t)
        n = t.shape[0]
        c = self.rotation(np.concatenate([t + 0.5 * width_s, t - 0.5 * width_s]))
        return _rate_from_pair(c[:n], c[n:], 0.5 * width_s)

    def truth(self, t: np.ndarray) -> MotionTruth:
        t = times(t)
        n = t.shape[0]
        h = self.RATE_STEP_S
        if type(self).angular_rate_dps is PoseScenario.angular_rate_dps:
            # one evaluation for the instants and both difference points (speed: few numpy calls)
            c_all, a_all = self.rotation_and_accel(np.concatenate([t, t + h, t - h]))
            c, a = c_all[:n], (None if a_all is None else a_all[:n])
            rate = _rate_from_pair(c_all[n:2 * n], c_all[2 * n:], h)
        else:
            c, a = self.rotation_and_accel(t)
            rate = self.angular_rate_dps(t)
        up = c[:, :, 2].copy()
        f = up if a is None else up + np.einsum("nij,nj->ni", c, a)
        return MotionTruth(specific_force_g=f, rate_dps=rate, up=up,
                           temperature_c=np.asarray(self.temperature_c(t), float) * np.ones(n))

    def with_temperature(self, temperature: float | TemperatureProfile) -> WithTemperature:
        return WithTemperature(self, as_profile(temperature))


@dataclass(frozen=True, slots=True)
class WithTemperature:
    """Any scenario with its die temperature replaced by a profile (composition, not inheritance)."""

    scenario: Scenario
    temperature: TemperatureProfile

    def truth(self, t: np.ndarray) -> MotionTruth:
        t = times(t)
        tr = self.scenario.truth(t)
        return dataclasses.replace(tr, temperature_c=np.asarray(self.temperature(t), float)
                                   * np.ones(t.shape))


def with_temperature(scenario: Scenario, temperature: float | TemperatureProfile) -> WithTemperature:
    """Compose a scenario with a temperature profile (a number = constant)."""
    return WithTemperature(scenario, as_profile(temperature))


@dataclass(frozen=True)
class FixedPose(PoseScenario):
    """The sensor at rest at one pose."""

    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(pose_matrix(self.pitch_deg, self.roll_deg), (t.shape[0], 3, 3))

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((t.shape[0], 3))


@dataclass(frozen=True)
class SlowSweep(PoseScenario):
    """Smooth sinusoidal sweep on both axes, a quarter period apart: the default "slowly varying pose".

    ``pitch = cp + A sin(2πt/T)``, ``roll = cr + A cos(2πt/T)``: both stay within ``±A`` of the centre
    and the pose never stands still on both axes at once.
    """

    center: tuple[float, float] = (0.0, 0.0)  # (pitch_deg, roll_deg)
    amplitude_deg: float = 10.0
    period_s: float = 120.0

    def __post_init__(self) -> None:
        if not self.period_s > 0:
            raise ValueError(f"SlowSweep.period_s must be > 0, got {self.period_s}")
        if abs(self.center[0]) + abs(self.amplitude_deg) > 90.0:
            raise ValueError(f"SlowSweep: |centre pitch| + amplitude must be <= 90 deg (pitch = asin(up_x) "
                             f"cannot go further), got {self.center[0]} + {self.amplitude_deg}")

    def angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = 2.0 * np.pi * times(t) / self.period_s
        a = self.amplitude_deg
        return self.center[0] + a * np.sin(w), self.center[1] + a * np.cos(w)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return pose_matrix(*self.angles(t))


def _softplus(y: np.ndarray, width: float) -> np.ndarray:
    return width * np.logaddexp(0.0, y / width)


def _smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


@dataclass(frozen=True)
class SolarTrackerDay(PoseScenario):
    """A single-axis solar tracker through its day: rotation about the torque tube only.

    The tube is the sensor x axis (``axis="x"``: the tracker angle is the roll) or y (pitch). The
    tracker follows the sun's hour angle H (15 deg/h, negative = east, flat at solar noon), softly
    limited to ``±limit_deg`` (a C-infinity clip ``width_deg`` wide), and backtracks: from flat at
    sunrise it reaches the tracking angle ``backtrack_deg`` of hour angle later (a smooth ramp
    standing in for the geometric backtracking law, whose slope is unbounded near the limit), and
    mirrors that at sunset; flat (stowed) at night. Every angle and rate is smooth, so the
    kinematics hold at every instant. ``time_scale`` compresses the day (1440: a day per minute);
    wind bumps (torsional oscillation of the tube at ~1.1 Hz and 2.3 Hz, in unscaled seconds, up to
    ``wind_deg``) are optional. ``slope_deg`` is the tube's north-south slope (the other angle).
    """

    limit_deg: float = 55.0
    backtrack_deg: float = 25.0
    width_deg: float = 1.0
    time_scale: float = 1.0
    start_h: float = 5.0
    sunrise_h: float = 6.0
    sunset_h: float = 18.0
    slope_deg: float = 0.0
    axis: str = "x"
    wind_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.axis not in ("x", "y"):
            raise ValueError(f"SolarTrackerDay.axis must be 'x' or 'y', got {self.axis!r}")
        if not (0.0 < self.limit_deg <= 90.0 and self.time_scale > 0 and 0.0 < self.backtrack_deg <= 90.0
                and self.width_deg > 0 and self.sunrise_h < self.sunset_h):
            raise ValueError(f"SolarTrackerDay needs 0 < limit_deg <= 90, 0 < backtrack_deg <= 90, "
                             f"width_deg > 0, time_scale > 0, sunrise_h < sunset_h: {self}")

    def hours(self, t: np.ndarray) -> np.ndarray:
        """Local solar time of day, hours."""
        return np.mod(self.start_h + times(t) * self.time_scale / 3600.0, 24.0)

    def hour_angle_deg(self, t: np.ndarray) -> np.ndarray:
        """Sun hour angle scaled so that sunrise is -90 and sunset +90 deg."""
        h = self.hours(t)
        noon = 0.5 * (self.sunrise_h + self.sunset_h)
        return (h - noon) / (0.5 * (self.sunset_h - self.sunrise_h)) * 90.0

    def tracker_deg(self, t: np.ndarray) -> np.ndarray:
        """Tracker angle without wind, degrees."""
        x = self.hour_angle_deg(t)
        lim, w = self.limit_deg, self.width_deg
        track = x - _softplus(x - lim, w) + _softplus(-x - lim, w)
        ramp = _smootherstep((90.0 - np.abs(x)) / self.backtrack_deg)  # 0 at night and at the horizon
        return track * ramp

    def wind(self, t: np.ndarray) -> np.ndarray:
        t = times(t)
        gust = 0.5 * (1.0 + np.sin(2.0 * np.pi * t / 23.0))
        osc = np.sin(2.0 * np.pi * 1.1 * t) + 0.5 * np.sin(2.0 * np.pi * 2.3 * t + 1.3)
        return self.wind_deg * gust * osc / 1.5

    def rotation(self, t: np.ndarray) -> np.ndarray:
        th = np.radians(self.tracker_deg(t) + (self.wind(t) if self.wind_deg else 0.0))
        s = np.radians(self.slope_deg)
        if self.axis == "x":
            return rot_x(th) @ rot_y(np.full(th.shape, s))
        return rot_y(th) @ rot_x(np.full(th.shape, s))


def _pulse(t: np.ndarray, t0: float, dur: float) -> np.ndarray:
    """Raised-cosine pulse, 0..1..0 over [t0, t0 + dur] (smooth start and end)."""
    x = np.clip((t - t0) / dur, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * x))


def _pulse_integral(t: np.ndarray, t0: float, dur: float) -> np.ndarray:
    """Integral of `_pulse` from -inf to t (dur/2 after the pulse)."""
    x = np.clip((t - t0) / dur, 0.0, 1.0)
    return 0.5 * dur * (x - np.sin(2.0 * np.pi * x) / (2.0 * np.pi))


def _ringing(t: np.ndarray, t0: float, freq_hz: float, damping: float, period: float) -> np.ndarray:
    """Damped sine starting at t0 (a bump's response of a sprung mass), 0 before t0.

    ``t`` is time within a cycle of ``period``; the previous cycle's tail is added so the motion is
    continuous across the cycle boundary (no rate spike at the wrap).
    """
    w = 2.0 * np.pi * freq_hz
    out = np.zeros(np.shape(t))
    for tau in (t - t0, t + period - t0):
        tp = np.maximum(tau, 0.0)
        out += np.where(tau > 0.0, np.exp(-damping * w * tp) * np.sin(w * tp), 0.0)
    return out


@dataclass(frozen=True)
class Vehicle(PoseScenario):
    """A vehicle-mounted sensor (x forward, y left, z up) through a repeating drive cycle.

    Per ``cycle_s`` (60 s): cruise, a braking pulse (peak ``brake_g``), re-acceleration, a left and a
    right corner (peak lateral ``corner_g`` = speed · yaw rate, the centripetal acceleration), two
    road bumps (heave ringing at 1.5 Hz, peak ``bump_g``) and a pothole shock (20 ms half-sine,
    ``shock_g``). The body pitches with longitudinal acceleration (nose down when braking) and rolls
    out of the corner, so linear acceleration and rotation come from one trajectory: speed ``v``,
    yaw ``ψ = ∫r``, and ``a = [dv/dt, v·r, z''] `` in the heading frame.
    """

    speed_mps: float = 15.0
    brake_g: float = 0.5
    corner_g: float = 0.3
    bump_g: float = 0.3
    shock_g: float = 2.0
    pitch_per_g_deg: float = 3.0
    roll_per_g_deg: float = 5.0
    grade_deg: float = 0.0
    cycle_s: float = 60.0

    BRAKE = (10.0, 3.0)  # (start s in cycle, duration s)
    ACCEL = (15.0, 10.0)
    LEFT = (28.0, 8.0)
    RIGHT = (40.0, 8.0)
    BUMPS = (51.0, 53.5)
    SHOCK = (57.0, 0.02)

    def __post_init__(self) -> None:
        if self.cycle_s < 60.0:
            raise ValueError(f"Vehicle.cycle_s must be >= 60 s (the events take that long), "
                             f"got {self.cycle_s}")
        if not self.speed_mps > 0:
            raise ValueError(f"Vehicle.speed_mps must be > 0, got {self.speed_mps}")
        if self.brake_g * G0 * self.BRAKE[1] / 2.0 >= self.speed_mps:
            raise ValueError(f"Vehicle: braking {self.brake_g} g for {self.BRAKE[1]} s would stop or reverse "
                             f"the vehicle at {self.speed_mps} m/s")

    def _tc(self, t: np.ndarray) -> np.ndarray:
        return np.mod(times(t), self.cycle_s)

    def longitudinal_g(self, t: np.ndarray) -> np.ndarray:
        tc = self._tc(t)
        acc_g = self.brake_g * self.BRAKE[1] / self.ACCEL[1]  # gains back exactly what braking lost
        return -self.brake_g * _pulse(tc, *self.BRAKE) + acc_g * _pulse(tc, *self.ACCEL)

    def speed(self, t: np.ndarray) -> np.ndarray:
        """Speed, m/s (periodic: the re-acceleration restores the braking loss)."""
        tc = self._tc(t)
        acc_g = self.brake_g * self.BRAKE[1] / self.ACCEL[1]
        return self.speed_mps + G0 * (-self.brake_g * _pulse_integral(tc, *self.BRAKE)
                                      + acc_g * _pulse_integral(tc, *self.ACCEL))

    def yaw_rate(self, t: np.ndarray) -> np.ndarray:
        """Heading rate, rad/s (both corners happen at cruise speed)."""
        r = self.corner_g * G0 / self.speed_mps
        tc = self._tc(t)
        return r * (_pulse(tc, *self.LEFT) - _pulse(tc, *self.RIGHT))

    def heading(self, t: np.ndarray) -> np.ndarray:
        r = self.corner_g * G0 / self.speed_mps
        tc = self._tc(t)
        return r * (_pulse_integral(tc, *self.LEFT) - _pulse_integral(tc, *self.RIGHT))

    def vertical_g(self, t: np.ndarray) -> np.ndarray:
        tc = self._tc(t)
        z = sum(self.bump_g * _ringing(tc, b, 1.5, 0.3, self.cycle_s) for b in self.BUMPS)
        x = np.clip((tc - self.SHOCK[0]) / self.SHOCK[1], 0.0, 1.0)
        return z + self.shock_g * np.sin(np.pi * x)

    def heading_accel_g(self, t: np.ndarray) -> np.ndarray:
        """Linear acceleration in the heading frame (x along travel, y left, z up), g."""
        return np.stack([self.longitudinal_g(t), self.speed(t) * self.yaw_rate(t) / G0, self.vertical_g(t)],
                        axis=-1)

    def body_angles(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body (pitch_deg, roll_deg) relative to the road: suspension response plus bump rocking."""
        tc = self._tc(t)
        a = self.heading_accel_g(t)
        rock_p = sum(1.0 * _ringing(tc, b + 0.05, 1.2, 0.25, self.cycle_s) for b in self.BUMPS)
        rock_r = 0.5 * _ringing(tc, self.SHOCK[0], 1.8, 0.3, self.cycle_s)
        pitch = self.grade_deg + self.pitch_per_g_deg * a[:, 0] + rock_p
        roll = self.roll_per_g_deg * a[:, 1] + rock_r
        return pitch, roll

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return self.rotation_and_accel(t)[0]

    def linear_accel_world_g(self, t: np.ndarray) -> np.ndarray:
        return self.rotation_and_accel(t)[1]

    def rotation_and_accel(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = times(t)
        a = self.heading_accel_g(t)
        tc = self._tc(t)
        rock_p = sum(1.0 * _ringing(tc, b + 0.05, 1.2, 0.25, self.cycle_s) for b in self.BUMPS)
        rock_r = 0.5 * _ringing(tc, self.SHOCK[0], 1.8, 0.3, self.cycle_s)
        pitch = np.radians(self.grade_deg + self.pitch_per_g_deg * a[:, 0] + rock_p)
        roll = np.radians(self.roll_per_g_deg * a[:, 1] + rock_r)
        rz = rot_z(self.heading(t))
        c = rot_x(roll) @ rot_y(pitch) @ rz
        return c, np.einsum("nji,nj->ni", rz, a)  # heading -> world: rz^T


@dataclass(frozen=True)
class Vibration(PoseScenario):
    """Sinusoidal linear vibration (peak ``amplitude_g`` at ``freq_hz``) on a fixed pose.

    ``direction`` is a sensor-frame unit vector; None = world vertical (a machine shaking up and
    down, seen by the tilted axes in proportion to their tilt). AN5551's VRE condition is 50 Hz,
    2.5 g RMS, i.e. amplitude_g = 3.54.
    """

    freq_hz: float = 50.0
    amplitude_g: float = 0.25
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    direction: tuple[float, float, float] | None = None

    @property
    def rms_g(self) -> float:
        return self.amplitude_g / math.sqrt(2.0)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(pose_matrix(self.pitch_deg, self.roll_deg), (t.shape[0], 3, 3))

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((t.shape[0], 3))

    def linear_accel_world_g(self, t: np.ndarray) -> np.ndarray:
        if self.direction is None:
            d = _Z
        else:
            ds = np.asarray(self.direction, float)
            d = pose_matrix(self.pitch_deg, self.roll_deg)[0].T @ (ds / np.linalg.norm(ds))
        return self.amplitude_g * np.sin(2.0 * np.pi * self.freq_hz * t)[:, None] * d[None, :]


@dataclass(frozen=True)
class Shocks(PoseScenario):
    """A fixed pose hit by repeated shocks (taps, impacts): one sine period every ``period_s``.

    Each shock is a push and a stop (``peak_g · sin(2 pi (t - t0) / duration)``), so its velocity change
    is zero and the sensor does not drift away; ``direction`` is a world-frame vector (normalised).
    The attitude never changes: any tilt a filter reports beyond noise is shock leakage. AN5551
    section 5's shock case; 10 g over 10 ms is a hammer tap on a steel frame.
    """

    pitch_deg: float = 12.0
    roll_deg: float = -20.0
    peak_g: float = 10.0
    duration_s: float = 0.01
    period_s: float = 0.7
    direction: tuple[float, float, float] = (0.6, 0.3, 0.74)

    def __post_init__(self) -> None:
        if not 0.0 < self.duration_s <= self.period_s:
            raise ValueError(f"Shocks: need 0 < duration_s ({self.duration_s}) <= period_s ({self.period_s})")
        if not np.linalg.norm(self.direction) > 0:
            raise ValueError(f"Shocks.direction must be non-zero, got {self.direction}")

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return np.broadcast_to(pose_matrix(self.pitch_deg, self.roll_deg), (t.shape[0], 3, 3))

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((t.shape[0], 3))

    def linear_accel_world_g(self, t: np.ndarray) -> np.ndarray:
        ph = np.mod(times(t), self.period_s)
        pulse = np.where(ph < self.duration_s, np.sin(2.0 * np.pi * ph / self.duration_s), 0.0)
        d = np.asarray(self.direction, float)
        return self.peak_g * pulse[:, None] * (d / np.linalg.norm(d))[None, :]


_UPRIGHT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # world z -> sensor +y


@dataclass(frozen=True)
class PlaneRotation(PoseScenario):
    """A 2-axis sensor mounted upright (gravity in its x-y plane) turning about its z axis.

    The in-plane angle is ``θ = start_deg + rate_dps·t`` with ``up = [sin θ, cos θ, 0]`` (so
    ``tilt_atan = atan2(X, Y) = θ``) over the full circle; ``plane_tilt_deg`` tips the rotation axis
    out of the horizontal (up_z = sin(plane_tilt)), the mounting error a calibration must live with.
    """

    rate_dps: float = 10.0
    start_deg: float = 0.0
    plane_tilt_deg: float = 0.0

    def angle_deg(self, t: np.ndarray) -> np.ndarray:
        return self.start_deg + self.rate_dps * times(t)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        th = np.radians(self.angle_deg(t))
        tilt = rot_x(np.full(th.shape, -np.radians(self.plane_tilt_deg)))
        return rot_z(th) @ tilt @ _UPRIGHT


@dataclass(frozen=True)
class PoseTrajectory(PoseScenario):
    """Any attitude history: a callable ``C(t)`` (world-to-sensor, (N, 3, 3)) or keyframes.

    ``from_keyframes`` interpolates on the rotation group (slerp) with a quintic ease, so the rate is
    zero at every keyframe and continuous in between: repeat a keyframe to dwell (tumble
    calibrations). ``linear_accel`` (world frame, g) is optional.
    """

    rotation_fn: Callable[[np.ndarray], np.ndarray]
    linear_accel_fn: Callable[[np.ndarray], np.ndarray] | None = None

    def rotation(self, t: np.ndarray) -> np.ndarray:
        c = np.asarray(self.rotation_fn(t), float)
        if c.shape != (t.shape[0], 3, 3):
            raise ValueError(f"PoseTrajectory rotation callable returned shape {c.shape}, "
                             f"expected {(t.shape[0], 3, 3)}")
        return c

    def linear_accel_world_g(self, t: np.ndarray) -> np.ndarray | None:
        return None if self.linear_accel_fn is None else np.asarray(self.linear_accel_fn(t), float)

    @classmethod
    def from_keyframes(cls, times_s: Sequence[float], rotations: np.ndarray) -> PoseTrajectory:
        ts = np.asarray(times_s, float)
        rs = np.asarray(rotations, float)
        if ts.ndim != 1 or rs.shape != (ts.shape[0], 3, 3) or ts.shape[0] < 1:
            raise ValueError(f"keyframes need N times and (N, 3, 3) rotations, got {ts.shape} and {rs.shape}")
        if np.any(np.diff(ts) < 0):
            raise ValueError(f"keyframe times must not decrease: {ts.tolist()}")
        if not np.allclose(rs @ np.swapaxes(rs, 1, 2), np.eye(3), atol=1e-9):
            raise ValueError("keyframe rotations must be orthonormal")
        seg = rotvec_from_matrix(rs[1:] @ np.swapaxes(rs[:-1], 1, 2)) if ts.shape[0] > 1 else np.zeros((0, 3))

        def rot(t: np.ndarray) -> np.ndarray:
            if ts.shape[0] == 1:
                return np.broadcast_to(rs[0], (t.shape[0], 3, 3))
            i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
            dt = ts[i + 1] - ts[i]
            s = np.clip(np.where(dt > 0, (t - ts[i]) / np.where(dt > 0, dt, 1.0), 1.0), 0.0, 1.0)
            s = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
            return matrix_from_rotvec(seg[i] * s[:, None]) @ rs[i]

        return cls(rotation_fn=rot)

    @classmethod
    def from_angles(cls, times_s: Sequence[float], pitch_deg: Sequence[float], roll_deg: Sequence[float],
                    yaw_deg: Sequence[float] | float = 0.0) -> PoseTrajectory:
        p, r, y = (np.asarray(v, float) for v in (pitch_deg, roll_deg, yaw_deg))
        rot = pose_matrix(p, r, y)
        return cls.from_keyframes(times_s, rot)


def plane_matrix(angle_deg: np.ndarray | float, plane_tilt_deg: float = 0.0) -> np.ndarray:
    """Attitude of an upright-mounted sensor at in-plane angle θ (``up = [sin θ, cos θ, 0]``), (N, 3, 3)."""
    th = np.radians(np.atleast_1d(np.asarray(angle_deg, float)))
    return rot_z(th) @ rot_x(np.full(th.shape, -np.radians(plane_tilt_deg))) @ _UPRIGHT


# --------------------------------------------------------------------------------------------
# Replay

REPLAY_REQUIRED = ("t", "pitch_deg", "roll_deg")
REPLAY_OPTIONAL = ("ax", "ay", "az", "gx", "gy", "gz", "temp")


class Replay(PoseScenario):
    """True motion from a CSV file, linearly interpolated (held before the first / after the last row).

    Columns (header row required): ``t`` (s, increasing), ``pitch_deg``, ``roll_deg``; optional
    ``ax, ay, az``: *linear* (non-gravitational) acceleration in the sensor frame, g, added to the
    gravity reaction; ``gx, gy, gz``: sensor-frame rate, dps (otherwise derived from the pose
    history, yaw taken as 0); ``temp``: die temperature, degrees C. Roll is unwrapped before
    interpolation so a trace through ±180 deg does not spin the sensor.
    """

    def __init__(self, csv_path: str | Path, loop: bool = False) -> None:
        self.path = Path(csv_path)
        self.loop = loop
        cols = self._read(self.path)
        self.t = cols["t"]
        self.pitch = cols["pitch_deg"]
        self.roll = np.degrees(np.unwrap(np.radians(cols["roll_deg"])))
        self.accel = np.stack([cols[k] for k in ("ax", "ay", "az")], axis=1) if "ax" in cols else None
        self.gyro = np.stack([cols[k] for k in ("gx", "gy", "gz")], axis=1) if "gx" in cols else None
        self.temp = cols.get("temp")

    @staticmethod
    def _read(path: Path) -> dict[str, np.ndarray]:
        try:
            with path.open(newline="") as fh:
                rows = list(csv.reader(fh))
        except OSError as exc:
            raise ValueError(f"replay file {path}: cannot read ({exc.strerror})") from exc
        rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
        if not rows:
            raise ValueError(f"replay file {path}: empty (need a header row "
                             f"{', '.join(REPLAY_REQUIRED)}, ...)")
        header = [h.strip() for h in rows[0]]
        missing = [c for c in REPLAY_REQUIRED if c not in header]
        if missing:
            raise ValueError(f"replay file {path}: missing column(s) {', '.join(missing)} (header: {header})")
        unknown = [c for c in header if c not in REPLAY_REQUIRED + REPLAY_OPTIONAL]
        if unknown:
            raise ValueError(f"replay file {path}: unknown column(s) {', '.join(unknown)} "
                             f"(allowed: {', '.join(REPLAY_REQUIRED + REPLAY_OPTIONAL)})")
        for group in (("ax", "ay", "az"), ("gx", "gy", "gz")):
            present = [c for c in group if c in header]
            if present and len(present) != 3:
                raise ValueError(f"replay file {path}: columns {', '.join(group)} go together, got only "
                                 f"{', '.join(present)}")
        data = np.empty((len(rows) - 1, len(header)))
        for i, row in enumerate(rows[1:], start=2):
            if len(row) != len(header):
                raise ValueError(f"replay file {path}, line {i}: {len(row)} fields, header has {len(header)}")
            for j, cell in enumerate(row):
                try:
                    data[i - 2, j] = float(cell)
                except ValueError:
                    raise ValueError(f"replay file {path}, line {i}, column {header[j]}: "
                                     f"not a number: {cell!r}") from None
        if data.shape[0] < 1:
            raise ValueError(f"replay file {path}: no data rows")
        if not np.all(np.isfinite(data)):
            i = int(np.argwhere(~np.isfinite(data))[0, 0]) + 2
            raise ValueError(f"replay file {path}, line {i}: non-finite value")
        cols = {h: data[:, j] for j, h in enumerate(header)}
        bad = np.nonzero(np.diff(cols["t"]) <= 0)[0]
        if bad.size:
            i = int(bad[0]) + 3
            raise ValueError(f"replay file {path}, line {i}: t must increase ({cols['t'][bad[0] + 1]} after "
                             f"{cols['t'][bad[0]]})")
        if np.any(np.abs(cols["pitch_deg"]) > 90.0):
            i = int(np.argmax(np.abs(cols["pitch_deg"]) > 90.0)) + 2
            raise ValueError(f"replay file {path}, line {i}: pitch_deg outside -90..90")
        return cols

    def _tt(self, t: np.ndarray) -> np.ndarray:
        if self.loop and self.t.shape[0] > 1:
            return self.t[0] + np.mod(t - self.t[0], self.t[-1] - self.t[0])
        return t

    def _interp(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.interp(self._tt(t), self.t, y)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return pose_matrix(self._interp(t, self.pitch), self._interp(t, self.roll))

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        if self.gyro is None:
            return super().angular_rate_dps(t)
        return np.stack([self._interp(t, self.gyro[:, k]) for k in range(3)], axis=1)

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        return super().temperature_c(t) if self.temp is None else self._interp(t, self.temp)

    def truth(self, t: np.ndarray) -> MotionTruth:
        tr = super().truth(t)
        if self.accel is None:
            return tr
        t = times(t)
        lin = np.stack([self._interp(t, self.accel[:, k]) for k in range(3)], axis=1)
        return dataclasses.replace(tr, specific_force_g=tr.specific_force_g + lin)


# --------------------------------------------------------------------------------------------
# From config


def make_scenario(settings: EmulatorSettings) -> Scenario:
    """The scenario a config's ``[sensor.emulator]`` section asks for, with its die temperature.

    ``fixed``: the pose (pitch_deg, roll_deg); ``sweep``: `SlowSweep` around it; ``solar_day``: a
    `SolarTrackerDay` compressed to one day per ``sweep_period_s`` seconds, tube slope = pitch_deg;
    ``vehicle``: `Vehicle` on a grade of pitch_deg; ``vibration``: 50 Hz, 0.25 g on the pose;
    ``replay``: `Replay` of ``replay_file`` (its ``temp`` column, if any, wins over temperature_c).
    """
    kind = settings.scenario
    temp = ConstantTemperature(settings.temperature_c)
    if kind == "fixed":
        scn: Scenario = FixedPose(settings.pitch_deg, settings.roll_deg)
    elif kind == "sweep":
        try:
            scn = SlowSweep((settings.pitch_deg, settings.roll_deg), settings.sweep_amplitude_deg,
                            settings.sweep_period_s)
        except ValueError as exc:
            raise ValueError(f"sensor.emulator: sweep_amplitude_deg = {settings.sweep_amplitude_deg} with "
                             f"pitch_deg = {settings.pitch_deg}: {exc}") from None
    elif kind == "solar_day":
        scn = SolarTrackerDay(time_scale=86400.0 / settings.sweep_period_s, slope_deg=settings.pitch_deg)
    elif kind == "vehicle":
        scn = Vehicle(grade_deg=settings.pitch_deg)
    elif kind == "vibration":
        scn = Vibration(pitch_deg=settings.pitch_deg, roll_deg=settings.roll_deg)
    elif kind == "replay":
        if not settings.replay_file:
            raise ValueError("sensor.emulator.replay_file: required when scenario = \"replay\"")
        rep = Replay(settings.replay_file)
        return rep if rep.temp is not None else WithTemperature(rep, temp)
    else:
        raise ValueError(f"sensor.emulator.scenario: unknown scenario {kind!r}")
    return WithTemperature(scn, temp)
