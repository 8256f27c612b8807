"""Die temperature profiles for the emulator: pure functions of time (constant, ramp, sweep, steps, day).

A scenario carries one (`gatewayd.emulator.kinematics.WithTemperature`); the error model turns the
temperature into bias and sensitivity drift, so a profile is how a test or benchmark plays a climate
chamber or a day in the sun.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from gatewayd.sensors.datasheet import REFERENCE_TEMPERATURE_C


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
