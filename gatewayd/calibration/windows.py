"""Still windows: samples grouped in fixed-length windows, each reduced to mean, spread and temperature.

The runtime calibrations and the gyro bias estimator both work on window means: averaging n samples
cuts the noise by sqrt(n) (AN5551 eq. 10), and a window's standard deviation tells whether the
device was still (or moving slowly enough) while it was taken.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gatewayd.estimators.an5551 import noise_rms_g
from gatewayd.sensors.datasheet import accel_noise_density_g


def accel_noise_sigma_g(chip: str, bandwidth_hz: float) -> float:
    """Per-sample RMS noise, g (AN5551 eq. 13) from the parameter file: it scales the still thresholds."""
    return noise_rms_g(accel_noise_density_g(chip), bandwidth_hz)


@dataclass(frozen=True, slots=True)
class Window:
    t: float  # sensor time of the window's last sample
    n: int
    accel_mean: np.ndarray  # (3,), NaN z on 2-axis sensors
    accel_std: np.ndarray
    gyro_mean: np.ndarray | None
    gyro_std: np.ndarray | None
    temperature_c: float


class Windower:
    """Cuts a stream of batches into windows of ``length`` samples (a window never spans a gap)."""

    def __init__(self, length: int) -> None:
        self.length = max(2, int(length))
        self._a: list[np.ndarray] = []
        self._g: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._temps: list[float] = []
        self._n = 0

    def reset(self) -> None:
        self._a, self._g, self._t, self._temps, self._n = [], [], [], [], 0

    def feed(
        self, t: np.ndarray, accel: np.ndarray, gyro: np.ndarray | None, temperature_c: float
    ) -> list[Window]:
        out: list[Window] = []
        i = 0
        n = t.shape[0]
        while i < n:
            take = min(self.length - self._n, n - i)
            self._t.append(t[i : i + take])
            self._a.append(accel[i : i + take])
            if gyro is not None:
                self._g.append(gyro[i : i + take])
            self._temps.append(temperature_c)
            self._n += take
            i += take
            if self._n >= self.length:
                a = np.concatenate(self._a)
                g = np.concatenate(self._g) if self._g else None
                temps = [x for x in self._temps if math.isfinite(x)]
                out.append(
                    Window(
                        t=float(np.concatenate(self._t)[-1]),
                        n=a.shape[0],
                        accel_mean=a.mean(axis=0),
                        accel_std=a.std(axis=0),
                        gyro_mean=None if g is None else g.mean(axis=0),
                        gyro_std=None if g is None else g.std(axis=0),
                        temperature_c=float(np.mean(temps)) if temps else math.nan,
                    )
                )
                self.reset()
        return out
