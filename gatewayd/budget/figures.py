"""AN5551's quantitative claims recomputed: the data behind docs/an5551.md, its PNGs and their tests.

Each function returns the curve(s) a figure shows (numpy arrays) and the numbers the note states
about it. Deterministic figures use the closed-form reading errors and the estimator's formulas
(`gatewayd.estimators.an5551`); the noise figures and Figure 15 draw samples (seeded).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from gatewayd.estimators import an5551

DEG = np.linspace(0.0, 90.0, 901)


def _err(x: np.ndarray, y: np.ndarray, phi: np.ndarray) -> np.ndarray:
    return an5551.tilt_atan_deg(x, y) - phi


def eq13_noise_ug(density_ug: float = 15.0, odr_hz: float = 50.0) -> float:
    """Eq. 13: RMS noise at BW = ODR/2 (note: ~95 µg for 15 µg/√Hz at 50 Hz)."""
    return an5551.noise_rms_g(density_ug * 1e-6, odr_hz / 2.0) * 1e6


def fig4_sensitivity() -> dict[str, np.ndarray]:
    """Figure 4: |d reading / d phi| in mg per degree for asin (X = sin), acos (Y = cos), atan."""
    return {"deg": DEG, "asin": an5551.reading_sensitivity_asin(DEG) * 1e3,
            "acos": an5551.reading_sensitivity_acos(DEG) * 1e3,
            "atan": an5551.reading_sensitivity_atan(DEG) * 1e3}


def resolution_deg_per_mg_at_0() -> float:
    """Section 6: "1 mg resolution allows measuring tilt angle with 0.05 degree resolution near zero"."""
    return float(an5551.angle_gain_asin(0.0)) * 1e-3


def fig6_noise_vs_angle(sigma_g: float = 1e-3, n: int = 4000, seed: int = 6) -> dict[str, np.ndarray]:
    """Figure 6: single-axis (asin) tilt error under constant noise, by angle: RMS of n draws."""
    rng = np.random.default_rng(seed)
    deg = np.linspace(0.0, 90.0, 19)
    noise = rng.normal(0.0, sigma_g, (n, 1))
    est = an5551.tilt_asin_deg(np.sin(np.radians(deg))[None, :] + noise)
    rms = np.sqrt(np.mean((est - deg) ** 2, axis=0))
    return {"deg": deg, "rms_deg": rms, "linear_deg": np.degrees(sigma_g / np.cos(np.radians(deg)))}


def fig7_noise_level(angle_deg: float = 30.0, n: int = 4000, seed: int = 7) -> dict[str, np.ndarray]:
    """Figure 7: mean |tilt error| (atan, 2 axes) against the white-noise level at a constant angle."""
    rng = np.random.default_rng(seed)
    sig = np.linspace(0.1e-3, 5e-3, 25)
    z = rng.normal(0.0, 1.0, (n, 2))
    u, w = math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg))
    est = an5551.tilt_atan_deg(u + z[:, :1] * sig, w + z[:, 1:] * sig)
    return {"sigma_mg": sig * 1e3, "mean_abs_deg": np.mean(np.abs(est - angle_deg), axis=0)}


def eq10_averaging(sigma: float = 1.0, n_values: tuple[int, ...] = (1, 4, 16, 64), draws: int = 20000,
                   seed: int = 10) -> dict[str, np.ndarray]:
    """Eq. 10: the mean of n samples has variance sigma^2 / n (standard deviation sigma / sqrt(n))."""
    rng = np.random.default_rng(seed)
    std = np.array([rng.normal(0.0, sigma, (draws, n)).mean(axis=1).std() for n in n_values])
    return {"n": np.array(n_values), "std": std}


def fig8_offset(offset_g: float = 0.05) -> dict[str, Any]:
    """Figure 8: tilt error (atan) with a 50 mg offset on X, on Y, on both, over the figure's 0..90 deg.

    Like with like: ``max_single`` and ``max_both`` are over 0..90 deg (the note's "around 2.75" is
    the both-axes curve there: 2.726 deg); ``max_both_full_circle`` is the same offset over a full
    turn (4.05 deg at 135/315 deg, where the 70.7 mg total offset is perpendicular to gravity)."""
    u, w = np.sin(np.radians(DEG)), np.cos(np.radians(DEG))
    x, y, both = _err(u + offset_g, w, DEG), _err(u, w + offset_g, DEG), _err(u + offset_g, w + offset_g, DEG)
    full = np.linspace(0.0, 360.0, 3601)
    uf, wf = np.sin(np.radians(full)), np.cos(np.radians(full))
    both_full = (_err(uf + offset_g, wf + offset_g, full) + 180.0) % 360.0 - 180.0
    return {"deg": DEG, "x": x, "y": y, "both": both,
            "max_single": float(max(np.abs(x).max(), np.abs(y).max())),
            "max_both": float(np.abs(both).max()),
            "max_both_full_circle": float(np.abs(both_full).max())}


def fig9_total_bias(angle_deg: float = 30.0) -> dict[str, np.ndarray]:
    """Figure 9: the largest atan error at 30° over the bias direction, total bias 1-100 mg."""
    b = np.linspace(1e-3, 0.1, 100)
    dirs = np.radians(np.linspace(0.0, 360.0, 721))
    u, w = math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg))
    err = _err(u + b[:, None] * np.cos(dirs), w + b[:, None] * np.sin(dirs), angle_deg)
    return {"bias_mg": b * 1e3, "max_deg": np.abs(err).max(axis=1)}


def fig10_offset_temperature(tempco_max_mg_per_c: float = 0.075, t_lo: float = -40.0, t_hi: float = 105.0,
                             tref: float = 25.0) -> dict[str, Any]:
    """Figure 10: offset change over -40..105 °C at the 0.075 mg/°C maximum and the tilt error it causes
    (worst direction: atan(b))."""
    t = np.linspace(t_lo, t_hi, 146)
    bias = tempco_max_mg_per_c * (t - tref)
    return {"temp_c": t, "bias_mg": bias, "tilt_deg": np.degrees(np.arctan(bias * 1e-3)),
            "max_bias_mg": float(np.abs(bias).max()), "max_tilt_deg": float(np.degrees(np.arctan(
                np.abs(bias).max() * 1e-3)))}


def single_axis_sensitivity(s: float) -> dict[str, Any]:
    """Figure 13 (and section 6): asin((1 + s) sin phi) - phi, single axis, readings clipped at 1 g."""
    u = np.sin(np.radians(DEG))
    err = an5551.tilt_asin_deg((1.0 + s) * u) - DEG
    return {"deg": DEG, "err": err, "max_abs": float(np.abs(err).max()), "at_90": float(err[-1]),
            "mean_abs": float(np.abs(err).mean())}


def fig14_two_axis_sensitivity(s: float = 0.02) -> dict[str, Any]:
    """Figure 14: atan2((1 + s) X, Y) - phi, 2 % on X, Y ideal; exact maximum asin(s / (2 + s))."""
    u, w = np.sin(np.radians(DEG)), np.cos(np.radians(DEG))
    err = _err((1.0 + s) * u, w, DEG)
    return {"deg": DEG, "err": err, "max_abs": float(np.abs(err).max()),
            "closed_form": math.degrees(math.asin(s / (2.0 + s)))}


def fig15_gyro_integration(duration_s: float = 60.0, odr_hz: float = 104.0, runs: int = 48) -> dict[str, Any]:
    """Figure 15: angle from integrating the emulated ISM330DHCX gyro (white noise only) at rest.

    Each run is the emulator's analog source (`SensorPhysics`, `ErrorModel.ideal`) with its own seed;
    the angle is the running sum of rate / ODR. Its spread grows as sqrt(t): sigma(t) =
    sigma_sample sqrt(t / ODR) = density sqrt(0.8 t) with eq. 13's per-sample sigma.
    """
    from gatewayd.emulator.errors import ErrorModel
    from gatewayd.emulator.physics import SensorPhysics
    from gatewayd.emulator.scenarios import FixedPose

    t = np.arange(1, int(duration_s * odr_hz) + 1) / odr_hz
    model = ErrorModel.ideal("ism330dhcx")
    angles = np.empty((runs, t.size))
    for k in range(runs):
        phys = SensorPhysics(FixedPose(0.0, 0.0), model, seed=1000 + k, oversample=1, lookahead_s=0.0)
        angles[k] = np.cumsum(phys.sample(t, odr_hz).gyro_dps[:, 0]) / odr_hz
    sigma_sample = float(model.gyro.noise_sigma_dps(odr_hz)[0])
    return {"t_s": t, "runs_deg": angles, "std_deg": angles.std(axis=0),
            "predicted_deg": sigma_sample * np.sqrt(t / odr_hz),
            "density_dps": model.gyro.noise_density_mdps[0] * 1e-3}
