"""AN5551 formulas against hand-computed values (eq. 1-10, 13, Figure 4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.estimators import an5551 as A

S3 = math.sqrt(3.0) / 2.0  # sin 60 = cos 30


# --- eq. 3: single plane -------------------------------------------------------------------------

def test_single_plane_eq3_hand_values() -> None:
    assert A.tilt_asin_deg(0.5) == pytest.approx(30.0, abs=1e-12)  # asin(0.5) = 30 deg
    assert A.tilt_acos_deg(0.5) == pytest.approx(60.0, abs=1e-12)
    assert A.tilt_atan_deg(0.5, S3) == pytest.approx(30.0, abs=1e-12)
    # all three forms agree on the same pose (X = sin 30, Y = cos 30)
    assert A.tilt_asin_deg(0.5) == pytest.approx(A.tilt_acos_deg(S3), abs=1e-12)


def test_single_plane_ranges() -> None:
    # atan2 covers the full circle, asin only [-90, 90], acos [0, 180] (section 1)
    assert A.tilt_atan_deg(1.0, -1.0) == pytest.approx(135.0)
    assert A.tilt_atan_deg(-1.0, -1.0) == pytest.approx(-135.0)
    assert A.tilt_asin_deg(-1.0) == pytest.approx(-90.0)
    assert A.tilt_acos_deg(-1.0) == pytest.approx(180.0)


def test_clipping_beyond_one_g() -> None:
    # noise can push a reading past 1 g: the angle saturates at its end of range instead of NaN
    assert A.tilt_asin_deg(1.2) == 90.0
    assert A.tilt_asin_deg(-1.0001) == -90.0
    assert A.tilt_acos_deg(-1.3) == 180.0
    assert A.tilt_acos_deg(1.01) == 0.0
    x = np.array([-2.0, -0.5, 0.0, 0.5, 2.0])
    assert np.all(np.isfinite(A.tilt_asin_deg(x)))


# --- eq. 4-8: dual plane -------------------------------------------------------------------------

def test_dual_plane_eq4_to_7() -> None:
    assert A.theta_deg(0.5) == pytest.approx(30.0)  # eq. 4
    assert A.psi_deg(-0.5) == pytest.approx(-30.0)  # eq. 5
    assert A.vxy_2axis(0.3, 0.4) == pytest.approx(0.5)  # eq. 7
    assert A.phi_2axis_deg(0.3, 0.4) == pytest.approx(30.0)  # eq. 6: asin(0.5)
    assert A.phi_2axis_deg(0.6, 0.8) == pytest.approx(90.0)
    assert A.vxy_3axis(0.6) == pytest.approx(0.8)  # sqrt(1 - 0.36)
    assert A.phi_3axis_deg(S3) == pytest.approx(30.0)  # Vxy = 0.5


def test_phi_ranges_and_sign_convention() -> None:
    # 2-axis: [0, 90] whatever the signs of X and Y
    xy = np.array([[-0.5, 0.0], [0.0, -0.5], [0.3, -0.4]])
    assert np.all(A.phi_2axis_deg(xy[:, 0], xy[:, 1]) >= 0.0)
    # 3-axis: signed by Z, negative when upside down (Z < 0)
    assert A.phi_3axis_deg(-S3) == pytest.approx(-30.0)
    assert A.phi_3axis_deg(0.0) == pytest.approx(90.0)
    z = np.linspace(-1.0, 1.0, 101)
    phi = A.phi_3axis_deg(z)
    assert phi.min() >= -90.0 and phi.max() <= 90.0
    assert np.all(phi[z < 0] <= 0.0) and np.all(phi[z > 0] >= 0.0)


def test_pitch_roll_eq8() -> None:
    assert A.pitch_deg(0.5) == pytest.approx(30.0)
    assert A.roll_deg(0.5, 0.5) == pytest.approx(45.0)
    assert A.roll_deg(0.0, -1.0) == pytest.approx(180.0)
    assert A.roll_deg(-0.5, -0.5) == pytest.approx(-135.0)
    assert A.inclination_deg(0.5) == pytest.approx(60.0)  # acos(up_z)
    # the atan2 form is the same angle and keeps its digits near level, where acos loses half
    assert A.inclination_deg(S3, 0.5) == pytest.approx(30.0, abs=1e-12)
    tiny = 1e-9
    assert A.inclination_deg(math.sqrt(1 - tiny**2), tiny) == pytest.approx(math.degrees(tiny), rel=1e-9)
    assert A.phi_3axis_deg(-math.sqrt(1 - tiny**2), tiny) == pytest.approx(-math.degrees(tiny), rel=1e-9)


def test_up_vector_3axis_normalises_by_norm() -> None:
    up, norm = A.up_vector(np.array([[0.0, 0.0, 2.0], [0.6, 0.0, 0.8]]), 3)
    np.testing.assert_allclose(up, [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], atol=1e-15)
    np.testing.assert_allclose(norm, [2.0, 1.0])


def test_up_vector_2axis_forms_positive_z() -> None:
    up, v = A.up_vector(np.array([[0.6, 0.0, np.nan], [1.2, 0.9, np.nan], [0.0, 0.0, np.nan]]), 2)
    np.testing.assert_allclose(up[0], [0.6, 0.0, 0.8], atol=1e-15)  # up_z = sqrt(1 - 0.36)
    np.testing.assert_allclose(up[1], [0.8, 0.6, 0.0], atol=1e-15)  # Vxy = 1.5 > 1: scaled to unit
    np.testing.assert_allclose(up[2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(v, [0.6, 1.5, 0.0])
    np.testing.assert_allclose(np.linalg.norm(up, axis=1), 1.0)


# --- Figure 4: sensitivity -----------------------------------------------------------------------

def test_figure4_sensitivity_statements() -> None:
    phi = np.linspace(0.0, 90.0, 91)
    s_asin = A.reading_sensitivity_asin(phi)
    s_acos = A.reading_sensitivity_acos(phi)
    s_atan = A.reading_sensitivity_atan(phi)
    assert phi[np.argmax(s_asin)] == 0.0  # arcsin most sensitive near 0 (axis perpendicular to g)
    assert phi[np.argmax(s_acos)] == 90.0  # arccos most sensitive near 90
    assert np.all(np.diff(s_asin) < 0) and np.all(np.diff(s_acos) > 0)  # as one falls the other rises
    assert np.ptp(s_atan) == 0.0  # arctan: constant
    assert s_asin[0] == pytest.approx(math.pi / 180.0)  # 1 g per radian = 17.45 mg per degree
    assert s_asin[60] == pytest.approx(0.5 * math.pi / 180.0)  # cos 60 = 0.5
    # section 6: "1 mg resolution allows measuring tilt angle with 0.05 degree resolution near zero"
    assert 1e-3 / s_asin[0] == pytest.approx(0.0573, abs=1e-4)


def test_angle_gain_is_reciprocal_of_sensitivity() -> None:
    assert A.angle_gain_asin(0.0) == pytest.approx(180.0 / math.pi)
    assert A.angle_gain_asin(0.5) == pytest.approx(180.0 / math.pi / S3)
    assert A.angle_gain_asin(1.0) == math.inf
    assert A.angle_gain_acos(0.5) == pytest.approx(180.0 / math.pi / S3)
    assert A.angle_gain_atan(0.6, 0.8) == pytest.approx(180.0 / math.pi)  # unit circle: constant
    phi = np.array([10.0, 45.0, 80.0])
    gain = A.angle_gain_asin(np.sin(np.radians(phi)))
    np.testing.assert_allclose(gain * A.reading_sensitivity_asin(phi), 1.0)


def test_asin_error_finite_excursion() -> None:
    sigma = 1e-4
    # near 0 it is the linearised sigma * d asin/dX (1 rad per g)
    assert A.asin_error_deg(0.0, sigma) == pytest.approx(math.degrees(sigma), rel=1e-6)
    assert A.asin_error_deg(0.5, sigma) == pytest.approx(math.degrees(sigma / S3), rel=1e-3)
    # at 90 deg the derivative diverges; the excursion is ~sqrt(2 sigma) rad
    assert A.asin_error_deg(1.0, sigma) == pytest.approx(math.degrees(math.sqrt(2 * sigma)), rel=1e-3)
    assert A.asin_error_deg(1.3, sigma) == A.asin_error_deg(1.0, sigma)  # clipped readings


# --- eq. 9, 10, 13: noise ------------------------------------------------------------------------

def test_eq13_iis2iclx_example() -> None:
    # "at ODR 50 Hz the sensor bandwidth is ODR/2 or 25 Hz and the expected noise is around 95 ug"
    assert A.noise_rms_g(15e-6, 25.0) == pytest.approx(95e-6, rel=0.01)
    assert A.NOISE_DENSITY_G_PER_SQRT_HZ["iis2iclx"] == pytest.approx(15e-6)
    assert A.NOISE_DENSITY_G_PER_SQRT_HZ["ism330dhcx"] == pytest.approx(60e-6)
    # quantisation adds LSB^2/12 in quadrature
    assert A.noise_rms_g(0.0, 25.0, 1e-3) == pytest.approx(1e-3 / math.sqrt(12))


def test_noise_density_agrees_with_emulator_error_model() -> None:
    # the estimators (gatewayd.sensors.datasheet) and the emulator (its validating parser) read the same
    # parameter file: both readers must give the same figure per chip
    from gatewayd.emulator import errors

    for chip, density in A.NOISE_DENSITY_G_PER_SQRT_HZ.items():
        assert errors.SPECS[chip]["accel.noise_density_ug"].value * 1e-6 == pytest.approx(density)


def test_moving_average_eq10_values() -> None:
    np.testing.assert_allclose(A.moving_average(np.array([1.0, 2, 3, 4, 5]), 3), [1, 1.5, 2, 3, 4])


def test_averaging_reduces_variance_by_n() -> None:
    # eq. 10: the variance falls by n (white noise); the spectral integral must reproduce it
    for n in (1, 2, 16, 100, 4096):
        assert A.variance_reduction(n, 1.0) == pytest.approx(1.0 / n, rel=1e-5)


def test_lowpass_variance_closed_forms() -> None:
    for a in (0.9, 0.5, 0.1, 1e-3, 1e-5):
        assert A.variance_reduction(1, a) == pytest.approx(a / (2 - a), rel=1e-4)
    # average then low-pass: (1/n^2) a/(2-a) [n + 2 sum_m (n - m) r^m], from the autocorrelations
    n, a = 50, 0.05
    r = 1 - a
    closed = (a / (2 - a)) * (n + 2 * sum((n - m) * r**m for m in range(1, n))) / n**2
    assert A.variance_reduction(n, a) == pytest.approx(closed, rel=1e-5)


def test_lpf2_correlated_noise_averages_less() -> None:
    # LPF2 on: samples are correlated, averaging 10 of them removes less than 1/10 of the variance
    assert A.variance_reduction(1, 1.0, 10) == pytest.approx(1.0)
    red = A.variance_reduction(10, 1.0, 10)
    assert 0.1 < red < 1.0


def test_lowpass_step_and_cutoff() -> None:
    a = A.lowpass_alpha(1.0, 1000.0)
    y = A.lowpass(np.ones(10), a, 0.0)
    np.testing.assert_allclose(y, 1 - (1 - a) ** np.arange(1, 11))  # y[k] = 1 - (1-a)^(k+1)
    # -3 dB at the cut-off (impulse invariance is exact in the limit fc << ODR; 0.5 % here)
    w = 2 * math.pi * 1.0 / 1000.0
    gain = a / abs(1 - (1 - a) * np.exp(-1j * w))
    assert gain == pytest.approx(1 / math.sqrt(2), rel=5e-3)
    assert A.lowpass_alpha(0.0, 1000.0) == 1.0


@pytest.mark.parametrize("r", [0.0, 1e-20, 1e-10, 0.3, 0.9, 0.999, 1 - 1e-6, 1.0])
def test_ar1_filter_matches_loop(r: float) -> None:
    rng = np.random.default_rng(7)
    u = rng.standard_normal((3000, 3))
    y0 = rng.standard_normal(3)
    ref = np.empty_like(u)
    p = y0.copy()
    for k in range(len(u)):
        p = r * p + u[k]
        ref[k] = p
    got = A.ar1_filter(u, r, y0)
    # float64 summation: a few ulps of the largest value
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, np.abs(ref).max()))


def test_settle_samples() -> None:
    assert A.settle_samples(16, 1.0) == 16
    a = 0.01
    k = A.settle_samples(1, a) - 1
    assert (1 - a) ** k <= 1e-3 < (1 - a) ** (k - 1)
