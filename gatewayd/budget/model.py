"""The AN5551 error budget (sections 4 and 6, Tables 1 and 2) for any part and configuration.

One row per error source. Each row applies the source at its typical (1-sigma) figure the way the
note does (stated per row in ``method``) and gives the tilt error two ways:

- **analytic**: the reading error in closed form (e.g. ``s * X`` for a sensitivity error ``s``) put
  through the exact tilt formula, or (noise) eq. 13 + eq. 10 + the Figure 4 gain;
- **Monte Carlo**: devices drawn with that source ~ N(0, typical) (stratified normal quantiles), each
  an `AccelErrors` of the emulator's error model applied to the true specific force at the pose and
  temperature, then the estimator's own formula (`gatewayd.estimators.an5551`); the RMS over devices.

For an error linear in the source the two agree exactly (RMS of ``c z sigma`` is ``c sigma``); where
they do not (asin near 90 degrees, clipping, sampling) the row says why. The tilt angle is phi in the
plane of two axes, X = sin(phi), Y = cos(phi) (the note's Figure 2/13/14 set-up): ``atan`` =
atan2(X, Y) ("using 2 axes"), ``asin`` = asin(X) (single axis). Rows are maximised over the usable
angles (0-90 degrees within the full scale) unless an angle is given.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gatewayd.calibration.runtime2d import (
    DEFAULT_ACCURACY_DEG,
    unobservable_rotation_bound_deg,
    unobservable_rotation_typical_deg,
)
from gatewayd.emulator.errors import AccelErrors
from gatewayd.estimators import an5551
from gatewayd.sensors import registers as regs
from gatewayd.sensors.datasheet import SensorFile, load_sensor_file

FORMULAS = ("atan", "asin")
CALIBRATIONS = ("none", "tumble", "runtime")
# A reading within FS / 1.05 leaves 5 % for sensitivity and offset errors before the axis saturates.
FULL_SCALE_HEADROOM = 1.05
AGREEMENT = 0.10  # the acceptance: Monte Carlo within 10 % of the analytic value
VRE_CONDITION_G_RMS = 2.5  # AN5551 Table 2: "VRE at 50 Hz, 2.5 g RMS"
FINE_STEP_DEG = 0.1  # analytic grid
MC_STEP_DEG = 2.5  # Monte Carlo grid (plus every analytic worst angle)
NOISE_DRAW_BUDGET = 8_000_000  # normals per noise Monte Carlo: keeps the default run about a second
VRE_PHASES = 8  # vibration phases averaged per device: exact for the quadratic term (>= 3 suffice)

# Which calibration removes which row. tumble: a multi-position calibration at one temperature
# (MotionAC2's 4-point tumble) fits offset, sensitivity and the cross-axis matrix once; later drift
# (life, temperature) stays. runtime: continuous offset and scale-factor tracking (MotionAC2 runtime,
# AN5551 section 4.2: "correct any drift due to temperature or aging"): offsets and sensitivities with
# their drifts, not the cross-axis terms. Both modelled as complete (their own residual depends on
# the poses and averaging used, which a budget does not know); nothing removes noise, nonlinearity, VRE.
REMOVED_BY: dict[str, tuple[str, ...]] = {
    "sensitivity": ("tumble", "runtime"),
    "sensitivity_life": ("runtime",),
    "sensitivity_temperature": ("runtime",),
    "offset": ("tumble", "runtime"),
    "offset_life": ("runtime",),
    "offset_temperature": ("runtime",),
    "noise": (),
    "nonlinearity": (),
    "cross_axis": ("tumble",),
    "vre": (),
}


@dataclass(frozen=True, slots=True)
class BudgetSettings:
    """A configuration to budget. None = the part's default (see `resolve`)."""

    odr_hz: float = 52.0  # the gateway's default ODR (config sensor.odr_hz)
    full_scale_g: float | None = None  # None: the smallest full scale >= 1.05 g
    average: int = 1  # moving-average window (AN5551 eq. 10)
    temperature_range_c: tuple[float, float] | None = None  # None: the part's operating range
    angle_deg: float | None = None  # None: worst over the usable angles
    formula: str = "atan"
    calibrated: str = "none"
    vibration_g_rms: float = VRE_CONDITION_G_RMS
    samples: int = 400  # Monte Carlo devices per row
    seed: int = 1
    # the configured accuracy ([calibration.runtime] accuracy_deg): above it the runtime entry proposes
    # a reference / zero-set / tumble, as the runtime fit itself does
    accuracy_deg: float = DEFAULT_ACCURACY_DEG


@dataclass(slots=True)
class Row:
    """One error source: its figure, the tilt error it causes (analytic and Monte Carlo)."""

    key: str
    label: str
    figure: float | None  # display value in ``unit`` (None: the part's file does not give it)
    unit: str
    inferred: bool = False
    source: str = ""
    reading_error_mg: float | None = None  # the 1-sigma reading error the source causes (mg)
    tilt_deg: float | None = None  # analytic
    mc_tilt_deg: float | None = None
    mc_se_deg: float | None = None  # standard error of the Monte Carlo RMS
    angle_deg: float | None = None  # where the analytic error is largest
    method: str = ""
    mc_method: str = ""
    removed_by: tuple[str, ...] = ()
    agree: bool | None = None
    difference: str = ""  # why the two columns differ by more than 10 %, when they do
    max_tilt_deg: float | None = None  # at the datasheet maximum, where the file gives one
    curve: np.ndarray | None = field(default=None, repr=False)  # analytic |error| on the fine grid
    mc_curve: np.ndarray | None = field(default=None, repr=False)  # Monte Carlo RMS on the MC grid

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key, "label": self.label, "figure": self.figure, "unit": self.unit,
            "inferred": self.inferred, "source": self.source, "reading_error_mg": _r(self.reading_error_mg),
            "tilt_deg": _r(self.tilt_deg), "mc_tilt_deg": _r(self.mc_tilt_deg),
            "mc_se_deg": _r(self.mc_se_deg),
            "angle_deg": self.angle_deg, "method": self.method, "mc_method": self.mc_method,
            "removed_by": list(self.removed_by), "agree": self.agree, "difference": self.difference,
            "max_tilt_deg": _r(self.max_tilt_deg),
        }


def _r(x: float | None) -> float | None:
    return None if x is None else float(f"{x:.6g}")


@dataclass(slots=True)
class Conditions:
    """The resolved configuration the rows were computed for."""

    full_scale_g: float
    lsb_g: float
    odr_hz: float
    bandwidth_hz: float
    average: int
    temperature_range_c: tuple[float, float]
    worst_temperature_c: float
    delta_t_c: float
    formula: str
    angles_deg: tuple[float, float] | float  # the usable range, or the one angle
    noise_rms_g: float  # per output (after averaging), incl. the LSB
    vibration_g_rms: float
    samples: int
    seed: int


@dataclass(slots=True)
class Budget:
    sensor: SensorFile
    settings: BudgetSettings
    conditions: Conditions
    rows: list[Row]
    combined: dict[str, dict[str, Any]]
    warnings: list[str]

    def row(self, key: str) -> Row:
        for r in self.rows:
            if r.key == key:
                return r
        raise KeyError(key)

    def to_json(self) -> dict[str, Any]:
        c = self.conditions
        return {
            "sensor": {"name": self.sensor.name, "file": self.sensor.path, "chip": self.sensor.chip,
                       "axes": self.sensor.axes},
            "conditions": {
                "formula": c.formula, "odr_hz": c.odr_hz, "bandwidth_hz": c.bandwidth_hz,
                "full_scale_g": c.full_scale_g, "lsb_mg": _r(c.lsb_g * 1e3), "average": c.average,
                "temperature_range_c": list(c.temperature_range_c),
                "worst_temperature_c": c.worst_temperature_c,
                "angle_deg": c.angles_deg if isinstance(c.angles_deg, float) else None,
                "angle_range_deg": list(c.angles_deg) if isinstance(c.angles_deg, tuple) else None,
                "noise_rms_mg": _r(c.noise_rms_g * 1e3), "vibration_g_rms": c.vibration_g_rms,
                "monte_carlo_samples": c.samples, "seed": c.seed,
                "calibrated": self.settings.calibrated,
            },
            "rows": [r.to_json() for r in self.rows],
            "combined": self.combined,
            "warnings": list(self.warnings),
        }


# --- the sources --------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class _Ctx:
    sensor: SensorFile
    formula: str
    delta_t: float
    worst_t: float
    noise_g: float  # per output sample after averaging
    per_sample_g: float  # per raw sample (eq. 13), before the LSB
    lsb_g: float
    average: int
    odr_hz: float
    vibration: float
    nl_ref_fs: float
    tref: float


def _tilt(formula: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if formula == "atan":
        return an5551.tilt_atan_deg(x, y)
    return an5551.tilt_asin_deg(x)


def _wrap(d: np.ndarray) -> np.ndarray:
    return (d + 180.0) % 360.0 - 180.0


def _deterministic_error(formula: str, phi: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    u, w = np.sin(np.radians(phi)), np.cos(np.radians(phi))
    return _wrap(_tilt(formula, u + dx, w + dy) - phi)


@dataclass(frozen=True, slots=True)
class _Source:
    key: str
    label: str
    spec: str
    kind: str  # gain | offset | cross | nonlinearity | vre | noise
    note_method: str  # how AN5551 applies it (the analytic column's placement)

    def magnitude(self, ctx: _Ctx, value: float) -> float:
        """The 1-sigma effect in model units: fraction (gain, cross, nonlinearity) or g (offsets)."""
        if self.key in ("sensitivity_temperature",):
            return value * ctx.delta_t
        if self.key == "offset_temperature":
            return value * ctx.delta_t * 1e-3
        if self.kind == "offset":
            return value * 1e-3
        if self.kind == "vre":
            return value * 1e-3 * ctx.vibration ** 2
        if self.kind == "noise":
            return ctx.noise_g
        return value


SOURCES: tuple[_Source, ...] = (
    _Source("sensitivity", "sensitivity error", "accel.sensitivity_error", "gain",
            "X reads (1 + s) X, Y ideal (AN5551 Fig. 13/14)"),
    _Source("sensitivity_life", "sensitivity change over life", "accel.sensitivity_life", "gain",
            "as sensitivity error"),
    _Source("sensitivity_temperature", "sensitivity change over temperature",
            "accel.sensitivity_tempco_per_c", "gain",
            "s = tempco x dT at the worst temperature, on X (AN5551 §6)"),
    _Source("offset", "zero-g offset", "accel.bias_mg", "offset",
            "total offset b in the worst direction (AN5551 Fig. 9: total bias)"),
    _Source("offset_life", "zero-g offset change over life", "accel.bias_life_mg", "offset",
            "as zero-g offset"),
    _Source("offset_temperature", "zero-g offset change over temperature", "accel.bias_tempco_mg_per_c",
            "offset", "b = tempco x dT at the worst temperature (AN5551 Fig. 10, §6)"),
    _Source("noise", "noise density", "accel.noise_density_ug", "noise",
            "RMS = density sqrt(1.6 ODR/2) (eq. 13) with LSB/sqrt(12), / sqrt(N) (eq. 10), on each axis"),
    _Source("nonlinearity", "nonlinearity", "accel.nonlinearity", "nonlinearity",
            "cubic on X, deviating by nl x FSref at +-FSref (emulator model; AN5551 §4.3: like sensitivity)"),
    _Source("cross_axis", "cross-axis sensitivity", "accel.cross_axis", "cross", "X sees c Y (AN5551 §4.4)"),
    _Source("vre", "vibration rectification (VRE)", "accel.vre_mg_per_g2", "vre",
            "DC shift q a^2 at vibration a g RMS, as an offset in the worst direction"),
)

_DISPLAY: dict[str, tuple[float, str]] = {  # spec unit -> (factor, display unit) per key
    "sensitivity": (100.0, "%"), "sensitivity_life": (100.0, "%"), "sensitivity_temperature": (100.0, "%/°C"),
    "offset": (1.0, "mg"), "offset_life": (1.0, "mg"), "offset_temperature": (1.0, "mg/°C"),
    "noise": (1.0, "µg/√Hz"), "nonlinearity": (100.0, "% FS"), "cross_axis": (100.0, "%"),
    "vre": (1.0, "mg/g²"),
}


def _analytic(src: _Source, ctx: _Ctx, e: float, phi: np.ndarray) -> tuple[np.ndarray, str]:
    """|tilt error| on the grid for the source at magnitude e, and the method in words."""
    f = ctx.formula
    u, w = np.sin(np.radians(phi)), np.cos(np.radians(phi))
    zero = np.zeros_like(phi)
    if src.kind == "noise":
        if f == "atan":  # the reading noise perpendicular to (X, Y) has the per-axis sigma: gain 1/|v| = 1
            return (np.degrees(e * an5551.angle_gain_atan(u, w) * math.pi / 180.0),
                    "sigma x atan gain 1/sqrt(X^2+Y^2) (Fig. 4)")
        return an5551.asin_error_deg(u, e), "asin(|X|) - asin(|X| - sigma) (Fig. 4, finite at 90 deg)"
    if src.kind == "offset" or src.kind == "vre":
        if f == "atan":  # the worst direction is perpendicular to gravity: a rotation by atan(b)
            return np.full_like(phi, math.degrees(math.atan(abs(e)))), "atan(b): b perpendicular to gravity"
        pairs = [(e + zero, zero), (-e + zero, zero)]
        how = "asin(X + b) - phi, b on X"
    elif src.kind == "gain":
        pairs = [(e * u, zero), (-e * u, zero)]
        how = ("formula((1 + s) X, Y) - phi, both signs" if f == "atan"
               else "asin((1 + s) X) - phi, both signs")
    elif src.kind == "cross":
        pairs = [(e * w, zero), (-e * w, zero)]
        how = "formula(X + c Y, Y) - phi, both signs"
    elif src.kind == "nonlinearity":
        k = e / ctx.nl_ref_fs ** 2
        pairs = [(k * u ** 3, zero), (-k * u ** 3, zero)]
        how = "formula(X + k X^3, Y) - phi, k = nl / FSref^2, both signs"
    else:
        raise AssertionError(src.kind)
    err = np.max([np.abs(_deterministic_error(f, phi, dx, dy)) for dx, dy in pairs], axis=0)
    return err, how


def _normal_quantiles(rng: np.random.Generator, n: int, cols: int) -> np.ndarray:
    """Stratified N(0, 1) draws (Latin hypercube): each column is the n quantiles at (i + U)/n, shuffled.

    The second moment of each column is within a few 1/n of 1, so a linear row's Monte Carlo is off
    by well under 10 % already at n = 100; the columns' order is independent.
    """
    from statistics import NormalDist

    inv = np.vectorize(NormalDist().inv_cdf)
    out = np.empty((n, cols))
    for c in range(cols):
        p = (np.arange(n) + rng.uniform(0.05, 0.95, n)) / n
        out[:, c] = rng.permutation(inv(p))
    return out


def _forces(phi: np.ndarray) -> np.ndarray:
    r = np.radians(phi)
    return np.stack([np.sin(r), np.cos(r), np.zeros_like(r)], axis=1)


def _device_kwargs(src: _Source, ctx: _Ctx, e: float, z: np.ndarray,
                   spec_max: float | None) -> dict[str, Any]:
    """`AccelErrors` fields for one device: the source at e * z (z: its N(0, 1) draws)."""
    if src.kind == "gain":
        if src.key == "sensitivity_temperature":
            return {"sensitivity_tempco_per_c": (e / ctx.delta_t * z[0], 0.0, 0.0)}
        return {"sensitivity_error": (e * z[0], 0.0, 0.0)}
    if src.kind == "offset":
        if src.key == "offset_temperature":
            tc = e / ctx.delta_t * 1e3 * z[:2]
            if spec_max is not None:  # as ErrorModel.typical: tempco draws clipped at the maximum
                tc = np.clip(tc, -spec_max, spec_max)
            return {"bias_tempco_mg_per_c": (tc[0], tc[1], 0.0)}
        return {"bias_mg": (e * 1e3 * z[0], e * 1e3 * z[1], 0.0)}
    if src.kind == "cross":
        return {"cross_axis": ((0.0, e * z[0], 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))}
    if src.kind == "nonlinearity":
        return {"nonlinearity": (e * z[0], 0.0, 0.0), "nonlinearity_ref_fs_g": ctx.nl_ref_fs}
    if src.kind == "vre":
        q = e / ctx.vibration ** 2 * 1e3 if ctx.vibration > 0 else 0.0
        return {"vre_mg_per_g2": (q * z[0], q * z[1], 0.0)}
    raise AssertionError(src.kind)


def _vre_readings(dev: AccelErrors, f: np.ndarray, temp: np.ndarray, a_rms: float) -> np.ndarray:
    """Mean reading under vibration of RMS a on X and on Y (a quarter period apart) minus the static
    reading, plus the true force: the DC shift the vibration alone causes."""
    th = 2.0 * math.pi * np.arange(VRE_PHASES) / VRE_PHASES
    amp = math.sqrt(2.0) * a_rms
    vib = np.stack([amp * np.sin(th), amp * np.cos(th), np.zeros_like(th)], axis=1)
    n = f.shape[0]
    ff = (f[:, None, :] + vib[None, :, :]).reshape(-1, 3)
    mean = dev.apply(ff, np.repeat(temp, VRE_PHASES)).reshape(n, VRE_PHASES, 3).mean(axis=1)
    return f + mean - dev.apply(f, temp)


def _rms_and_se(err: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RMS over axis 0 and its standard error (delta method: se(sqrt(m)) = se(m) / (2 sqrt(m)))."""
    sq = err * err
    m = sq.mean(axis=0)
    se_m = sq.std(axis=0, ddof=1) / math.sqrt(err.shape[0])
    rms = np.sqrt(m)
    with np.errstate(divide="ignore", invalid="ignore"):
        se = np.where(rms > 0, se_m / (2.0 * rms), 0.0)
    return rms, se


def _noise_draws(ctx: _Ctx, rng: np.random.Generator, n_dev: int, phi: np.ndarray) -> np.ndarray:
    """Averaged reading noise (n_dev, angles, 2) as the chip delivers it: white noise at the emulator's
    per-sample sigma (`AccelErrors.noise_sigma_g`, eq. 13), quantised to the LSB, averaged over N.
    Beyond the draw budget the mean of N samples is drawn directly (N(0, sigma^2 / N), eq. 10)."""
    n = ctx.average
    u = np.sin(np.radians(phi))
    w = np.cos(np.radians(phi))
    truth = np.stack([u, w], axis=-1)  # (angles, 2)
    sigma = ctx.per_sample_g
    if n_dev * phi.size * 2 * n <= NOISE_DRAW_BUDGET:
        raw = truth[None, None] + rng.normal(0.0, sigma, (n_dev, n, phi.size, 2))
        if ctx.lsb_g > 0:
            raw = np.round(raw / ctx.lsb_g) * ctx.lsb_g
        return raw.mean(axis=1)
    eff = math.sqrt(sigma ** 2 + ctx.lsb_g ** 2 / 12.0) / math.sqrt(n)
    return truth[None] + rng.normal(0.0, eff, (n_dev, phi.size, 2))


def _noise_device_count(ctx: _Ctx, angles: int, samples: int) -> int:
    per = angles * 2 * ctx.average
    return int(min(max(10 * samples, 200), max(200, NOISE_DRAW_BUDGET // per)))


# --- the budget ---------------------------------------------------------------------------------

def _lsb_g(sensor: SensorFile, fs: float) -> float:
    if sensor.chip is not None:
        for rng_g, mg in regs.ACCEL_FS[sensor.chip].values():
            if rng_g == fs:
                return mg * 1e-3
    return 2.0 * fs / 65536.0  # a 16-bit word over +-FS


def resolve(sensor: SensorFile, s: BudgetSettings) -> tuple[Conditions, np.ndarray, list[str]]:
    """Check the settings against the part; the conditions, the usable fine angle grid, warnings."""
    warnings: list[str] = []
    if s.formula not in FORMULAS:
        raise ValueError(f"formula {s.formula!r}: use one of {', '.join(FORMULAS)}")
    if s.formula == "atan" and sensor.axes < 2:
        raise ValueError(f"{sensor.path}: {sensor.name} has {sensor.axes} axis: atan needs 2 (use asin)")
    if s.calibrated not in CALIBRATIONS:
        raise ValueError(f"--calibrated {s.calibrated!r}: use one of {', '.join(CALIBRATIONS)}")
    if not (math.isfinite(s.odr_hz) and s.odr_hz > 0):
        raise ValueError(f"--odr {s.odr_hz!r}: must be a positive number of Hz")
    if sensor.chip is not None:
        odrs = regs.supported_odrs(sensor.chip)
        if not any(abs(o - s.odr_hz) < 1e-9 for o in odrs):
            near = min(odrs, key=lambda o: abs(o - s.odr_hz))
            warnings.append(f"{sensor.name} has no {s.odr_hz:g} Hz ODR (nearest {near:g} Hz); "
                            "computed as given")
    if s.average < 1:
        raise ValueError(f"--average {s.average!r}: must be >= 1")
    if s.samples < 50:
        raise ValueError(f"--samples {s.samples!r}: need >= 50 devices for a meaningful RMS")
    if not (math.isfinite(s.vibration_g_rms) and s.vibration_g_rms >= 0):
        raise ValueError(f"--vibration {s.vibration_g_rms!r}: must be >= 0 g RMS")
    if s.full_scale_g is None:
        fits = [f for f in sensor.full_scales_g if f >= FULL_SCALE_HEADROOM]
        fs = fits[0] if fits else sensor.full_scales_g[-1]
    else:
        fs = float(s.full_scale_g)
        if not any(abs(f - fs) < 1e-9 for f in sensor.full_scales_g):
            raise ValueError(f"--full-scale {fs:g} g: {sensor.name} has "
                             f"{', '.join(f'{f:g}' for f in sensor.full_scales_g)} g ({sensor.path})")
    lo, hi = s.temperature_range_c if s.temperature_range_c is not None else sensor.operating_temperature_c
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"--temperature-range {lo!r} {hi!r}: need LO <= HI in °C")
    olo, ohi = sensor.operating_temperature_c
    if lo < olo or hi > ohi:
        warnings.append(f"temperature range {lo:g}..{hi:g} °C exceeds {sensor.name}'s operating range "
                        f"{olo:g}..{ohi:g} °C")
    tref = sensor.reference_temperature_c
    worst_t = hi if abs(hi - tref) >= abs(lo - tref) else lo
    lsb = _lsb_g(sensor, fs)
    density = sensor.value("accel.noise_density_ug")
    bw = s.odr_hz / 2.0
    noise = an5551.noise_rms_g((density or 0.0) * 1e-6, bw, lsb) / math.sqrt(s.average)
    limit = fs / FULL_SCALE_HEADROOM
    if s.angle_deg is not None:
        a = float(s.angle_deg)
        if not (math.isfinite(a) and 0.0 <= a <= 90.0):
            raise ValueError(f"--angle {s.angle_deg!r}: must lie in 0..90 degrees")
        grid = np.array([a])
    else:
        grid = np.round(np.arange(0.0, 90.0 + FINE_STEP_DEG / 2, FINE_STEP_DEG), 6)
    r = np.radians(grid)
    ok = np.abs(np.sin(r)) <= limit + 1e-12
    if s.formula == "atan":
        ok &= np.abs(np.cos(r)) <= limit + 1e-12
    if not ok.any():
        what = f"at {grid[0]:g} deg" if grid.size == 1 else "at any angle"
        raise ValueError(f"full scale ±{fs:g} g cannot measure {what} with {s.formula} (readings must stay "
                         f"within FS/{FULL_SCALE_HEADROOM}); choose a larger --full-scale"
                         + (" or --formula asin for small angles" if s.formula == "atan" else ""))
    grid = grid[ok]
    if grid.size > 1 and (grid[0] > 0.0 or grid[-1] < 90.0):
        warnings.append(f"full scale ±{fs:g} g limits the angles to {grid[0]:g}..{grid[-1]:g} deg")
    angles: tuple[float, float] | float = float(grid[0]) if s.angle_deg is not None else (
        float(grid[0]), float(grid[-1]))
    cond = Conditions(fs, lsb, s.odr_hz, bw, s.average, (float(lo), float(hi)), float(worst_t),
                      float(worst_t - tref), s.formula, angles, noise, s.vibration_g_rms, s.samples, s.seed)
    return cond, grid, warnings


def compute_budget(sensor: SensorFile | str, settings: BudgetSettings | None = None) -> Budget:
    """The error budget of a part (a `SensorFile`, a packaged name or a TOML path) for a configuration."""
    sf = sensor if isinstance(sensor, SensorFile) else load_sensor_file(sensor)
    s = settings or BudgetSettings()
    cond, fine, warnings = resolve(sf, s)
    density = sf.value("accel.noise_density_ug") or 0.0
    per_sample = float(AccelErrors(noise_density_ug=density).noise_sigma_g(s.odr_hz)[0])
    ctx = _Ctx(sf, s.formula, cond.delta_t_c, cond.worst_temperature_c, cond.noise_rms_g, per_sample,
               cond.lsb_g, s.average, s.odr_hz, s.vibration_g_rms, sf.nonlinearity_reference_fs_g,
               sf.reference_temperature_c)
    rng = np.random.default_rng([int(s.seed), 0xB0D6E7])

    rows: list[Row] = []
    active: list[tuple[_Source, float, Row]] = []
    for src in SOURCES:
        spec = sf.specs.get(src.spec)
        factor, unit = _DISPLAY[src.key]
        row = Row(src.key, src.label, None, unit, removed_by=REMOVED_BY[src.key])
        if src.key == "vre" and spec is not None and s.vibration_g_rms == 0:
            row.figure, row.inferred, row.source = spec.value * factor, spec.inferred, spec.source
            row.method = "no vibration (--vibration 0)"
            row.tilt_deg = row.mc_tilt_deg = 0.0
            rows.append(row)
            continue
        if spec is None:
            row.method = f"not known for {sf.name} ({src.spec} not in {sf.path})"
            rows.append(row)
            continue
        row.figure, row.inferred, row.source = spec.value * factor, spec.inferred, spec.source
        e = src.magnitude(ctx, spec.value)
        curve, how = _analytic(src, ctx, e, fine)
        i = int(np.argmax(curve >= curve.max() * (1.0 - 1e-9)))  # the first angle of a flat maximum
        flat = fine.size > 1 and curve.max() - curve.min() <= 1e-6 * curve.max()
        row.curve, row.tilt_deg = curve, float(curve[i])
        row.angle_deg = None if flat else float(fine[i])  # None: the same at every angle
        row.reading_error_mg = abs(e) * 1e3 if src.kind in ("offset", "vre", "noise") else None
        where = (f"at {fine[0]:g} deg" if fine.size == 1 else "worst over the angles")
        row.method = f"{src.note_method}; {how}; {where}"
        if src.key in ("sensitivity_temperature", "offset_temperature"):
            row.method += f" (dT = {cond.delta_t_c:+g} °C at {cond.worst_temperature_c:g} °C)"
        if src.key == "vre":
            row.method += f" (a = {s.vibration_g_rms:g} g RMS: {e * 1e3:.3g} mg)"
        if spec.maximum is not None:
            row.max_tilt_deg = float(np.max(_analytic(src, ctx, e * spec.maximum / spec.value, fine)[0]))
        rows.append(row)
        active.append((src, e, row))

    # Monte Carlo grid: coarse, plus every row's worst angle
    if fine.size == 1:
        mc_grid = fine.copy()
    else:
        coarse = np.arange(0.0, 90.0 + 1e-9, MC_STEP_DEG)
        coarse = coarse[(coarse >= fine[0]) & (coarse <= fine[-1])]
        worst = [r.angle_deg for _, _, r in active if r.angle_deg is not None]
        mc_grid = np.unique(np.concatenate([coarse, worst, fine[[0, -1]]]))
    f_true = _forces(mc_grid)
    temp = np.full(mc_grid.size, cond.worst_temperature_c)
    specs_max = {src.key: sf.specs[src.spec].maximum for src, _, _ in active}

    def run_devices(srcs: Sequence[tuple[_Source, float]], n: int, with_noise: bool) -> np.ndarray:
        """Tilt errors (n, angles) of n devices carrying every source in srcs (and noise)."""
        z = _normal_quantiles(rng, n, 2 * max(1, len(srcs)))
        out = np.empty((n, mc_grid.size))
        noise = _noise_draws(ctx, rng, n, mc_grid) - f_true[None, :, :2] if with_noise else None
        det = [(src, e) for src, e in srcs if src.kind != "noise"]
        vre = [(j, src, e) for j, (src, e) in enumerate(det) if src.kind == "vre"]
        for i in range(n):
            kw: dict[str, Any] = {}
            for j, (src, e) in enumerate(det):
                if src.kind == "vre":
                    continue
                zs = z[i, 2 * j:2 * j + 2]
                for name, val in _device_kwargs(src, ctx, e, zs, specs_max[src.key]).items():
                    kw[name] = _add(kw.get(name), val)
            read = AccelErrors(reference_temp_c=ctx.tref, **kw).apply(f_true, temp)
            for jv, srcv, ev in vre:  # the rectified DC shift of a device carrying only its VRE term
                dv = AccelErrors(reference_temp_c=ctx.tref,
                                 **_device_kwargs(srcv, ctx, ev, z[i, 2 * jv:2 * jv + 2], None))
                read = read + _vre_readings(dv, f_true, temp, ctx.vibration) - f_true
            x, y = read[:, 0], read[:, 1]
            if noise is not None:
                x, y = x + noise[i, :, 0], y + noise[i, :, 1]
            out[i] = _wrap(_tilt(s.formula, x, y) - mc_grid)
        return out

    for src, e, row in active:
        if src.kind == "noise":
            nd = _noise_device_count(ctx, mc_grid.size, s.samples)
            noisy = _noise_draws(ctx, rng, nd, mc_grid)
            err = _wrap(_tilt(s.formula, noisy[..., 0], noisy[..., 1]) - mc_grid)
            rms, se = _rms_and_se(err)
            row.mc_method = (f"{nd} noise draws per angle: per-sample sigma {ctx.per_sample_g * 1e6:.3g} µg "
                             f"(AccelErrors.noise_sigma_g), quantised to {cond.lsb_g * 1e3:.3g} mg, averaged "
                             f"over {s.average}; RMS tilt error")
        else:
            err = run_devices([(src, e)], s.samples, with_noise=False)
            rms, se = _rms_and_se(err)
            row.mc_method = f"{s.samples} devices with the source ~ N(0, typical) through AccelErrors; RMS"
        j = int(np.argmax(rms))
        row.mc_curve, row.mc_tilt_deg, row.mc_se_deg = rms, float(rms[j]), float(se[j])
        _judge(row, src, ctx, e, fine)

    combined: dict[str, dict[str, Any]] = {}
    for cal in CALIBRATIONS:
        kept = [(src, e, r) for src, e, r in active if cal not in r.removed_by]
        removed = [r.key for r in rows if cal in r.removed_by and r.tilt_deg is not None]
        entry: dict[str, Any] = {"rows": [r.key for _, _, r in kept], "removed": removed}
        if not kept:
            entry.update(worst_case_deg=0.0, rss_deg=0.0, worst_case_mc_deg=0.0, rss_mc_deg=0.0)
            combined[cal] = entry
            continue
        curves = np.array([r.curve for _, _, r in kept])
        mc_curves = np.array([r.mc_curve for _, _, r in kept])
        err = run_devices([(src, e) for src, e, _ in kept], s.samples,
                          with_noise=any(src.kind == "noise" for src, _, _ in kept))
        rms, se = _rms_and_se(err)
        j = int(np.argmax(rms))
        entry.update(
            worst_case_deg=_r(float(curves.sum(axis=0).max())),
            rss_deg=_r(float(np.sqrt((curves ** 2).sum(axis=0)).max())),
            worst_case_mc_deg=_r(float(mc_curves.sum(axis=0).max())),
            rss_mc_deg=_r(float(rms[j])), rss_mc_se_deg=_r(float(se[j])),
            method="worst case: the rows' errors added at each angle, the largest sum; RSS: their root-sum-"
                   "square at each angle, the largest (analytic) / the RMS of devices carrying every row's "
                   "source at once, independently drawn, the largest over angles (Monte Carlo)")
        combined[cal] = entry
    cross = sf.specs.get("accel.cross_axis")
    if cross is not None and "runtime" in combined and sf.axes == 2:
        # what the 2-axis runtime fit cannot see (the frame rotation): the same numbers its fit states
        cmax = cross.maximum if cross.maximum is not None else 3.0 * cross.value
        typ, bound = unobservable_rotation_typical_deg(cross.value), unobservable_rotation_bound_deg(cmax)
        text = ("the cross-axis row is kept after runtime calibration: a turn cannot see the frame rotation "
                f"(y seeing x, triangular frame), atan(cross-axis) = {typ:.3g} deg at 1 sigma, at most "
                f"{bound:.3g} deg (max {cmax * 100:g} % + allowance)")
        needed = bound > s.accuracy_deg
        text += (f" > the configured accuracy {s.accuracy_deg:g} deg: calibration_reference at a known angle "
                 "(or a known 0/180 deg reversal), a zero-set or the tumble removes it" if needed else
                 f" <= the configured accuracy {s.accuracy_deg:g} deg")
        combined["runtime"].update(unobservable_deg=_r(typ), unobservable_bound_deg=_r(bound),
                                   accuracy_deg=s.accuracy_deg, reference_needed=needed, unobservable=text)
    return Budget(sf, s, cond, rows, combined, warnings)


def _add(a: Any, b: Any) -> Any:
    if a is None:
        return b
    return (np.asarray(a, float) + np.asarray(b, float)).tolist()


def _judge(row: Row, src: _Source, ctx: _Ctx, e: float, fine: np.ndarray) -> None:
    """Compare the columns; when they differ by more than 10 %, say why."""
    assert row.tilt_deg is not None and row.mc_tilt_deg is not None
    an, mc = row.tilt_deg, row.mc_tilt_deg
    row.agree = bool(abs(mc - an) <= AGREEMENT * max(an, 1e-15))
    if row.agree:
        return
    # a linear error scales with the source: check the analytic at half and at the full magnitude
    half = float(np.max(_analytic(src, ctx, e / 2.0, fine)[0]))
    nonlinear = abs(2.0 * half - an) > 0.05 * an
    if src.kind == "noise" and ctx.formula == "asin":
        nonlinear = True
    if nonlinear:
        row.difference = ("the error is not proportional to the source here (asin near 90 deg, or the "
                          "reading clipped at 1 g): the RMS over devices is not the error at 1 sigma")
    else:
        row.difference = (f"Monte Carlo sampling: {mc:.4g} ± {row.mc_se_deg or 0:.2g} deg (1 SE) from "
                          f"{row.mc_method.split(' ')[0]} draws; raise --samples")


ROW_KEYS: tuple[str, ...] = tuple(src.key for src in SOURCES)
Formatter = Callable[[float], str]
