"""AN5551's figures and numbers, recomputed (gatewayd.budget.figures), each against the note's value
with the tolerance its precision allows. docs/an5551.md lists them with the explanations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.budget import figures as f


def test_eq13_noise_at_50hz() -> None:
    # "expected noise is around 95 µg": 15 sqrt(1.6 x 25) = 94.87; the note gives 2 digits -> +-1 %.
    assert f.eq13_noise_ug() == pytest.approx(95.0, rel=0.01)


def test_fig4_sensitivity_shapes() -> None:
    d = f.fig4_sensitivity()
    one_deg_mg = math.pi / 180.0 * 1e3  # 17.45 mg per degree: the slope of sin at 0
    # exact identities, to rounding: asin most sensitive at 0, acos at 90, atan constant
    assert d["asin"][0] == pytest.approx(one_deg_mg) and d["asin"][-1] == pytest.approx(0.0, abs=1e-12)
    assert d["acos"][0] == pytest.approx(0.0, abs=1e-12) and d["acos"][-1] == pytest.approx(one_deg_mg)
    assert np.ptp(d["atan"]) == 0.0 and d["atan"][0] == pytest.approx(one_deg_mg)
    assert np.all(np.diff(d["asin"]) <= 0) and np.all(np.diff(d["acos"]) >= 0)


def test_section6_resolution_near_zero() -> None:
    # "1 mg resolution allows ... 0.05 degree resolution near zero": 1 mg / 17.45 mg/deg = 0.0573 deg.
    # The note's 0.05 is 13 % low (truncated); we allow 15 % to pin that difference and no more.
    assert f.resolution_deg_per_mg_at_0() == pytest.approx(0.05, rel=0.15)
    assert f.resolution_deg_per_mg_at_0() == pytest.approx(0.0573, rel=1e-3)


def test_fig6_noise_error_grows_towards_90() -> None:
    d = f.fig6_noise_vs_angle()
    # below 60 deg the error is the linear sigma / cos(phi) (4000 draws: RMS within 3 x 1.1 % of it)
    low = d["deg"] <= 60
    np.testing.assert_allclose(d["rms_deg"][low], d["linear_deg"][low], rtol=0.035)
    # and it grows towards 90 deg, where asin's slope vanishes (Fig. 4): at 90 more than 20x the level value
    assert np.all(np.diff(d["rms_deg"]) > 0) and d["rms_deg"][-1] > 20 * d["rms_deg"][0]


def test_fig7_error_proportional_to_noise() -> None:
    d = f.fig7_noise_level()
    # mean |error| = sqrt(2/pi) sigma / g (rad) for the perpendicular noise; same draws for every level,
    # so the ratio is constant to the linearisation (< 1 % up to 5 mg)
    ratio = d["mean_abs_deg"] / d["sigma_mg"]
    np.testing.assert_allclose(ratio, ratio[0], rtol=0.01)
    assert ratio[0] == pytest.approx(math.sqrt(2 / math.pi) * math.degrees(1e-3), rel=0.03)  # 4000 draws


def test_eq10_averaging_sqrt_n() -> None:
    d = f.eq10_averaging()
    # the standard deviation falls as 1/sqrt(n) (the note's "by a factor of n" is the variance);
    # 20000 draws: the sample std is within 3 x 0.5 % of it
    np.testing.assert_allclose(d["std"], 1.0 / np.sqrt(d["n"]), rtol=0.015)


def test_fig8_offset_50mg() -> None:
    d = f.fig8_offset()
    # like with like, all over the figure's 0..90 deg: one axis atan(0.05) = 2.862 deg at 0 deg; both
    # axes (+50, +50 mg) 2.726 deg, the note's "around 2.75" (1 %)
    assert d["max_single"] == pytest.approx(math.degrees(math.atan(0.05)), rel=1e-6)
    assert d["max_both"] == pytest.approx(2.726, abs=0.001)
    assert d["max_both"] == pytest.approx(2.75, rel=0.01)
    # the same both-axes offset over a full turn: the 70.7 mg total perpendicular to gravity at 135/315
    # deg gives 4.05 deg; it is not the figure's range
    assert d["max_both_full_circle"] == pytest.approx(math.degrees(math.asin(0.05 * math.sqrt(2))), rel=1e-3)


def test_fig9_linear_in_total_bias() -> None:
    d = f.fig9_total_bias()
    slope = np.polyfit(d["bias_mg"], d["max_deg"], 1)[0]
    # exactly asin(b): linear to 0.2 % up to 100 mg, slope 1 mg = 0.0573 deg
    np.testing.assert_allclose(d["max_deg"], slope * d["bias_mg"], rtol=0.003)
    assert slope == pytest.approx(math.degrees(1e-3), rel=0.003)


def test_fig10_offset_over_temperature() -> None:
    d = f.fig10_offset_temperature()
    # 0.075 mg/°C x 80 °C = 6 mg ("around ±6 mg"), atan(6 mg) = 0.344 deg ("±0.34", 2 digits: +-1.5 %)
    assert d["max_bias_mg"] == pytest.approx(6.0, rel=1e-9)
    assert d["max_tilt_deg"] == pytest.approx(0.34, rel=0.015)


def test_section6_offset_tempco() -> None:
    # "0.02 mg/°C ... ±1.6 mg at 105 °C which results in ±0.092 degree": 1.6 mg -> 0.0917 deg (3 digits)
    d = f.fig10_offset_temperature(tempco_max_mg_per_c=0.02)
    assert d["tilt_deg"][-1] == pytest.approx(0.092, abs=0.0005)


def test_section6_sensitivity_tempco_single_axis() -> None:
    # 0.01 %/°C x 80 °C = 0.8 %: "7.26 deg at 90 degrees", "average around 0.95 degree for [0, 90]"
    d = f.single_axis_sensitivity(-0.008)
    assert abs(d["at_90"]) == pytest.approx(7.26, abs=0.01)  # 90 - asin(0.992) = 7.252
    assert d["mean_abs"] == pytest.approx(0.95, abs=0.01)  # 0.958 (+0.8 % with clipping: 0.947)


def test_fig13_single_axis_2_percent() -> None:
    # "12 degrees in single-axis computation": 90 - asin(0.98) = 11.48 deg (-2 %); the note's 12 is the
    # figure read by eye: 5 % tolerance
    d = f.single_axis_sensitivity(-0.02)
    assert d["max_abs"] == pytest.approx(12.0, rel=0.05)
    assert d["max_abs"] == pytest.approx(90.0 - math.degrees(math.asin(0.98)), rel=1e-6)


def test_fig14_two_axis_2_percent() -> None:
    d = f.fig14_two_axis_sensitivity()
    # "within 0.6 degrees": the maximum is asin(0.02 / 2.02) = 0.567 deg (grid 0.1 deg: to 1e-6)
    assert d["max_abs"] == pytest.approx(d["closed_form"], rel=1e-6)
    assert 0.5 < d["max_abs"] <= 0.6


def test_fig15_gyro_noise_integrated_grows_as_sqrt_t() -> None:
    d = f.fig15_gyro_integration(duration_s=30.0, runs=48)
    t, std, pred = d["t_s"], d["std_deg"], d["predicted_deg"]
    # 48 runs: a sample std is within 3/sqrt(2 x 48) = 31 % of the truth; compare at 5 instants
    for k in (100, 300, 1000, 2000, t.size - 1):
        assert std[k] == pytest.approx(pred[k], rel=0.31), t[k]
    # the emulator's per-sample sigma (eq. 13) integrated: density sqrt(0.8 t) (0.0245 deg after 30 s)
    assert pred[-1] == pytest.approx(d["density_dps"] * math.sqrt(0.8 * t[-1]), rel=1e-9)
