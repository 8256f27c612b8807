"""The emulator's scenario library: where the sensor points and how it moves, and the one a config asks for.

Each is a `PoseScenario` (`gatewayd.emulator.kinematics`): an attitude history, optionally a linear
acceleration, from which rate and specific force follow. At rest (`FixedPose`), slowly varying
(`SlowSweep`), a solar tracker's day, a vehicle's drive cycle, vibration, shocks, a 2-axis sensor
turning in its plane, and any keyframed attitude (`PoseTrajectory`); `make_scenario` builds the one
``[sensor.emulator]`` names.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gatewayd.emulator.kinematics import G0, PoseScenario, Scenario, WithTemperature, times
from gatewayd.emulator.replay import Replay
from gatewayd.emulator.temperature import ConstantTemperature
from gatewayd.geometry import (
    UPRIGHT,
    Z_UP,
    matrix_from_rotvec,
    pose_matrix,
    rot_x,
    rot_y,
    rot_z,
    rotvec_from_matrix,
)

if TYPE_CHECKING:
    from gatewayd.sensors.settings import EmulatorSettings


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
            d = Z_UP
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
        return rot_z(th) @ tilt @ UPRIGHT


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
