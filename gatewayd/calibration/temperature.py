"""Temperature compensation: AN5551's 2-point method (eq. 11-12) and an N-point linear fit per axis.

A factory run (or the runtime learner) records the still reading of a fixed pose at several die
temperatures; the bias slope per axis is the least-squares line through them (with two points it is
exactly AN5551 eq. 11, Slope = (Acc_T2 - Acc_T1) / (T2 - T1)), and the stage corrects with eq. 12,
Acc_comp = Acc_T - (T - T1) Slope. With readings in two or more poses per temperature, the change
that grows with the reading itself is the sensitivity drift, fitted per axis as well.

No compensation may make a device worse (issue 15). In one pose an axis reading a_i sees
``kb_i + ks_i a_i`` per degree: AN5551's slope is offset and sensitivity drift together, and taking it
all as offset drift puts a wrong offset on that axis everywhere else (0.62 deg over -40..105 degC where
the uncompensated device was 0.33). So per axis, from the readings of the recorded poses:

- two poses reading at least ``SEPARATE_POSES_G`` apart: offset and sensitivity drift are fitted;
- else two or more poses all near 0 g (``ZERO_G_LIMIT_G``): the offset drift alone;
- else nothing is fitted for that axis, and the report says which poses to add (2-axis: two poses
  90 deg apart, e.g. 0 and 90; 3-axis: x_up, y_up and z_up).

One pose is refused: even an axis that reads "0 g" there reads its cross-axis share of the other
axis (~1 %), so its slope carries ks x 0.01 g/degC of sensitivity drift that, on a device with a small
offset drift, is larger than what it removes (5 of 200 drawn devices got worse that way). In two
poses that share mirrors (0 and 180: +-c) and the fit averages it out.

Removing an axis' offset drift does not increase the worst error over a full turn and the temperature
range: an offset's tilt error changes sign under a 180 deg reversal and the sensitivity term's does
not, so the largest error over the circle is at least the offset part plus the rest
(tests/calibration/test_calibration_population.py draws devices and checks every one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ZERO_G_LIMIT_G = 0.05  # an axis this close to 0 g in every pose: its one-pose slope is offset drift
SEPARATE_POSES_G = 0.5  # two poses this far apart on an axis separate offset from sensitivity drift
AXIS_NAMES = ("x", "y", "z")


@dataclass(frozen=True, slots=True)
class TemperatureFit:
    """The coefficients and, per axis, what the recorded poses let the fit see."""

    bias_tempco_g_per_c: np.ndarray  # (3,)
    sensitivity_tempco_per_c: np.ndarray  # (3,)
    fitted: tuple[str, str, str]  # per axis: "offset+sensitivity", "offset", "none" or "no axis"
    notes: tuple[str, ...]  # what was not fitted and which poses would fit it

    @property
    def complete(self) -> bool:
        return all(f in ("offset+sensitivity", "no axis") for f in self.fitted)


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
        """(bias_tempco_g_per_c, sensitivity_tempco_per_c) per axis about reference_temp_c (`report`)."""
        rep = self.report()
        return rep.bias_tempco_g_per_c, rep.sensitivity_tempco_per_c

    def report(self) -> TemperatureFit:
        """Fit per axis what the poses can see (module doc); ValueError when they see nothing at all.

        Per axis: a_i(T) = a_i(T0) (1 + ks dT) + kb dT, a_i(T0) one unknown per pose.
        """
        if len(self.points) < 2 or self.span_c() < 10.0:
            raise ValueError(
                f"{len(self.points)} temperature points over {self.span_c():.1f} degC: need two "
                "or more at least 10 degC apart (AN5551 4.2 step 2)"
            )
        poses = sorted({p.pose for p in self.points})
        kb, ks = np.zeros(3), np.zeros(3)
        fitted: list[str] = []
        notes: list[str] = []
        t0 = self.reference_temp_c
        axes_seen = 0
        for i in range(3):
            rows = [(p.pose, p.temperature_c - t0, float(p.accel_g[i])) for p in self.points
                    if math.isfinite(p.accel_g[i])]
            if not rows:
                fitted.append("no axis")
                continue
            axes_seen += 1
            level = {q: float(np.mean([y for pp, _, y in rows if pp == q])) for q in poses
                     if any(pp == q for pp, _, _ in rows)}
            spread = max(level.values()) - min(level.values())
            name = AXIS_NAMES[i]
            if len(level) >= 2 and spread >= SEPARATE_POSES_G:
                # unknowns: a_i(T0) per pose, kb, ks' (ks' multiplies a(T0) dT ~ reading * dT)
                order = sorted(level)
                design = np.array([[*(1.0 if pp == q else 0.0 for q in order), dt, dt * y]
                                   for pp, dt, y in rows])
                sol, *_ = np.linalg.lstsq(design, np.array([y for _, _, y in rows]), rcond=None)
                kb[i], ks[i] = sol[len(order)], sol[len(order) + 1]
                fitted.append("offset+sensitivity")
            elif len(level) >= 2 and all(abs(v) <= ZERO_G_LIMIT_G for v in level.values()):
                # one level near 0 g (the pose intercepts absorb any pose-to-pose difference)
                order = sorted(level)
                design = np.array([[*(1.0 if pp == q else 0.0 for q in order), dt] for pp, dt, _ in rows])
                sol, *_ = np.linalg.lstsq(design, np.array([y for _, _, y in rows]), rcond=None)
                kb[i] = sol[len(order)]
                fitted.append("offset")
                notes.append(f"axis {name}: offset drift only (it reads about 0 g in every pose, where "
                             "sensitivity drift does not show); a pose with this axis at +-1 g fits its "
                             "sensitivity drift too")
            else:
                fitted.append("none")
                worst = max(level.values(), key=abs)
                notes.append(
                    f"axis {name}: not compensated: it reads {worst:+.3f} g in "
                    f"{'the only pose' if len(level) == 1 else 'every pose'}, where its offset drift "
                    f"cannot be told from its sensitivity drift (taking the slope as offset drift can "
                    f"make the device worse); record the same temperatures in two poses that differ by "
                    f"at least {SEPARATE_POSES_G:g} g on this axis ({self._pose_advice()})")
        if axes_seen and all(f in ("none", "no axis") for f in fitted):
            raise ValueError(f"nothing can be compensated from {len(poses)} pose(s): need 2 poses 90 deg "
                             "apart at the same temperatures (" + self._pose_advice() + "): "
                             + "; ".join(notes))
        return TemperatureFit(kb, ks, (fitted[0], fitted[1], fitted[2]), tuple(notes))

    def _pose_advice(self) -> str:
        two_axis = any(not math.isfinite(p.accel_g[2]) for p in self.points)
        return ("2 poses 90 deg apart, e.g. --pose 0 and --pose 90" if two_axis
                else "3 poses: --pose x_up, y_up and z_up")
