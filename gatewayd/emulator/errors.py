"""Sensor error models: what the sensing element adds to the true motion, per axis, with sources.

Every typical number lives once, in the sensor parameter files gatewayd/data/sensors/<chip>.toml
(read by `gatewayd.sensors.datasheet`, the one reader, into `SPECS` with where it comes from);
`ErrorModel.typical` draws a device from them (1 sigma = typical, AN5551 Table 2 footnote: "Typical
values are 1-sigma values"), `ErrorModel.ideal` keeps only the white noise, `ErrorModel.none`
nothing. Tests pin exact errors by keyword (``accel_bias_mg=(8, -8, 0)``, ``gyro_bias_dps=...``).

Accelerometer, per axis i, with ``dT = T - 25 degC`` and ``x = (I + X) f`` (X: cross-axis matrix):

    a_i = (1 + s_i + s'_i·dT + age·L_i) · (x_i + k_i·x_i^3 + q_i·x_i^2)
          + (b_i + b'_i·dT + age·B_i + walk_i(t)) + n_i

``k_i = nl_i / FSref^2`` makes the cubic deviate by ``nl_i · FSref`` at ``±FSref`` (AN5551 defines
nonlinearity as the largest deviation from constant sensitivity in % of full scale); ``q_i`` is the
vibration rectification (VRE): a 2nd-order term that turns vibration of RMS ``a`` into a DC shift
``q·a^2``. The gyro is the same without the polynomial terms. White noise ``n`` has the per-sample
sigma ``density · sqrt(1.6 · BW)``, ``BW = ODR/2`` (AN5551 eq. 13).

Every term of AN5551 Table 2 and §4 is drawn per device by `ErrorModel.typical`: offset b, offset
tempco b', sensitivity s, sensitivity tempco s', the changes over life B and L (applied in proportion
to ``age``: 0 = the device as calibrated, 1 = at the end of its life, so a test ages a calibrated
device by ``accel_age=1``), nonlinearity k, VRE q, the cross-axis matrix X (every off-diagonal
element drawn on its own: x seeing y and y seeing x are independent, so the matrix has a random
shape, not a symmetric one) and the noise density. Draws are clipped at a file's ``max`` where it
gives one (offset tempco, cross-axis).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gatewayd.sensors.datasheet import (  # noqa: F401  (re-exported: the file reader lives in datasheet)
    ACCEL_SPEC_FIELDS,
    EXTRA_SPEC_KEYS,
    GYRO_SPEC_FIELDS,
    NONLINEARITY_REFERENCE_FS_G,
    REFERENCE_TEMPERATURE_C,
    SensorFile,
    Spec,
    chip_file,
    has_gyro,
    load_sensor_file,
    packaged_sensors,
    parse_sensor_file,
)
from gatewayd.sensors.registers import CHIPS

NOISE_BANDWIDTH_FACTOR = 1.6  # AN5551 eq. 13: RMS noise = density * sqrt(1.6 * BW)

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


def _vec(name: str, v: Any) -> Vec3:
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _mat(name: str, v: Any) -> Mat3:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:  # a scalar: the same coupling between every pair of axes
        a = np.full((3, 3), float(a))
        np.fill_diagonal(a, 0.0)
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be a finite 3x3 matrix (or one number), got {v!r}")
    if np.any(np.diag(a) != 0.0):
        raise ValueError(f"{name}: the diagonal must be 0 (sensitivity error is separate), got {np.diag(a)}")
    return tuple(tuple(float(x) for x in row) for row in a)  # type: ignore[return-value]


ZERO3: Vec3 = (0.0, 0.0, 0.0)
ZERO33: Mat3 = (ZERO3, ZERO3, ZERO3)


@dataclass(frozen=True, slots=True)
class AccelErrors:
    """Accelerometer errors of one device, per axis (x, y, z). All zero = a perfect element."""

    noise_density_ug: Vec3 = ZERO3  # white noise, µg/√Hz
    bias_mg: Vec3 = ZERO3  # zero-g offset at the reference temperature
    bias_tempco_mg_per_c: Vec3 = ZERO3
    bias_rw_mg_per_rt_s: Vec3 = ZERO3  # random walk of the offset (not in AN5551: 0 by default)
    sensitivity_error: Vec3 = ZERO3  # fraction: 0.02 = reads 2 % high
    sensitivity_tempco_per_c: Vec3 = ZERO3  # fraction per °C
    cross_axis: Mat3 = ZERO33  # [i][j]: fraction of the input along j that axis i sees (i != j)
    nonlinearity: Vec3 = ZERO3  # signed fraction of nonlinearity_ref_fs_g at ±ref (cubic term)
    nonlinearity_ref_fs_g: float = NONLINEARITY_REFERENCE_FS_G
    vre_mg_per_g2: Vec3 = ZERO3  # DC shift per (g RMS)^2 of vibration (quadratic term)
    bias_life_mg: Vec3 = ZERO3  # offset change over life (AN5551 Table 2), applied times ``age``
    sensitivity_life: Vec3 = ZERO3  # sensitivity change over life (fraction), applied times ``age``
    age: float = 0.0  # fraction of the life elapsed since calibration: 0 = new, 1 = end of life
    reference_temp_c: float = REFERENCE_TEMPERATURE_C

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "cross_axis":
                object.__setattr__(self, f.name, _mat(f"accel_{f.name}", v))
            elif f.name in ("nonlinearity_ref_fs_g", "reference_temp_c", "age"):
                if not math.isfinite(v) or (f.name == "nonlinearity_ref_fs_g" and v <= 0) or (
                        f.name == "age" and v < 0):
                    raise ValueError(f"accel_{f.name}: invalid value {v!r}")
            else:
                object.__setattr__(self, f.name, _vec(f"accel_{f.name}", v))
        if any(d < 0 for d in self.noise_density_ug + self.bias_rw_mg_per_rt_s):
            raise ValueError("accel noise density and random walk must be >= 0")

    def apply(self, f_g: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
        """Deterministic errors on (N, 3) specific force in g (no noise, no random walk)."""
        dt = (np.asarray(temp_c, float) - self.reference_temp_c)[:, None]
        x = f_g + f_g @ np.asarray(self.cross_axis).T
        k = np.asarray(self.nonlinearity) / self.nonlinearity_ref_fs_g**2
        q = np.asarray(self.vre_mg_per_g2) * 1e-3
        if k.any() or q.any():
            x = x + k * x**3 + q * x**2
        gain = (1.0 + np.asarray(self.sensitivity_error) + self.age * np.asarray(self.sensitivity_life)
                + np.asarray(self.sensitivity_tempco_per_c) * dt)
        bias = np.asarray(self.bias_mg) + self.age * np.asarray(self.bias_life_mg)
        return gain * x + (bias + np.asarray(self.bias_tempco_mg_per_c) * dt) * 1e-3

    def noise_sigma_g(self, odr_hz: float) -> np.ndarray:
        """Per-sample white-noise sigma, g, at bandwidth ODR/2 (AN5551 eq. 13)."""
        return np.asarray(self.noise_density_ug) * 1e-6 * math.sqrt(NOISE_BANDWIDTH_FACTOR * odr_hz / 2.0)


@dataclass(frozen=True, slots=True)
class GyroErrors:
    """Gyroscope errors of one device, per axis (x, y, z). All zero = a perfect element (or no gyro)."""

    noise_density_mdps: Vec3 = ZERO3  # white noise, mdps/√Hz
    bias_dps: Vec3 = ZERO3  # zero-rate level at the reference temperature
    bias_tempco_dps_per_c: Vec3 = ZERO3
    bias_rw_dps_per_rt_s: Vec3 = ZERO3  # bias random walk
    sensitivity_error: Vec3 = ZERO3
    sensitivity_tempco_per_c: Vec3 = ZERO3
    cross_axis: Mat3 = ZERO33
    reference_temp_c: float = REFERENCE_TEMPERATURE_C

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "cross_axis":
                object.__setattr__(self, f.name, _mat(f"gyro_{f.name}", v))
            elif f.name == "reference_temp_c":
                if not math.isfinite(v):
                    raise ValueError(f"gyro_{f.name}: invalid value {v!r}")
            else:
                object.__setattr__(self, f.name, _vec(f"gyro_{f.name}", v))
        if any(d < 0 for d in self.noise_density_mdps + self.bias_rw_dps_per_rt_s):
            raise ValueError("gyro noise density and random walk must be >= 0")

    def apply(self, w_dps: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
        dt = (np.asarray(temp_c, float) - self.reference_temp_c)[:, None]
        x = w_dps + w_dps @ np.asarray(self.cross_axis).T
        gain = 1.0 + np.asarray(self.sensitivity_error) + np.asarray(self.sensitivity_tempco_per_c) * dt
        return gain * x + np.asarray(self.bias_dps) + np.asarray(self.bias_tempco_dps_per_c) * dt

    def noise_sigma_dps(self, odr_hz: float) -> np.ndarray:
        return np.asarray(self.noise_density_mdps) * 1e-3 * math.sqrt(NOISE_BANDWIDTH_FACTOR * odr_hz / 2.0)


# Typical (1-sigma) figures per chip, read from gatewayd/data/sensors/<chip>.toml (the one place they
# are defined). Key names are the `AccelErrors` / `GyroErrors` fields they feed.
SENSOR_FILES: dict[str, SensorFile] = {chip: chip_file(chip) for chip in CHIPS}
SPECS: dict[str, dict[str, Spec]] = {chip: sf.specs for chip, sf in SENSOR_FILES.items()}
# The offset tempco draws of `typical` are clipped at the datasheet maximum (AN5551 Fig. 10, IIS2ICLX).
BIAS_TEMPCO_MAX_MG_PER_C = {
    chip: (SPECS[chip]["accel.bias_tempco_mg_per_c"].maximum or math.inf) for chip in SPECS}


def spec_maximum(chip: str, key: str) -> float:
    """The file's ``max`` of ``key`` (inf when it gives none): where `ErrorModel.typical` clips its draws."""
    spec = SPECS[chip].get(key)
    return math.inf if spec is None or spec.maximum is None else spec.maximum


ACCEL_FIELDS = tuple(f.name for f in dataclasses.fields(AccelErrors))
GYRO_FIELDS = tuple(f.name for f in dataclasses.fields(GyroErrors))
# The parameter files' figure keys (datasheet.py) are these fields, without the per-file constants
# and the changes over life (datasheet.EXTRA_SPEC_KEYS) and the age that scales them.
_FILE_CONSTANTS = ("nonlinearity_ref_fs_g", "reference_temp_c", "age", "bias_life_mg", "sensitivity_life")
if not {f"accel.{f}" for f in ("bias_life_mg", "sensitivity_life")} <= EXTRA_SPEC_KEYS:
    raise ImportError("datasheet.EXTRA_SPEC_KEYS lacks the changes over life AccelErrors draws")
if (tuple(f for f in ACCEL_FIELDS if f not in _FILE_CONSTANTS) != ACCEL_SPEC_FIELDS
        or tuple(f for f in GYRO_FIELDS if f not in _FILE_CONSTANTS) != GYRO_SPEC_FIELDS):
    raise ImportError("datasheet.{ACCEL,GYRO}_SPEC_FIELDS differ from AccelErrors/GyroErrors")


def _check_chip(chip: str) -> None:
    if chip not in CHIPS:
        raise ValueError(f"unknown chip {chip!r} (known: {', '.join(CHIPS)})")


def _typ(chip: str, key: str) -> float:
    spec = SPECS[chip].get(key)
    return 0.0 if spec is None else spec.value


@dataclass(frozen=True, slots=True)
class ErrorModel:
    """The errors of one device: accelerometer and (ISM330DHCX) gyro."""

    chip: str
    accel: AccelErrors = AccelErrors()
    gyro: GyroErrors = GyroErrors()

    def __post_init__(self) -> None:
        _check_chip(self.chip)

    @property
    def has_gyro(self) -> bool:
        return has_gyro(self.chip)

    def replace(self, **overrides: Any) -> ErrorModel:
        """A copy with fields overridden by keyword: ``accel_<field>=...`` or ``gyro_<field>=...``."""
        acc: dict[str, Any] = {}
        gyr: dict[str, Any] = {}
        for key, value in overrides.items():
            if key.startswith("accel_") and key[6:] in ACCEL_FIELDS:
                acc[key[6:]] = value
            elif key.startswith("gyro_") and key[5:] in GYRO_FIELDS:
                gyr[key[5:]] = value
            else:
                raise ValueError(f"unknown error-model override {key!r} (use accel_<field> with fields "
                                 f"{', '.join(ACCEL_FIELDS)} or gyro_<field> with {', '.join(GYRO_FIELDS)})")
        if gyr and not self.has_gyro and any(np.any(np.asarray(v) != 0) for v in gyr.values()):
            raise ValueError(f"{self.chip} has no gyroscope: gyro overrides {sorted(gyr)} do not apply")
        return ErrorModel(self.chip, dataclasses.replace(self.accel, **acc),
                          dataclasses.replace(self.gyro, **gyr))

    @classmethod
    def none(cls, chip: str, **overrides: Any) -> ErrorModel:
        """A perfect element: no noise, no offset, nothing (then the overrides)."""
        _check_chip(chip)
        return cls(chip).replace(**overrides)

    @classmethod
    def ideal(cls, chip: str, **overrides: Any) -> ErrorModel:
        """White noise at the typical density only (quantisation comes from the chip model)."""
        _check_chip(chip)
        acc = AccelErrors(noise_density_ug=_typ(chip, "accel.noise_density_ug"))
        gyr = GyroErrors(noise_density_mdps=_typ(chip, "gyro.noise_density_mdps"))
        return cls(chip, acc, gyr).replace(**overrides)

    @classmethod
    def typical(cls, chip: str, seed: int = 1, **overrides: Any) -> ErrorModel:
        """A seeded draw of one device off the reel: each error ~ N(0, typical) per axis.

        Noise density and bias random walk are not drawn (they are the typical values); draws are
        clipped at the file's maximum where it gives one (offset tempco, cross-axis). The changes over
        life are drawn too but act only with ``accel_age`` > 0. The same (chip, seed) always gives
        the same device.
        """
        _check_chip(chip)
        rng = np.random.default_rng([int(seed), CHIPS.index(chip), 0x5EED_E770])

        def draw(key: str) -> np.ndarray:
            return rng.normal(0.0, _typ(chip, key), 3)

        def cross(key: str) -> np.ndarray:
            m = rng.normal(0.0, _typ(chip, key), (3, 3))
            np.fill_diagonal(m, 0.0)
            cap = spec_maximum(chip, key)
            return np.clip(m, -cap, cap)

        tc_max = BIAS_TEMPCO_MAX_MG_PER_C[chip]
        # drawn after every other term from their own generator, so adding them kept each earlier
        # seed's device as it was (offset, sensitivity, cross-axis, ... unchanged)
        life = np.random.default_rng([int(seed), CHIPS.index(chip), 0x11FE])
        acc = AccelErrors(
            noise_density_ug=_typ(chip, "accel.noise_density_ug"),
            bias_mg=draw("accel.bias_mg"),
            bias_tempco_mg_per_c=np.clip(draw("accel.bias_tempco_mg_per_c"), -tc_max, tc_max),
            sensitivity_error=draw("accel.sensitivity_error"),
            sensitivity_tempco_per_c=draw("accel.sensitivity_tempco_per_c"),
            cross_axis=cross("accel.cross_axis"),
            nonlinearity=draw("accel.nonlinearity"),
            vre_mg_per_g2=draw("accel.vre_mg_per_g2"),
            bias_life_mg=life.normal(0.0, _typ(chip, "accel.bias_life_mg"), 3),
            sensitivity_life=life.normal(0.0, _typ(chip, "accel.sensitivity_life"), 3),
            nonlinearity_ref_fs_g=SENSOR_FILES[chip].nonlinearity_reference_fs_g,
            reference_temp_c=SENSOR_FILES[chip].reference_temperature_c,
        )
        gyr = GyroErrors()
        if has_gyro(chip):
            gyr = GyroErrors(
                noise_density_mdps=_typ(chip, "gyro.noise_density_mdps"),
                bias_dps=draw("gyro.bias_dps"),
                bias_tempco_dps_per_c=draw("gyro.bias_tempco_dps_per_c"),
                bias_rw_dps_per_rt_s=_typ(chip, "gyro.bias_rw_dps_per_rt_s"),
                sensitivity_error=draw("gyro.sensitivity_error"),
                sensitivity_tempco_per_c=draw("gyro.sensitivity_tempco_per_c"),
                cross_axis=cross("gyro.cross_axis"),
            )
        return cls(chip, acc, gyr).replace(**overrides)

    @classmethod
    def from_name(cls, name: str, chip: str, seed: int = 1, **overrides: Any) -> ErrorModel:
        """``typical`` / ``ideal`` / ``none`` (the config's ``sensor.emulator.errors``)."""
        if name == "typical":
            return cls.typical(chip, seed, **overrides)
        if name == "ideal":
            return cls.ideal(chip, **overrides)
        if name == "none":
            return cls.none(chip, **overrides)
        raise ValueError(f"sensor.emulator.errors: unknown error model {name!r} (typical, ideal, none)")


def spec_table_markdown(chips: Sequence[str] = CHIPS, specs: Mapping[str, Mapping[str, Spec]] = SPECS) -> str:
    """The error-model table of docs/emulator.md, rendered from `SPECS` (a test keeps the doc current)."""
    lines = ["| chip | parameter | typical (1σ) | unit | source |", "|---|---|---|---|---|"]
    for chip in chips:
        for key, s in specs[chip].items():
            src = s.source + (" **(inferred)**" if s.inferred else "")
            lines.append(f"| {chip} | `{key}` | {s.value:g} | {s.unit} | {src} |")
    return "\n".join(lines) + "\n"
