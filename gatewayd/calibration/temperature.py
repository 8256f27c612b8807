"""Temperature compensation: AN5551's 2-point method (eq. 11-12) and an N-point linear fit per axis.

A factory run (or the runtime learner) records the still reading of a fixed pose at several die
temperatures; the bias slope per axis is the least-squares line through them (with two points it is
exactly AN5551 eq. 11, Slope = (Acc_T2 - Acc_T1) / (T2 - T1)), and the stage corrects with eq. 12,
Acc_comp = Acc_T - (T - T1) Slope. With readings in two or more poses per temperature, the change
that grows with the reading itself is the sensitivity drift, fitted per axis as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def linear_fit(x: np.ndarray, y: np.ndarray, w: np.ndarray | None = None) -> tuple[float, float]:
    """(intercept, slope) of the weighted least-squares line y = a + b x."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    w = np.ones_like(x) if w is None else np.asarray(w, float)
    design = np.column_stack([np.ones_like(x), x]) * np.sqrt(w)[:, None]
    (a, b), *_ = np.linalg.lstsq(design, y * np.sqrt(w), rcond=None)
    return float(a), float(b)


@dataclass(slots=True)
class TemperaturePoint:
    temperature_c: float
    accel_g: np.ndarray  # still mean, (3,) (NaN z on 2-axis)
    pose: str = "fixed"


@dataclass(slots=True)
class TemperatureCalibration:
    """Collects (temperature, still reading, pose) points and fits bias and sensitivity tempcos."""

    reference_temp_c: float = 25.0
    points: list[TemperaturePoint] = field(default_factory=list)

    def add(self, temperature_c: float, accel_g: np.ndarray, pose: str = "fixed") -> None:
        if not math.isfinite(temperature_c):
            raise ValueError("temperature point without a temperature reading")
        self.points.append(TemperaturePoint(float(temperature_c), np.asarray(accel_g, float)[:3], pose))

    def span_c(self) -> float:
        t = [p.temperature_c for p in self.points]
        return max(t) - min(t) if t else 0.0

    def fit(self) -> tuple[np.ndarray, np.ndarray]:
        """(bias_tempco_g_per_c, sensitivity_tempco_per_c), per axis, about reference_temp_c.

        Per axis: a_i(T) = a_i(T0) (1 + ks dT) + kb dT. With one pose only kb is fitted (ks = 0:
        the 2-point method cannot tell the two apart, AN5551's slope is their sum in that pose).
        """
        if len(self.points) < 2 or self.span_c() < 10.0:
            raise ValueError(
                f"{len(self.points)} temperature points over {self.span_c():.1f} degC: need two "
                "or more at least 10 degC apart (AN5551 4.2 step 2)"
            )
        poses = sorted({p.pose for p in self.points})
        kb, ks = np.zeros(3), np.zeros(3)
        t0 = self.reference_temp_c
        for i in range(3):
            rows, ys = [], []
            for p in self.points:
                if not math.isfinite(p.accel_g[i]):
                    continue
                dt = p.temperature_c - t0
                one_hot = [1.0 if p.pose == q else 0.0 for q in poses]
                rows.append((one_hot, dt, p.accel_g[i]))
                ys.append(p.accel_g[i])
            if not rows:
                continue
            if len(poses) == 1:
                _, kb[i] = linear_fit(np.array([r[1] for r in rows]), np.array(ys))
                continue
            # unknowns: a_i(T0) per pose, kb, ks' (ks' multiplies a(T0) dT ~ reading * dT)
            design = np.array([[*oh, dt, dt * y] for oh, dt, y in rows])
            sol, *_ = np.linalg.lstsq(design, np.array(ys), rcond=None)
            kb[i], ks[i] = sol[len(poses)], sol[len(poses) + 1]
        return kb, ks
