"""StaticTilt: accuracy against the noise it is fed, eq. 10 averaging, chunk independence, flags."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gatewayd.estimators.result import ResultFlag
from gatewayd.estimators.settings import EstimatorSettings
from gatewayd.estimators.static import StaticTilt
from gatewayd.sensors.base import BatchFlag, SampleBatch, SensorInfo

FS_G = 2.0
LSB_G = 0.061e-3


def info(axes: int = 3, odr: float = 104.0, lpf2: int = 0) -> SensorInfo:
    chip = "ism330dhcx" if axes == 3 else "iis2iclx"
    return SensorInfo(chip=chip, bus="test", address=0x6A, accel_axes=axes, has_gyro=axes == 3, odr_hz=odr,
                      accel_full_scale_g=FS_G, accel_sensitivity_g_per_lsb=LSB_G, lpf2_divisor=lpf2)


def up_of(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """The up vector with pitch = asin(up_x) and roll = atan2(up_y, up_z) (result.py conventions)."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([math.sin(p), math.cos(p) * math.sin(r), math.cos(p) * math.cos(r)])


def batch(a: np.ndarray, t0: float = 0.0, odr: float = 104.0, axes: int = 3,
          flags: BatchFlag = BatchFlag.NONE) -> SampleBatch:
    a = np.array(a, dtype=float)
    if axes == 2:
        a[:, 2] = np.nan
    return SampleBatch(t=t0 + np.arange(len(a)) / odr, accel_g=a, accel_axes=axes, flags=flags)


def wrap(d: np.ndarray) -> np.ndarray:
    return (d + 180.0) % 360.0 - 180.0


# --- accuracy: the error stays inside what the realised noise allows --------------------------

@settings(max_examples=60, deadline=None)
@given(pitch=st.floats(-80, 80), roll=st.floats(-179, 179), sigma=st.floats(1e-4, 1e-2),
       seed=st.integers(0, 2**32 - 1))
def test_3axis_error_within_noise_bound(pitch: float, roll: float, sigma: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    u = up_of(pitch, roll)
    noise = rng.normal(0.0, sigma, (200, 3))
    res = StaticTilt(EstimatorSettings(), info(3)).update(batch(u + noise))
    # The measured direction (u + n)/|u + n| is at most asin(|n|) from u (|u| = 1 g); pitch and
    # inclination are 1-Lipschitz in that angle. Bound from the realised noise of each sample.
    d = np.arcsin(np.linalg.norm(noise, axis=1))
    tol = 1e-9
    assert np.all(np.abs(res.pitch_deg - pitch) <= np.degrees(d) + tol)
    incl = math.degrees(math.atan2(math.hypot(u[0], u[1]), u[2]))  # acos(u_z) loses ~1e-8 rad near 0
    assert np.all(np.abs(res.inclination_deg - incl) <= np.degrees(d) + tol)
    # roll turns about X: a chord c off a circle of radius cos(pitch) is at most asin(c / cos(pitch))
    roll_bound = np.degrees(np.arcsin(np.minimum(1.0, d / math.cos(math.radians(pitch)))))
    assert np.all(np.abs(wrap(res.roll_deg - roll)) <= roll_bound + tol)
    assert np.all(res.valid)


@settings(max_examples=60, deadline=None)
@given(pitch=st.floats(-70, 70), roll=st.floats(-70, 70), sigma=st.floats(1e-4, 2e-3),
       seed=st.integers(0, 2**32 - 1))
def test_2axis_error_within_noise_bound(pitch: float, roll: float, sigma: float, seed: int) -> None:
    u = up_of(pitch, roll)
    if math.degrees(math.acos(u[2])) > 80.0:
        assume(False)  # 2-axis sensors lose resolution near 90 deg (Fig. 6); the bound below needs room
    rng = np.random.default_rng(seed)
    noise = np.clip(rng.normal(0.0, sigma, (200, 3)), -5 * sigma, 5 * sigma)  # truncated at 5 sigma
    res = StaticTilt(EstimatorSettings(), info(2)).update(batch(u + noise, axes=2))
    # asin(X): by the mean value theorem |d asin| <= |n| / sqrt(1 - (|X| + |n|)^2), the sigma/(g cos)
    # rule with the clip margin of the noise; 5 sigma <= 0.01 keeps |X| + |n| < 1 for these poses.
    nx, ny = noise[:, 0], noise[:, 1]

    def asin_bound(s: float, n: np.ndarray) -> np.ndarray:
        return np.degrees(np.abs(n) / np.sqrt(1.0 - (abs(s) + np.abs(n)) ** 2))

    assert np.all(np.abs(res.pitch_deg - math.degrees(math.asin(u[0]))) <= asin_bound(u[0], nx) + 1e-9)
    assert np.all(np.abs(res.psi_deg - math.degrees(math.asin(u[1]))) <= asin_bound(u[1], ny) + 1e-9)
    # inclination of a 2-axis sensor is asin(Vxy), and |dVxy| <= |(nx, ny)|
    v = math.hypot(u[0], u[1])
    incl = math.degrees(math.asin(v))
    assert np.all(np.abs(res.inclination_deg - incl) <= asin_bound(v, np.hypot(nx, ny)) + 1e-9)
    assert np.all(res.up[:, 2] >= 0.0)


# --- error_deg predicts the spread --------------------------------------------------------------

def _std_vs_predicted(axes: int, pitch: float, roll: float, angle: str, n_avg: int = 1,
                      lowpass_hz: float = 0.0, n: int = 20000, seed: int = 3) -> tuple[float, float]:
    est = StaticTilt(EstimatorSettings(average_samples=n_avg, lowpass_hz=lowpass_hz), info(axes))
    sigma = est.internal_states.noise_sigma_g  # eq. 13 with the chip's density and BW = ODR/2
    u = up_of(pitch, roll)
    rng = np.random.default_rng(seed)
    res = est.update(batch(u + rng.normal(0.0, sigma, (n, 3)), axes=axes))
    keep = res.valid
    truth = {"pitch_deg": pitch, "inclination_deg": math.degrees(math.acos(u[2]))}[angle]
    err = getattr(res, angle)[keep] - truth
    return float(np.std(err)), float(np.median(res.error_deg[keep]))


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (40.0, 30.0), (75.0, -120.0)])
def test_error_deg_matches_spread_3axis(pitch: float, roll: float) -> None:
    std, pred = _std_vs_predicted(3, pitch, roll, "pitch_deg")
    # 20000 independent samples: the std is known to 1/sqrt(2N) = 0.5 %; 5 % is 10 standard errors
    assert std == pytest.approx(pred, rel=0.05)


@pytest.mark.parametrize(("pitch", "roll"), [(30.0, 0.0), (60.0, 0.0), (30.0, 20.0)])
def test_error_deg_matches_spread_2axis(pitch: float, roll: float) -> None:
    # 2-axis: the inclination asin(Vxy) is the worst direction, sigma / cos(inclination)
    std, pred = _std_vs_predicted(2, pitch, roll, "inclination_deg")
    assert std == pytest.approx(pred, rel=0.05)  # as above: 10 standard errors of the std


def test_averaging_reduces_noise_by_sqrt_n() -> None:
    std1, pred1 = _std_vs_predicted(3, 20.0, 10.0, "pitch_deg", n=40000)
    std16, pred16 = _std_vs_predicted(3, 20.0, 10.0, "pitch_deg", n_avg=16, n=40000)
    assert pred1 / pred16 == pytest.approx(4.0, rel=1e-4)  # eq. 10: sqrt(16)
    # overlapping windows: ~40000/16 independent values, std known to ~1.4 %; 7 % is 5 of them
    assert std1 / std16 == pytest.approx(4.0, rel=0.07)


def test_lowpass_reduces_noise_as_predicted() -> None:
    odr = 104.0
    fc = -math.log(0.9) * odr / (2 * math.pi)  # alpha = 0.1: variance factor 0.1/1.9
    std1, _ = _std_vs_predicted(3, 10.0, 10.0, "pitch_deg", n=40000)
    std_lp, pred_lp = _std_vs_predicted(3, 10.0, 10.0, "pitch_deg", lowpass_hz=fc, n=40000)
    assert (std_lp / std1) ** 2 == pytest.approx(0.1 / 1.9, rel=0.1)  # ~2000 independent values
    assert std_lp == pytest.approx(pred_lp, rel=0.07)


# --- chunk independence ---------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(n_avg=st.integers(1, 40), lp=st.sampled_from([0.0, 0.5, 5.0, 40.0]), axes=st.sampled_from([2, 3]),
       cuts=st.lists(st.integers(1, 599), max_size=12), seed=st.integers(0, 2**16))
def test_results_do_not_depend_on_chunking(n_avg: int, lp: float, axes: int, cuts: list[int],
                                           seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = np.arange(600) / 104.0
    a = np.column_stack([0.3 * np.sin(t), 0.2 * np.cos(t), np.full(600, 0.9)]) + rng.normal(0, 1e-3, (600, 3))
    s = EstimatorSettings(average_samples=n_avg, lowpass_hz=lp)
    whole = StaticTilt(s, info(axes)).update(batch(a, axes=axes))
    est = StaticTilt(s, info(axes))
    bounds = [0, *sorted(set(cuts)), 600]
    parts = [est.update(batch(a[i:j], t0=t[i], axes=axes)) for i, j in itertools.pairwise(bounds)]
    for name in ("pitch_deg", "roll_deg", "inclination_deg", "phi_deg", "tilt_atan_deg", "error_deg"):
        got = np.concatenate([getattr(p, name) for p in parts])
        np.testing.assert_allclose(got, getattr(whole, name), rtol=0, atol=1e-9)  # rounding only
    np.testing.assert_array_equal(np.concatenate([p.flags for p in parts]), whole.flags)
    assert [p.first_count for p in parts] == bounds[:-1]


# --- flags ---------------------------------------------------------------------------------------

def test_settling_until_window_full_across_batches_and_after_reset() -> None:
    est = StaticTilt(EstimatorSettings(average_samples=8), info(3))
    u = np.tile(up_of(10, 10), (3, 1))
    flags = np.concatenate([est.update(batch(u)).flags for _ in range(4)])
    settling = (flags & ResultFlag.SETTLING) != 0
    np.testing.assert_array_equal(settling, np.arange(12) < 7)  # rows 0..6 have fewer than 8 samples
    assert est.flags == ResultFlag.NONE
    est.reset()
    again = np.concatenate([est.update(batch(u)).flags for _ in range(3)])
    np.testing.assert_array_equal((again & ResultFlag.SETTLING) != 0, np.arange(9) < 7)


def test_settling_error_is_larger() -> None:
    est = StaticTilt(EstimatorSettings(average_samples=4), info(3))
    res = est.update(batch(np.tile(up_of(0, 0), (6, 1))))
    # fill 1, 2, 3 then 4: error grows as sqrt(4 / fill) over the settled value
    np.testing.assert_allclose(res.error_deg[:4] / res.error_deg[5],
                               [2.0, math.sqrt(2), math.sqrt(4 / 3), 1.0])


def test_not_at_rest_3axis() -> None:
    est = StaticTilt(EstimatorSettings(rest_tolerance_g=0.05), info(3))
    u = up_of(20, 30)
    res = est.update(batch(np.array([u * 1.1, u * 1.04, u * 0.94, u])))
    nar = (res.flags & ResultFlag.NOT_AT_REST) != 0
    np.testing.assert_array_equal(nar, [True, False, True, False])
    assert np.all(res.valid)  # informational: NOT_AT_REST does not invalidate
    assert res.pitch_deg[0] == pytest.approx(20.0)  # |a| is normalised out


def test_not_at_rest_2axis_only_when_xy_exceeds_one_g() -> None:
    est = StaticTilt(EstimatorSettings(rest_tolerance_g=0.05), info(2))
    res = est.update(batch(np.array([[1.1, 0.0, 0.0], [0.9, 0.0, 0.0], [0.8, 0.7, 0.0]]), axes=2))
    nar = (res.flags & ResultFlag.NOT_AT_REST) != 0
    np.testing.assert_array_equal(nar, [True, False, True])  # |(0.8, 0.7)| = 1.063 g


def test_saturation_rows_carry_through_filter_memory() -> None:
    est = StaticTilt(EstimatorSettings(average_samples=4), info(3))
    u = up_of(5, 5)
    warm = est.update(batch(np.tile(u, (8, 1))))
    assert np.all(warm.valid[3:])
    a = np.tile(u, (6, 1))
    a[4] = [FS_G, 0.0, 0.0]  # at the rail
    r1 = est.update(batch(a, flags=BatchFlag.ACCEL_SATURATED))
    r2 = est.update(batch(np.tile(u, (6, 1))))
    sat = np.concatenate([r1.flags, r2.flags]) & ResultFlag.SATURATED != 0
    # the rail sample is in the 4-sample window of rows 4, 5 and of rows 0, 1 of the next batch
    np.testing.assert_array_equal(sat, [False] * 4 + [True] * 4 + [False] * 4)
    assert not np.any(np.concatenate([r1.valid, r2.valid])[sat])


def test_batch_flags_map_to_result_flags() -> None:
    est = StaticTilt(EstimatorSettings(), info(3))
    u = np.tile(up_of(0, 0), (3, 1))
    cases = [
        (BatchFlag.FIFO_OVERRUN, ResultFlag.FIFO_OVERRUN, True),
        (BatchFlag.TIMESTAMP_GAP, ResultFlag.TIMESTAMP_GAP, True),
        (BatchFlag.TEMPERATURE_RANGE, ResultFlag.TEMPERATURE_RANGE, False),
        (BatchFlag.STUCK, ResultFlag.STUCK, False),
        (BatchFlag.ACCEL_SATURATED, ResultFlag.SATURATED, False),  # no rail row found: all rows
    ]
    for bf, rf, valid in cases:
        res = est.update(batch(u, flags=bf))
        assert np.all(res.flags == int(rf)), bf
        assert np.all(res.valid == valid), bf
        # average_samples = 1 and no low-pass: nothing carries into the next batch
        assert np.all(est.update(batch(u)).flags == 0)
    # not mapped: the driver already dropped settling samples; the gyro does not enter static tilt
    res = est.update(batch(u, flags=BatchFlag.SETTLING | BatchFlag.GYRO_SATURATED))
    assert np.all(res.flags == 0)


def test_empty_batch_and_counts() -> None:
    est = StaticTilt(EstimatorSettings(), info(3))
    assert len(est.update(SampleBatch.empty())) == 0
    r = est.update(batch(np.tile(up_of(0, 0), (5, 1))))
    assert r.first_count == 0 and r.at(-1).sample_count == 4
    assert est.update(batch(np.tile(up_of(0, 0), (2, 1)))).first_count == 5


def test_bad_settings_name_the_key() -> None:
    with pytest.raises(ValueError, match="average_samples"):
        StaticTilt(EstimatorSettings(average_samples=0), info(3))


# --- singular poses (issue 15) -------------------------------------------------------------------

def test_phi_does_not_toggle_when_the_xy_plane_is_vertical() -> None:
    # 3 axes with the XY plane vertical (Z = 0): eq. 6's sign(Z) asin(Vxy) would jump between +90 and
    # -90 deg on every sign change of Z's noise. The held sign keeps phi on one side: its largest step
    # between consecutive rows stays at the noise's size (a few hundredths of a degree), not 180 deg.
    est = StaticTilt(EstimatorSettings(), info(3))
    sigma = est.internal_states.noise_sigma_g
    rng = np.random.default_rng(5)
    u = up_of(0.0, 90.0)  # up along y: Z = 0
    a = u + rng.normal(0.0, sigma, (20000, 3))
    assert np.mean(a[:, 2] < 0) == pytest.approx(0.5, abs=0.02)  # Z's sign does toggle
    res = est.update(batch(a))
    assert np.max(np.abs(np.diff(res.phi_deg))) < 1.0
    assert np.all(np.abs(res.phi_deg) > 89.0)
    # tilting through vertical for real does wrap phi, once, when Z is clearly negative
    z = np.linspace(0.05, -0.05, 2001)
    ups = np.stack([np.zeros_like(z), np.sqrt(1 - z * z), z], axis=1)
    res = est.update(batch(ups + rng.normal(0.0, sigma, ups.shape), t0=1000.0))
    jumps = np.flatnonzero(np.abs(np.diff(res.phi_deg)) > 90.0)
    assert jumps.size == 1
    assert z[jumps[0] + 1] < 0.0  # wrapped only after the plane went past vertical
    assert res.phi_deg[0] > 87.0 and res.phi_deg[-1] < -87.0


def test_two_axis_reading_over_1g_is_flagged_not_silently_rescaled() -> None:
    est = StaticTilt(EstimatorSettings(rest_tolerance_g=0.05), info(2))
    a = np.array([[0.0, 0.99, 0.0], [0.3, 0.98, 0.0], [0.0, 1.03, 0.0], [0.6, 0.86, 0.0], [0.0, 1.07, 0.0]])
    res = est.update(batch(a, axes=2))
    over = [bool(f & ResultFlag.OVER_1G) for f in res.flags]
    rest = [bool(f & ResultFlag.NOT_AT_REST) for f in res.flags]
    # |xy| 0.99, 1.025, 1.03, 1.049 (flag: rescaled), 1.07 (beyond the tolerance: NOT_AT_REST only)
    assert over == [False, True, True, True, False]
    assert rest == [False, False, False, False, True]
    np.testing.assert_allclose(np.linalg.norm(res.up[1:4], axis=1), 1.0)  # the rescale the flag reports
    assert np.all(res.valid[:4])  # informational: the angle is still the best the reading gives
