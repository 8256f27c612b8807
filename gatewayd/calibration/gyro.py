"""Gyro bias: continuous estimation at rest (MotionDI gyro calibration) and against temperature (MotionGT).

A window is still when every accelerometer axis' standard deviation is below ``acc_thr_g`` and every
gyro axis' below ``gyro_thr_dps`` (MotionDI's AccThr / GyroThr) and the mean rate is small. Still
windows update an exponentially weighted mean with memory ``time_constant_s`` (the first ones a
plain mean, so the estimate converges as 1/sqrt(t) from the start). With ``learn_temperature`` the
still means also fill a table of bins by die temperature, and a weighted line through the bins gives
bias(T) for when the device moves (MotionGT).
"""

from __future__ import annotations

import math

import numpy as np

from gatewayd.calibration.settings import GyroCalibrationSettings
from gatewayd.calibration.temperature import linear_fit
from gatewayd.calibration.windows import Window

MAX_STILL_RATE_DPS = 5.0  # a mean rate above this is motion, not bias (typical bias is a few tenths)
MIN_SPAN_C = 5.0  # least temperature span of the table before its slope is used


class GyroBias:
    """State: the at-rest estimate, its uncertainty, the temperature table."""

    def __init__(self, settings: GyroCalibrationSettings | None = None, noise_dps: float = 0.03) -> None:
        self.settings = settings or GyroCalibrationSettings()
        self.noise_dps = noise_dps  # per-sample noise, for the uncertainty
        self.bias = np.zeros(3)
        self.weight_s = 0.0  # effective still seconds behind the estimate
        self.samples = 0
        self.temperature_c = math.nan
        self.at_rest = False
        self.rest_time_s = 0.0
        self.table: dict[int, list[float]] = {}  # bin -> [sum_T*w, sum_bx*w, sum_by*w, sum_bz*w, w]
        self.prior: tuple[np.ndarray, float, np.ndarray, float] | None = None  # (b0, T0, k, sigma)

    def set_prior(
        self,
        bias_dps: np.ndarray,
        reference_temp_c: float,
        tempco: np.ndarray,
        sigma_dps: float,
        table: tuple[tuple[float, float, float, float, float], ...] = (),
    ) -> None:
        """From the store: used until (and blended with) the at-rest estimate."""
        self.prior = (np.asarray(bias_dps, float), reference_temp_c, np.asarray(tempco, float), sigma_dps)
        for t, bx, by, bz, w in table:
            b = math.floor(t / self.settings.temperature_bin_c)
            self.table[b] = [t * w, bx * w, by * w, bz * w, w]

    def is_still(self, w: Window) -> bool:
        s = self.settings
        if w.gyro_mean is None or w.gyro_std is None:
            return False
        acc_std = w.accel_std[np.isfinite(w.accel_std)]
        return bool(
            np.all(acc_std < s.acc_thr_g)
            and np.all(w.gyro_std < s.gyro_thr_dps)
            and np.all(np.abs(w.gyro_mean) < MAX_STILL_RATE_DPS)
        )

    def update(self, w: Window, dt_s: float) -> bool:
        """Feed one window (``dt_s`` long); True when it was still and the estimate moved."""
        if not self.settings.enabled:
            return False
        self.at_rest = self.is_still(w)
        if not self.at_rest:
            self.rest_time_s = 0.0
            return False
        assert w.gyro_mean is not None
        self.rest_time_s += dt_s
        tau = self.settings.time_constant_s
        self.weight_s = self.weight_s * math.exp(-dt_s / tau)
        new_w = self.weight_s + dt_s
        self.bias = (self.bias * self.weight_s + w.gyro_mean * dt_s) / new_w
        self.weight_s = new_w
        self.samples += w.n
        if math.isfinite(w.temperature_c):
            self.temperature_c = w.temperature_c
            if self.settings.learn_temperature:
                b = math.floor(w.temperature_c / self.settings.temperature_bin_c)
                row = self.table.setdefault(b, [0.0, 0.0, 0.0, 0.0, 0.0])
                for i, v in enumerate((w.temperature_c, *w.gyro_mean)):
                    row[i] += v * dt_s
                row[4] += dt_s
        return True

    @property
    def sigma_dps(self) -> float:
        """1-sigma of the at-rest mean (white noise over the effective still time)."""
        if self.weight_s <= 0:
            return self.prior[3] if self.prior else math.inf
        # the window means average n samples each: sigma / sqrt(ODR * weight_s) ~ noise density / sqrt(2 t)
        return self.noise_dps / math.sqrt(max(self.samples, 1))

    def table_rows(self) -> tuple[tuple[float, float, float, float, float], ...]:
        return tuple(
            (r[0] / r[4], r[1] / r[4], r[2] / r[4], r[3] / r[4], r[4])
            for _, r in sorted(self.table.items())
            if r[4] > 0
        )

    def model(self) -> tuple[np.ndarray, float, np.ndarray] | None:
        """(bias at T0, T0, tempco) from the temperature table, None until it spans MIN_SPAN_C."""
        rows = self.table_rows()
        if len(rows) < 2 or rows[-1][0] - rows[0][0] < MIN_SPAN_C:
            return None
        t = np.array([r[0] for r in rows])
        w = np.array([r[4] for r in rows])
        t0 = 25.0
        fits = [linear_fit(t - t0, np.array([r[1 + i] for r in rows]), w) for i in range(3)]
        return np.array([f[0] for f in fits]), t0, np.array([f[1] for f in fits])

    def slope(self) -> np.ndarray | None:
        """Bias against temperature (dps/degC): the learnt table's line, else the stored tempco."""
        m = self.model() if self.settings.learn_temperature else None
        if m is not None:
            return m[2]
        if self.prior is not None and np.any(self.prior[2]):
            return self.prior[2]
        return None

    def model_delta(self, t_from: float, t_to: float) -> np.ndarray | None:
        """b(t_to) - b(t_from) of the temperature model (None without a model or temperatures)."""
        k = self.slope()
        if k is None or not (math.isfinite(t_from) and math.isfinite(t_to)):
            return None
        return k * (t_to - t_from)

    def bias_at(self, temperature_c: float) -> np.ndarray | None:
        """The bias to subtract now: fresh at-rest estimate, else the temperature model, else the prior."""
        if self.weight_s > 0 and (
            self.at_rest
            or not math.isfinite(temperature_c)
            or not math.isfinite(self.temperature_c)
            or abs(temperature_c - self.temperature_c) < self.settings.temperature_bin_c / 2
        ):
            return self.bias.copy()
        m = self.model() if self.settings.learn_temperature else None
        if m is not None and math.isfinite(temperature_c):
            b0, t0, k = m
            return b0 + k * (temperature_c - t0)
        if self.weight_s > 0:
            return self.bias.copy()
        if self.prior is not None:
            b0, t0, k, _ = self.prior
            return b0 + k * ((temperature_c - t0) if math.isfinite(temperature_c) else 0.0)
        return None
