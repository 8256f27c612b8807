"""The seam between the emulator's physics and its register-level chip model.

The physics side (`gatewayd.emulator.scenarios` + `gatewayd.emulator.errors` error models)
answers "what would the sensing element output at these instants", in physical units and with every
analog error applied (bias, sensitivity, cross-axis, nonlinearity, temperature drift, white noise at
the LPF1 bandwidth ODR/2, gyro bias random walk). The chip model (`gatewayd.emulator.chip`) samples
it at its ODR and does what the silicon's digital side does: LPF2, quantisation at the selected full
scale, saturation, the FIFO, timestamps, registers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True, slots=True)
class AnalogSample:
    """Sensing-element outputs at N instants (before the digital filter chain and quantisation)."""

    accel_g: np.ndarray  # (N, 3) specific force as the element reads it, g (z present even on 2-axis)
    gyro_dps: np.ndarray  # (N, 3) angular rate as the element reads it, dps
    temperature_c: np.ndarray  # (N,) die temperature, degrees C


@dataclass(frozen=True, slots=True)
class MotionTruth:
    """True motion at N instants, sensor frame, before any sensor error."""

    specific_force_g: np.ndarray  # (N, 3): gravity reaction (+1 g along up at rest) plus linear accel
    rate_dps: np.ndarray  # (N, 3) true angular rate
    up: np.ndarray  # (N, 3) true unit up-vector (ground truth for accuracy tests)
    temperature_c: np.ndarray  # (N,) true die temperature


class AnalogSource(Protocol):
    """What the chip model samples. Calls come with strictly increasing times (seconds of emulated time)."""

    def sample(self, t: np.ndarray, odr_hz: float) -> AnalogSample:
        """Element outputs at times ``t``; white noise is generated for the bandwidth ODR/2."""
        ...
