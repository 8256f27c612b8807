"""The scenario interface: true motion in the sensor frame as a pure, vectorised function of time.

A scenario's ``truth(t)`` gives the specific force, angular rate, up-vector and die temperature in
the *sensor frame* at every instant of ``t``. Because it is pure, the physics can evaluate it lazily
in any chunking (and at sub-sample instants for its anti-alias average) with identical results.

`PoseScenario` derives everything from an attitude history ``C(t)`` (conventions in
`gatewayd.geometry`):

- Specific force (what an ideal accelerometer reads) is ``C @ (z_world + a_world / g)`` in g: +1 g
  along up at rest.
- The sensor-frame rate follows from ``dC/dt = -[w x] C``; it is computed by a central difference of
  ``C`` (rotation-vector log of ``C(t+h) C(t-h)^T``), so it is consistent with the orientation
  history by construction, whatever the scenario.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gatewayd.emulator.source import MotionTruth
from gatewayd.emulator.temperature import TemperatureProfile, as_profile
from gatewayd.geometry import rate_from_rotations
from gatewayd.sensors.datasheet import REFERENCE_TEMPERATURE_C

G0 = 9.80665  # m/s^2 per g (standard gravity)


def times(t: np.ndarray | float | Sequence[float]) -> np.ndarray:
    """``t`` as a 1-D float array (a scalar becomes length 1); rejects 2-D input with a clear error."""
    arr = np.atleast_1d(np.asarray(t, dtype=float))
    if arr.ndim != 1:
        raise ValueError(f"times must be a 1-D array, got shape {arr.shape}")
    return arr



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
        return rate_from_rotations(c[:n], c[n:], self.RATE_STEP_S)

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
        return rate_from_rotations(c[:n], c[n:], 0.5 * width_s)

    def truth(self, t: np.ndarray) -> MotionTruth:
        t = times(t)
        n = t.shape[0]
        h = self.RATE_STEP_S
        if type(self).angular_rate_dps is PoseScenario.angular_rate_dps:
            # one evaluation for the instants and both difference points (speed: few numpy calls)
            c_all, a_all = self.rotation_and_accel(np.concatenate([t, t + h, t - h]))
            c, a = c_all[:n], (None if a_all is None else a_all[:n])
            rate = rate_from_rotations(c_all[n:2 * n], c_all[2 * n:], h)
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
