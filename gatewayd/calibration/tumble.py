"""Factory multi-position calibration: 4-point tumble (2-axis, about Z) and 6-position (3-axis).

Each position has a known gravity direction u_k in the sensor frame (the accelerometer reads +1 g on
the axis pointing up). With the still means r_k, r = A u + b is solved by least squares for the bias
b and the full matrix A (sensitivity, cross-axis and the fixture's own frame: no rotation ambiguity
here), and M = A^-1. The residuals (r_k - A u_k - b, mg) show a misplaced step or nonlinearity; the
quality is GOOD when the largest is near the noise, OK within a few mg, else POOR (not applied).
A step whose reading points more than ``pose_tolerance_deg`` away from where that position should
point is refused: that is the operator holding the part the wrong way round.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gatewayd.calibration.runtime2d import FitResult

# name -> gravity direction in the sensor frame (the reading, g). 2-axis: angle about Z,
# up = (sin a, cos a) as AN5551 eq. 3 (atan2(X, Y)) reads it.
POSITIONS_2AXIS: dict[str, tuple[float, float, float]] = {
    "0": (0.0, 1.0, 0.0),
    "90": (1.0, 0.0, 0.0),
    "180": (0.0, -1.0, 0.0),
    "270": (-1.0, 0.0, 0.0),
}
POSITIONS_3AXIS: dict[str, tuple[float, float, float]] = {
    "x_up": (1.0, 0.0, 0.0),
    "x_down": (-1.0, 0.0, 0.0),
    "y_up": (0.0, 1.0, 0.0),
    "y_down": (0.0, -1.0, 0.0),
    "z_up": (0.0, 0.0, 1.0),
    "z_down": (0.0, 0.0, -1.0),
}
ALIASES_2AXIS = {"y_up": "0", "x_up": "90", "y_down": "180", "x_down": "270"}
DESCRIPTIONS = {
    "0": "sensing plane vertical, Y axis pointing up (0 deg)",
    "90": "turned to 90 deg: X axis pointing up",
    "180": "turned to 180 deg: Y axis pointing down",
    "270": "turned to 270 deg: X axis pointing down",
    "x_up": "X axis pointing up",
    "x_down": "X axis pointing down",
    "y_up": "Y axis pointing up",
    "y_down": "Y axis pointing down",
    "z_up": "Z axis pointing up (flat, label up)",
    "z_down": "Z axis pointing down (upside down)",
}


class TumbleError(ValueError):
    """A step refused (wrong pose, unknown name, not still)."""


def positions(accel_axes: int) -> dict[str, tuple[float, float, float]]:
    return POSITIONS_2AXIS if accel_axes == 2 else POSITIONS_3AXIS


def canonical(name: str, accel_axes: int) -> str:
    n = name.strip().lower()
    if accel_axes == 2:
        n = ALIASES_2AXIS.get(n, n.removesuffix("deg"))
    if n not in positions(accel_axes):
        raise TumbleError(
            f"unknown position {name!r}; {accel_axes}-axis positions: {', '.join(positions(accel_axes))}"
        )
    return n


@dataclass(slots=True)
class TumbleStep:
    name: str
    accel_g: np.ndarray  # still mean
    std_g: np.ndarray
    samples: int
    temperature_c: float = math.nan


@dataclass(slots=True)
class Tumble:
    """A multi-position session: `record` each position, then `fit`."""

    accel_axes: int
    pose_tolerance_deg: float = 10.0
    noise_g: float = 1e-4  # per-step mean noise, g (sets the GOOD residual)
    steps: dict[str, TumbleStep] = field(default_factory=dict)

    @property
    def required(self) -> list[str]:
        return list(positions(self.accel_axes))

    @property
    def missing(self) -> list[str]:
        return [p for p in self.required if p not in self.steps]

    def expected(self, name: str) -> np.ndarray:
        return np.asarray(positions(self.accel_axes)[canonical(name, self.accel_axes)], float)

    def check_pose(self, name: str, accel_g: np.ndarray) -> float:
        """Angle (deg) between the reading and where ``name`` should point; TumbleError beyond tolerance."""
        k = self.accel_axes
        r = np.asarray(accel_g, float)[:k]
        u = self.expected(name)[:k]
        norm = float(np.linalg.norm(r))
        if not math.isfinite(norm) or norm < 0.5:
            raise TumbleError(
                f"position {name}: reading {np.round(r, 4).tolist()} g is not about 1 g: "
                "is the sensor working and still?"
            )
        ang = math.degrees(math.acos(max(-1.0, min(1.0, float(r @ u) / norm))))
        if ang > self.pose_tolerance_deg:
            best = min(positions(k), key=lambda p: -float(np.asarray(positions(k)[p])[:k] @ r))
            raise TumbleError(
                f"position {name}: the sensor reads {ang:.1f} deg away from that pose "
                f"(looks like {best}: {DESCRIPTIONS[best]}); place it as asked and retry"
            )
        return ang

    def record(
        self,
        name: str,
        accel_g: np.ndarray,
        std_g: np.ndarray | None = None,
        samples: int = 1,
        temperature_c: float = math.nan,
    ) -> TumbleStep:
        n = canonical(name, self.accel_axes)
        self.check_pose(n, accel_g)
        step = TumbleStep(
            n,
            np.asarray(accel_g, float),
            np.zeros(3) if std_g is None else np.asarray(std_g),
            samples,
            temperature_c,
        )
        self.steps[n] = step
        return step

    def fit(self) -> tuple[FitResult, dict[str, float]]:
        """Correction and per-position residuals (mg); needs every position."""
        if self.missing:
            raise TumbleError(f"positions still to do: {', '.join(self.missing)}")
        k = self.accel_axes
        names = self.required
        u = np.array([self.expected(n)[:k] for n in names])
        r = np.array([self.steps[n].accel_g[:k] for n in names])
        design = np.column_stack([u, np.ones(len(names))])  # r = [A | b] [u; 1]
        sol, *_ = np.linalg.lstsq(design, r, rcond=None)
        a = sol[:k].T
        b = sol[k]
        resid = r - (u @ a.T + b)
        res_mg = {n: float(np.linalg.norm(resid[i]) * 1e3) for i, n in enumerate(names)}
        m = np.eye(3)
        m[:k, :k] = np.linalg.inv(a)
        bias = np.zeros(3)
        bias[:k] = b
        worst = max(res_mg.values())
        good = 4.0 * self.noise_g * 1e3 + 0.3  # 4 sigma of a step mean + 0.3 mg nonlinearity allowance
        if np.any(np.abs(bias) > 0.2) or np.any(np.abs(np.diag(m)[:k] - 1.0) > 0.2):
            quality, why = "POOR", "implausible result (offset > 200 mg or scale > 20 %)"
        elif worst <= good:
            quality, why = "GOOD", ""
        elif worst <= 5.0 * good:
            quality, why = "OK", f"largest residual {worst:.3f} mg"
        else:
            quality, why = "POOR", f"largest residual {worst:.3f} mg: a step not still or misplaced?"
        temps = [s.temperature_c for s in self.steps.values() if math.isfinite(s.temperature_c)]
        rms = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))) * 1e3)
        fr = FitResult(
            bias,
            m,
            quality,
            rms,
            len(names),
            0.0,
            why,
            temperature_c=float(np.mean(temps)) if temps else math.nan,
        )
        return fr, res_mg

    def to_dict(self) -> dict[str, object]:
        return {
            "accel_axes": self.accel_axes,
            "steps": {
                n: {
                    "accel_g": s.accel_g.tolist(),
                    "std_g": s.std_g.tolist(),
                    "samples": s.samples,
                    "temperature_c": s.temperature_c,
                }
                for n, s in self.steps.items()
            },
        }

    @classmethod
    def from_dict(cls, d: dict[str, object], **kw: float) -> Tumble:
        t = cls(int(d["accel_axes"]), **kw)  # type: ignore[arg-type]
        for n, s in dict(d.get("steps", {})).items():  # type: ignore[call-overload]
            t.steps[n] = TumbleStep(
                n,
                np.asarray(s["accel_g"], float),
                np.asarray(s["std_g"], float),
                int(s["samples"]),
                float(s["temperature_c"] if s["temperature_c"] is not None else math.nan),
            )
        return t
