"""Runtime accelerometer calibration, 2-axis (IIS2ICLX in its sensing plane): MotionAC2's job, done better.

While the device turns in its sensing plane (a tracker, a boom), gravity traces a circle that the
sensor's errors turn into an ellipse: r = A u + b, |u| = 1, with A = diag(1 + s) (I + X) (sensitivity
and cross-axis) and b the zero-g offset. Still (or slow) window means are points on that ellipse; a
least-squares conic through them gives b and P = (A A^T)^-1, and M with M^T M = P is the correction
x_cal = M (x_raw - b). Gravity alone cannot see a rotation of the frame (A Q fits as well as A): the
``triangular`` frame takes M upper-triangular (y defines the frame and x sees a share of y, the
MotionAC2 cross-axis form), ``symmetric`` the smallest correction; what remains is a mounting angle.

What it cannot see (issue 15): that rotation is the antisymmetric part of the cross-axis matrix. With
``triangular`` the y-seeing-x element stays as a constant angle error, with ``symmetric`` half the
difference of the two elements: either way up to atan(c_max) for a cross-axis element of at most
c_max (the device's data file, `unobservable_rotation_bound_deg`). Every fit states that bound, and
where it exceeds the configured accuracy (``[calibration.runtime] accuracy_deg``) the fit's reason
proposes a reference at a known angle (which removes a constant angle error exactly) or a tumble.
`reference_rotation_deg` is the better estimator once a
known angle is seen: the corrected reading at a known pose (or the half-difference of a known 0/180
reversal, which also cancels any offset left) gives the rotation itself.

Quality: UNKNOWN until enough points over a quarter circle; POOR under a half circle, with a large
residual or with implausible numbers; OK from a half circle; GOOD from 300 degrees with a residual
near the noise. Only OK or better is applied.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from gatewayd.calibration.settings import RuntimeCalibrationSettings
from gatewayd.sensors.datasheet import chip_file

QUALITY_ORDER = {"UNKNOWN": 0, "POOR": 1, "OK": 2, "GOOD": 3}
# the configured accuracy's default ([calibration.runtime] accuracy_deg): one number for the fit,
# the stage and `gatewayd budget`
DEFAULT_ACCURACY_DEG: float = RuntimeCalibrationSettings().accuracy_deg
# The rest of a runtime fit's error besides the rotation (nonlinearity, noise, offset fit): the
# population benchmark's worst is ~0.01 deg; the stated bound adds this much.
RESIDUAL_ALLOWANCE_DEG = 0.03
MIN_POINTS = 8
MAX_POINTS_PER_SECTOR = 16


@dataclass(frozen=True, slots=True)
class FitResult:
    """One fit: correction, quality and diagnostics (Fusion-style internal states)."""

    bias_g: np.ndarray  # (3,)
    matrix: np.ndarray  # (3, 3)
    quality: str
    residual_mg: float
    points: int
    coverage_deg: float
    reason: str = ""
    temperature_c: float = math.nan
    bias_tempco_g_per_c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sensitivity_tempco_per_c: np.ndarray = field(default_factory=lambda: np.zeros(3))
    # bound on the angle error the fit cannot see (the frame rotation), deg; NaN when not stated
    unobservable_deg: float = math.nan

    @property
    def usable(self) -> bool:
        return QUALITY_ORDER[self.quality] >= QUALITY_ORDER["OK"]


def correction_from_shape(p: np.ndarray, frame: str) -> np.ndarray:
    """M with M^T M = P: upper-triangular (Cholesky) or the symmetric square root."""
    p = 0.5 * (p + p.T)
    if frame == "symmetric":
        w, v = np.linalg.eigh(p)
        return (v * np.sqrt(w)) @ v.T
    lower = np.linalg.cholesky(p)  # P = L L^T, M = L^T (upper)
    return lower.T


def fit_ellipse(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and shape P ((x-c)^T P (x-c) = 1) of the least-squares conic through (N, 2) points."""
    x, y = points[:, 0], points[:, 1]
    design = np.column_stack([x * x, x * y, y * y, x, y])
    theta, *_ = np.linalg.lstsq(design, np.ones_like(x), rcond=None)
    a, b, c, d, e = theta
    q = np.array([[a, b / 2], [b / 2, c]])
    if np.any(np.linalg.eigvalsh(q) <= 0):
        raise np.linalg.LinAlgError("the points do not lie on an ellipse")
    centre = -0.5 * np.linalg.solve(q, np.array([d, e]))
    k = 1.0 + centre @ q @ centre
    if k <= 0:
        raise np.linalg.LinAlgError("degenerate conic")
    return centre, q / k


def cross_axis_max(chip: str) -> float:
    """The largest cross-axis element the chip's data file allows (its max, else 3 x typical; NaN
    when the file gives no figure): what a 2-axis runtime fit states it cannot see."""
    spec = chip_file(chip).specs.get("accel.cross_axis")
    if spec is None:
        return math.nan
    return spec.maximum if spec.maximum is not None else 3.0 * spec.value


def unobservable_rotation_bound_deg(cross_axis_max: float, frame: str = "triangular") -> float:
    """Largest angle error a 2-axis runtime fit leaves (the frame rotation gravity cannot see) for
    cross-axis elements of at most ``cross_axis_max``, plus the rest of its error (RESIDUAL_ALLOWANCE_DEG).

    triangular: M^-1 upper-triangular, so y-seeing-x (c_yx) stays as a rotation by atan(c_yx);
    symmetric: the antisymmetric part (c_xy - c_yx)/2 stays, at most c_max as well.
    """
    if frame not in ("triangular", "symmetric"):
        raise ValueError(f"frame {frame!r}: triangular or symmetric")
    return math.degrees(math.atan(abs(cross_axis_max))) + RESIDUAL_ALLOWANCE_DEG


def unobservable_rotation_typical_deg(cross_axis_sigma: float, frame: str = "triangular") -> float:
    """The same rotation at 1 sigma of each element: atan(sigma) (triangular), atan(sigma/sqrt 2)."""
    scale = 1.0 if frame == "triangular" else 1.0 / math.sqrt(2.0)
    return math.degrees(math.atan(abs(cross_axis_sigma) * scale))


def reference_rotation_deg(bias_g: np.ndarray, matrix: np.ndarray, reading_g: np.ndarray,
                           angle_deg: float, reversed_reading_g: np.ndarray | None = None) -> float:
    """The frame rotation a fit left, from a still reading at a known angle (AN5551 eq. 3: the angle
    atan2(X, Y)); with the reading at angle + 180 too, their half-difference cancels any offset left.
    Subtract it from the angles (a zero-set with the known angle does exactly that)."""
    r = np.asarray(reading_g, float)[:2]
    if reversed_reading_g is not None:
        d = 0.5 * (r - np.asarray(reversed_reading_g, float)[:2])
        v = np.asarray(matrix, float)[:2, :2] @ d
    else:
        v = np.asarray(matrix, float)[:2, :2] @ (r - np.asarray(bias_g, float)[:2])
    got = math.degrees(math.atan2(v[0], v[1]))
    return (got - angle_deg + 180.0) % 360.0 - 180.0


def coverage_deg(angles_rad: np.ndarray, sector_deg: float) -> float:
    """Degrees of the circle covered, counted in sectors."""
    n = max(1, round(360.0 / sector_deg))
    idx = np.floor((np.mod(angles_rad, 2 * np.pi)) / (2 * np.pi) * n).astype(int)
    return len(set(idx.tolist())) * 360.0 / n


class Runtime2D:
    """Collects still points in the plane (per angle sector and temperature bin) and fits them."""

    def __init__(
        self,
        *,
        sector_deg: float = 15.0,
        frame: str = "triangular",
        noise_g: float = 1e-4,
        learn_temperature: bool = True,
        temperature_bin_c: float = 10.0,
        temperature_span_c: float = 20.0,
        reference_temp_c: float = 25.0,
        cross_axis_max: float = math.nan,
        accuracy_deg: float = DEFAULT_ACCURACY_DEG,
    ) -> None:
        self.sector_deg = sector_deg
        self.frame = frame
        self.noise_g = noise_g  # per-point (window mean) noise, g: sets the GOOD residual
        self.learn_temperature = learn_temperature
        self.temperature_bin_c = temperature_bin_c
        self.temperature_span_c = temperature_span_c
        self.reference_temp_c = reference_temp_c
        self.cross_axis_max = cross_axis_max  # the device's data file: states the unobservable bound
        self.accuracy_deg = accuracy_deg  # above it the fit proposes a reference / zero-set / tumble
        self._bins: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
        self.last: FitResult | None = None

    @property
    def points(self) -> int:
        return sum(len(v) for v in self._bins.values())

    def add(self, xy: np.ndarray, temperature_c: float = math.nan) -> None:
        """One still point (window mean, g)."""
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return
        sector = math.floor(math.degrees(math.atan2(x, y)) % 360.0 / self.sector_deg)
        tbin = math.floor(temperature_c / self.temperature_bin_c) if math.isfinite(temperature_c) else 0
        pts = self._bins.setdefault((sector, tbin), [])
        pts.append((x, y, temperature_c))
        if len(pts) > MAX_POINTS_PER_SECTOR:  # keep the newest: a sector held still for hours cannot
            del pts[0]  # outweigh the rest of the circle

    def _arrays(self) -> np.ndarray:
        rows = [p for v in self._bins.values() for p in v]
        return np.asarray(rows, dtype=float).reshape(-1, 3)

    def fit(self) -> FitResult:
        data = self._arrays()
        res = self._fit(data)
        if self.learn_temperature:
            res = self._with_temperature(data, res) or res
        if res.usable and math.isfinite(self.cross_axis_max):
            res = self._state_unobservable(res)
        self.last = res
        return res

    def _state_unobservable(self, res: FitResult) -> FitResult:
        """Say what the fit cannot see: the frame rotation, with its bound (and what removes it)."""
        bound = unobservable_rotation_bound_deg(self.cross_axis_max, self.frame)
        what = (f"frame rotation (antisymmetric cross-axis) not observable by a turn: up to {bound:.2f} deg "
                f"(cross-axis <= {self.cross_axis_max * 100:g} %)")
        if bound > self.accuracy_deg:
            what += (f" > the configured accuracy {self.accuracy_deg:g} deg: calibration_reference at a "
                     "known angle (or a known 0/180 deg reversal) or a zero-set removes it, or use the "
                     "tumble")
        reason = f"{res.reason}; {what}" if res.reason else what
        return dataclasses.replace(res, reason=reason, unobservable_deg=bound)

    def _fit(self, data: np.ndarray) -> FitResult:
        pts = data[:, :2]
        temps = data[:, 2]
        t_mean = float(np.nanmean(temps)) if np.isfinite(temps).any() else math.nan
        n = pts.shape[0]
        cov = coverage_deg(np.arctan2(pts[:, 0], pts[:, 1]), self.sector_deg) if n else 0.0
        eye = np.eye(3)
        if n < MIN_POINTS or cov < 90.0:
            return FitResult(
                np.zeros(3),
                eye,
                "UNKNOWN",
                math.nan,
                n,
                cov,
                f"{n} points over {cov:.0f} deg: need {MIN_POINTS} over at least 90 deg",
                temperature_c=t_mean,
            )
        try:
            centre, shape = fit_ellipse(pts)
            m2 = correction_from_shape(shape, self.frame)
        except np.linalg.LinAlgError as exc:
            return FitResult(
                np.zeros(3), eye, "POOR", math.nan, n, cov, f"fit failed: {exc}", temperature_c=t_mean
            )
        radius = np.linalg.norm((pts - centre) @ m2.T, axis=1)
        resid_mg = float(np.sqrt(np.mean((radius - 1.0) ** 2)) * 1e3)
        bias = np.array([centre[0], centre[1], 0.0])
        m = np.eye(3)
        m[:2, :2] = m2
        quality, reason = self._grade(bias, m2, resid_mg, cov)
        return FitResult(bias, m, quality, resid_mg, n, cov, reason, temperature_c=t_mean)

    def _grade(self, bias: np.ndarray, m2: np.ndarray, resid_mg: float, cov: float) -> tuple[str, str]:
        # plausibility: the chip's offset is ~8 mg typical, sensitivity and cross-axis a few percent
        # (AN5551 Table 2); 10x that is a wrong fit (a moving device, a tilted plane), not a sensor
        if (
            np.any(np.abs(bias[:2]) > 0.1)
            or np.any(np.abs(np.diag(m2) - 1.0) > 0.2)
            or abs(m2[0, 1]) > 0.2
            or abs(m2[1, 0]) > 0.2
        ):
            return "POOR", "implausible result (offset > 100 mg or scale/cross-axis > 20 %)"
        good_resid = 3.0 * self.noise_g * 1e3 + 0.2  # 3 sigma of a window mean + 0.2 mg for nonlinearity
        if resid_mg > 5.0 * good_resid:
            return "POOR", f"residual {resid_mg:.3f} mg: points off the ellipse (motion, vibration?)"
        if cov < 180.0:
            return "POOR", f"only {cov:.0f} deg of the circle seen: need 180 deg for OK"
        if cov >= 300.0 and resid_mg <= good_resid:
            return "GOOD", ""
        if cov >= 300.0:
            return "OK", f"residual {resid_mg:.3f} mg: {good_resid:.3f} mg for GOOD"
        return "OK", f"{cov:.0f} deg seen: 300 deg for GOOD"

    def _with_temperature(self, data: np.ndarray, base: FitResult) -> FitResult | None:
        """Fit what the points show against temperature (issue 15: no compensation may make a device
        worse), or None when there is nothing to learn (one temperature bin, or too narrow a span).

        Per temperature bin with a usable turn of its own (>= 180 deg): its ellipse gives that bin's
        offset and scale. Offset drift: a line through every usable bin's offset. Sensitivity drift:
        per axis only from the bins whose turn saw that axis at both signs (+-0.5 g and beyond), at
        least two bins temperature_span_c apart; otherwise it is left out and the reason says so.
        Then every point is brought to the reference temperature with the learnt drift and one
        ellipse is fitted through all of them: its residual grades the result. Where the points do not
        lie on one ellipse and the bins cannot say why, the result is POOR with what the turn needs.
        """
        temps = data[:, 2]
        if data.shape[0] == 0 or not np.isfinite(temps).all():
            return None
        bins = np.floor(temps / self.temperature_bin_c).astype(int)
        if len(set(bins.tolist())) < 2:
            return None
        rows = []  # (mean temperature, offset (2,), scale (2,), points, both signs seen per axis)
        for b in sorted(set(bins.tolist())):
            sel = bins == b
            r = self._fit(data[sel])
            if r.usable:
                pts = data[sel, :2]
                both = tuple(bool((pts[:, i] > 0.5).any() and (pts[:, i] < -0.5).any()) for i in range(2))
                rows.append((r.temperature_c, r.bias_g[:2], np.diag(r.matrix)[:2], int(sel.sum()), both))
        t_lo, t_hi = float(temps.min()), float(temps.max())
        span = rows[-1][0] - rows[0][0] if rows else 0.0
        if len(rows) < 2 or span < self.temperature_span_c:
            if base.usable:
                return None  # one ellipse holds every point: the drift is below the noise
            if base.quality == "UNKNOWN":
                return None
            return dataclasses.replace(base, quality="POOR", reason=(
                f"{base.reason}; the points span {t_lo:.0f}..{t_hi:.0f} degC and do not lie on one "
                f"ellipse (offset/sensitivity drift), but only {len(rows)} temperature bin(s) have a turn "
                f"of their own: turn >= 180 deg in each of 2 bins >= {self.temperature_span_c:g} degC apart "
                "(both signs of each axis for the sensitivity drift)"))
        from gatewayd.calibration.temperature import linear_fit

        t0 = self.reference_temp_c
        kb, ks = np.zeros(3), np.zeros(3)
        notes = [f"offset drift from {len(rows)} temperature bins ({rows[0][0]:.0f}..{rows[-1][0]:.0f} degC)"]
        for i, axis in enumerate("xy"):
            t = np.array([r[0] for r in rows]) - t0
            w = np.array([r[3] for r in rows], dtype=float)
            kb[i] = linear_fit(t, np.array([r[1][i] for r in rows]), w)[1]
            seen = [r for r in rows if r[4][i]]
            if len(seen) >= 2 and seen[-1][0] - seen[0][0] >= self.temperature_span_c:
                ts = np.array([r[0] for r in seen]) - t0
                inv = linear_fit(ts, 1.0 / np.array([r[2][i] for r in seen]),
                                 np.array([r[3] for r in seen], dtype=float))
                ks[i] = inv[1] / inv[0]  # M(T) = M / (1 + ks (T - T0)): the inverse scale's slope
            else:
                notes.append(f"{axis} sensitivity drift not learnt: the turn saw both signs of {axis} in "
                             f"{len(seen)} bin(s), needs 2 bins >= {self.temperature_span_c:g} degC apart")
        learnt = [axis for i, axis in enumerate("xy") if ks[i] != 0.0]
        if learnt:
            notes.append(f"{', '.join(learnt)} sensitivity drift learnt")
        dt = (temps - t0)[:, None]
        at_t0 = data.copy()
        at_t0[:, :2] = (data[:, :2] - kb[:2] * dt) / (1.0 + ks[:2] * dt)
        at_t0[:, 2] = t0
        res = self._fit(at_t0)
        if base.usable and not res.residual_mg < base.residual_mg:
            return None  # the drift model does not bring the points closer: do not apply it
        if res.usable:
            reason = "; ".join(([res.reason] if res.reason else []) + notes)
        else:  # refused: say what the turn did not show, before the symptom
            symptom = f"the points do not lie on one ellipse after the learnt drift ({res.reason})"
            reason = "; ".join([symptom, *notes])
        return dataclasses.replace(res, reason=reason, temperature_c=t0, bias_tempco_g_per_c=kb,
                                   sensitivity_tempco_per_c=ks, points=base.points,
                                   coverage_deg=base.coverage_deg)

    def clear(self) -> None:
        self._bins.clear()
        self.last = None
