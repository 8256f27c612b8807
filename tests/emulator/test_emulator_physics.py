"""The emulator's physics at the analog level: scenario kinematics and error-model statistics.

Noise bounds follow from the estimator statistics: with N independent Gaussian samples the relative
standard error of a sample standard deviation is 1/sqrt(2N) and of a mean sigma/sqrt(N); bounds are
set at >= 4 such standard errors (runs are seeded, so they are also reproducible).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd.emulator.errors import SPECS, AccelErrors, ErrorModel, spec_table_markdown
from gatewayd.emulator.kinematics import G0, PoseScenario, with_temperature
from gatewayd.emulator.physics import RandomWalk, SensorPhysics, counter_normals, make_physics, stream_key
from gatewayd.emulator.replay import Replay
from gatewayd.emulator.scenarios import (
    FixedPose,
    PlaneRotation,
    PoseTrajectory,
    SlowSweep,
    SolarTrackerDay,
    Vehicle,
    Vibration,
    make_scenario,
)
from gatewayd.emulator.temperature import (
    DiurnalTemperature,
    PiecewiseTemperature,
    TemperatureRamp,
    TemperatureSweep,
)
from gatewayd.geometry import (
    angles_from_up,
    matrix_from_rotvec,
    pose_matrix,
    rotvec_from_matrix,
    up_from_angles,
)
from gatewayd.sensors.settings import EmulatorSettings, SensorSettings
from tests.helpers import REPO_ROOT

DOCS = REPO_ROOT / "docs" / "emulator.md"


def skew_rate_check(scn: PoseScenario, t: np.ndarray, dt: float = 1e-3) -> float:
    """Largest |d(up)/dt + w x up| (1/s): an ideal gyro integrated must carry the up-vector along.

    In the sensor frame a world-fixed vector obeys du/dt = -w x u; the derivative is a central
    difference of the scenario's own up-vector, independent of how the scenario computed w.
    """
    up_p, up_m = scn.truth(t + dt).up, scn.truth(t - dt).up
    dudt = (up_p - up_m) / (2 * dt)
    tr = scn.truth(t)
    w = np.radians(tr.rate_dps)
    return float(np.max(np.linalg.norm(dudt + np.cross(w, tr.up), axis=1)))


# ------------------------------------------------------------------------------------ conventions


def test_pose_matrix_matches_the_result_convention() -> None:
    rng = np.random.default_rng(5)
    pitch = rng.uniform(-89, 89, 200)
    roll = rng.uniform(-179, 179, 200)
    c = pose_matrix(pitch, roll, rng.uniform(-180, 180, 200))
    up = c[:, :, 2]
    np.testing.assert_allclose(up, up_from_angles(pitch, roll), atol=1e-12)
    p2, r2 = angles_from_up(up)
    np.testing.assert_allclose(p2, pitch, atol=1e-9)
    np.testing.assert_allclose(r2, roll, atol=1e-9)
    np.testing.assert_allclose(c @ np.swapaxes(c, 1, 2), np.broadcast_to(np.eye(3), c.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(c), 1.0, atol=1e-12)


def test_rotvec_round_trip_up_to_pi() -> None:
    rng = np.random.default_rng(1)
    axis = rng.normal(size=(500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = rng.uniform(0, math.pi - 1e-6, 500)
    v = axis * ang[:, None]
    np.testing.assert_allclose(rotvec_from_matrix(matrix_from_rotvec(v)), v, atol=1e-8)


def test_fixed_pose_reads_one_g_along_up_and_no_rate() -> None:
    tr = FixedPose(30.0, -20.0).truth(np.linspace(0, 10, 11))
    np.testing.assert_allclose(tr.specific_force_g, up_from_angles([30.0] * 11, [-20.0] * 11), atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(tr.specific_force_g, axis=1), 1.0, atol=1e-15)
    assert np.all(tr.rate_dps == 0.0)
    p, r = angles_from_up(tr.up)
    np.testing.assert_allclose(p, 30.0, atol=1e-12)
    np.testing.assert_allclose(r, -20.0, atol=1e-12)


# ------------------------------------------------------------------------------------ scenarios


@pytest.mark.parametrize("scn", [
    SlowSweep((10.0, -5.0), 20.0, 30.0),
    SolarTrackerDay(time_scale=1440.0, wind_deg=0.5),
    SolarTrackerDay(time_scale=720.0, axis="y", slope_deg=3.0),
    Vehicle(),
    PlaneRotation(45.0, plane_tilt_deg=2.0),
    PoseTrajectory.from_angles([0, 2, 3, 5], [0, 60, 60, -30], [0, 10, 10, 170], [0, 90, 90, 0]),
], ids=lambda s: type(s).__name__)
def test_rate_is_consistent_with_the_orientation_history(scn: PoseScenario) -> None:
    t = np.linspace(0.05, 59.95, 3001) if not isinstance(scn, PoseTrajectory) else np.linspace(0, 5, 1001)
    tr = scn.truth(t)
    # Bound: the central difference of up over ±1 ms errs by ~dt^2/6 * |d3u/dt3|; the fastest motion
    # here (vehicle bump rocking 1 deg at 1.2 Hz, trajectory slews) keeps that below 2e-4 rad/s,
    # against rates of up to ~1 rad/s: a wrong sign or axis would show as ~|w| ~ 0.1-1 rad/s.
    assert skew_rate_check(scn, t) < 2e-4
    assert np.max(np.abs(tr.rate_dps)) > 1.0  # the test is not vacuous: the scenario really rotates


def test_slow_sweep_stays_within_its_amplitude_on_both_axes() -> None:
    scn = SlowSweep((5.0, -10.0), 12.0, 60.0)
    t = np.linspace(0, 120, 12001)
    tr = scn.truth(t)
    p, r = angles_from_up(tr.up)
    assert np.all(np.abs(p - 5.0) <= 12.0 + 1e-9) and np.all(np.abs(r + 10.0) <= 12.0 + 1e-9)
    assert np.ptp(p) > 2 * 11.99 and np.ptp(r) > 2 * 11.99  # it does reach the amplitude on both
    np.testing.assert_allclose(np.linalg.norm(tr.specific_force_g, axis=1), 1.0, atol=1e-14)
    # different phases: pitch and roll are never both at their extremes at once
    assert np.min(np.hypot(p - 5.0, r + 10.0)) > 11.9
    with pytest.raises(ValueError, match="<= 90"):
        SlowSweep((85.0, 0.0), 10.0, 60.0)


def test_plane_rotation_covers_the_full_circle_about_z() -> None:
    scn = PlaneRotation(rate_dps=30.0, start_deg=-90.0)
    t = np.linspace(0, 12, 1201)  # 360 deg
    tr = scn.truth(t)
    np.testing.assert_allclose(tr.up[:, 2], 0.0, atol=1e-15)  # gravity stays in the sensing plane
    tilt_atan = np.degrees(np.unwrap(np.arctan2(tr.up[:, 0], tr.up[:, 1])))
    np.testing.assert_allclose(tilt_atan, -90.0 + 30.0 * t, atol=1e-9)
    # rotation purely about the sensor z axis at the commanded rate (sign from du/dt = -w x u)
    np.testing.assert_allclose(tr.rate_dps[:, :2], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(tr.rate_dps[:, 2]), 30.0, rtol=1e-7)
    tilted = PlaneRotation(10.0, plane_tilt_deg=3.0).truth(t)
    np.testing.assert_allclose(tilted.up[:, 2], math.sin(math.radians(3.0)), atol=1e-12)


def test_solar_tracker_day_profile() -> None:
    scn = SolarTrackerDay(time_scale=1440.0)  # one day per minute, start 05:00
    t = np.linspace(0, 60, 14401)
    tr = scn.truth(t)
    p, r = angles_from_up(tr.up)
    h = scn.hours(t)
    np.testing.assert_allclose(p, 0.0, atol=1e-9)  # flat tube: all the motion is about x
    assert np.all(np.abs(r) < 55.0)
    night = (h < 6.0) | (h > 18.0)
    np.testing.assert_allclose(r[night], 0.0, atol=1e-9)
    np.testing.assert_allclose(r[np.abs(h - 12.0) < 1e-3], 0.0, atol=0.02)  # flat at solar noon
    assert r[np.argmin(np.abs(h - 9.0))] == pytest.approx(-45.0, abs=0.01)  # 15 deg/h, east negative
    # the soft limit (1 deg wide) holds within 0.05 deg of ±55 around 10 deg of hour angle past it
    assert r.min() == pytest.approx(-55.0, abs=0.05) and r.max() == pytest.approx(55.0, abs=0.05)
    # backtracking: flat at sunrise, at the limit 25 deg of hour angle (100 min) later
    assert abs(r[np.argmin(np.abs(h - 6.1))]) < 1.0
    assert r[np.argmin(np.abs(h - 7.7))] == pytest.approx(-55.0, abs=0.05)
    # compressed day: rate is time_scale * 15 deg/h = 6 deg/s while tracking
    mid = (h > 10.5) & (h < 13.5)
    np.testing.assert_allclose(tr.rate_dps[mid, 0], 6.0, rtol=1e-6)
    windy = SolarTrackerDay(time_scale=1440.0, wind_deg=0.5).truth(t)
    dev = angles_from_up(windy.up)[1] - r
    assert 0.2 < np.max(np.abs(dev)) <= 0.5 + 1e-9


def test_vehicle_linear_acceleration_and_rotation_come_from_one_trajectory() -> None:
    scn = Vehicle()
    t = np.linspace(0, 60, 60001)
    tr = scn.truth(t)
    p, r = angles_from_up(tr.up)
    # the heading-frame acceleration recovered from the sensor reading and the body attitude
    body = pose_matrix(p, r)
    a_h = np.einsum("nji,nj->ni", body, tr.specific_force_g) - np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(a_h, scn.heading_accel_g(t), atol=1e-12)
    brake = (t > 10.0) & (t < 13.0)
    assert a_h[brake, 0].min() == pytest.approx(-0.5, abs=1e-6)
    assert np.all(p[brake] < 0.0)  # nose dives while braking
    # cornering: lateral = v * yaw rate (centripetal), peak 0.3 g at cruise speed
    corner = (t > 28.0) & (t < 36.0)
    w_world = np.einsum("nji,nj->ni", scn.rotation(t), np.radians(tr.rate_dps))  # C^T w
    yaw = w_world[:, 2]
    # Bound: the body roll/pitch rates (<= 0.5 deg/s here) tilt the measured z rate by at most
    # sin(roll) * roll-rate ~ 1e-4 rad/s, i.e. < 1 % of the 0.196 rad/s peak yaw rate.
    np.testing.assert_allclose(a_h[corner, 1], scn.speed(t[corner]) * yaw[corner] / G0, atol=3e-3)
    assert a_h[corner, 1].max() == pytest.approx(0.3, abs=1e-3)
    assert r[corner].max() == pytest.approx(1.5, abs=0.01)  # 5 deg/g roll gradient
    # the pothole shock
    assert a_h[(t > 57.0) & (t < 57.02), 2].max() == pytest.approx(2.0, abs=1e-3)
    # the cycle closes: speed and heading are periodic
    assert scn.speed(np.array([0.0, 60.0, 120.0])) == pytest.approx([15.0, 15.0, 15.0])
    assert scn.heading(np.array([59.99]))[0] == pytest.approx(0.0, abs=1e-12)


def test_vibration_shakes_along_world_vertical() -> None:
    scn = Vibration(freq_hz=50.0, amplitude_g=0.5, pitch_deg=30.0)
    t = np.arange(2000) / 2000.0
    tr = scn.truth(t)
    up = up_from_angles(30.0, 0.0)[0]
    dyn = tr.specific_force_g - up
    np.testing.assert_allclose(dyn, np.outer(0.5 * np.sin(2 * np.pi * 50 * t), up), atol=1e-12)
    assert scn.rms_g == pytest.approx(0.5 / math.sqrt(2))
    side = Vibration(amplitude_g=0.1, direction=(1.0, 0.0, 0.0), pitch_deg=10.0).truth(t)
    np.testing.assert_allclose(side.specific_force_g[:, 0] - math.sin(math.radians(10.0)),
                               0.1 * np.sin(2 * np.pi * 50 * t), atol=1e-12)


def test_keyframes_dwell_at_rest_and_interpolate_smoothly() -> None:
    scn = PoseTrajectory.from_angles([0, 1, 3, 4], [0, 0, 90, 90], [0, 0, 0, 0])
    tr = scn.truth(np.array([0.5, 1.0, 3.0, 3.5, 10.0]))
    np.testing.assert_allclose(tr.rate_dps[[0, 1, 2, 3, 4]], 0.0, atol=1e-6)  # dwells and keyframes
    np.testing.assert_allclose(tr.up[3], [1.0, 0.0, 0.0], atol=1e-12)  # pitch 90 held
    mid = scn.truth(np.array([2.0]))
    assert angles_from_up(mid.up)[0][0] == pytest.approx(45.0, abs=1e-9)  # symmetric ease
    # quintic ease over 2 s through 90 deg: peak rate 90 * 15/8 / 2 deg/s
    assert np.linalg.norm(mid.rate_dps) == pytest.approx(90 * 15 / 8 / 2, rel=1e-6)
    with pytest.raises(ValueError, match="must not decrease"):
        PoseTrajectory.from_angles([0, 2, 1], [0, 1, 2], [0, 0, 0])


def test_replay_interpolates_and_derives_what_is_missing(tmp_path: Path) -> None:
    f = tmp_path / "trip.csv"
    f.write_text("t,pitch_deg,roll_deg,temp\n0,0,170,20\n1,10,-170,30\n3,10,-170,40\n")
    scn = Replay(f)
    tr = scn.truth(np.array([0.5, 2.0, 5.0]))
    p, r = angles_from_up(tr.up)
    np.testing.assert_allclose(p, [5.0, 10.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(r, [180.0, -170.0, -170.0], atol=1e-9)  # unwrapped: through 180, not 0
    np.testing.assert_allclose(tr.temperature_c, [25.0, 35.0, 40.0])
    assert np.linalg.norm(tr.rate_dps[0]) == pytest.approx(math.hypot(10.0, 20.0), rel=0.01)
    np.testing.assert_allclose(tr.rate_dps[1:], 0.0, atol=1e-9)
    g = tmp_path / "imu.csv"
    g.write_text("t,pitch_deg,roll_deg,ax,ay,az,gx,gy,gz\n0,0,0,0.1,0,0,1,2,3\n2,0,0,0.3,0,0,3,2,1\n")
    tr = Replay(g).truth(np.array([1.0]))
    np.testing.assert_allclose(tr.specific_force_g, [[0.2, 0.0, 1.0]], atol=1e-12)  # linear accel + 1 g
    np.testing.assert_allclose(tr.rate_dps, [[2.0, 2.0, 2.0]])


@pytest.mark.parametrize(("text", "message"), [
    ("t,pitch_deg\n0,1\n", "missing column\\(s\\) roll_deg"),
    ("t,pitch_deg,roll_deg,bogus\n0,1,2,3\n", "unknown column\\(s\\) bogus"),
    ("t,pitch_deg,roll_deg\n0,1,2\n0,1,2\n", "line 3: t must increase"),
    ("t,pitch_deg,roll_deg\n0,1,x\n", "line 2, column roll_deg: not a number"),
    ("t,pitch_deg,roll_deg,ax\n0,1,2,0\n", "go together"),
    ("t,pitch_deg,roll_deg\n0,95,0\n", "line 2: pitch_deg outside"),
])
def test_replay_errors_name_file_line_and_column(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(ValueError, match=message) as exc:
        Replay(f)
    assert str(f) in str(exc.value)
    with pytest.raises(ValueError, match="cannot read"):
        Replay(tmp_path / "absent.csv")


def test_temperature_profiles_compose_with_any_scenario() -> None:
    t = np.linspace(0, 7200, 7201)
    sweep = TemperatureSweep(period_s=3600.0)
    temp = sweep(t)
    # sampled every 1 s on a 145 °C / 1800 s leg: the extremes are hit within 0.081 °C
    assert temp[0] == pytest.approx(25.0)
    assert temp.min() == pytest.approx(-40.0, abs=0.081) and temp.max() == pytest.approx(105.0, abs=0.081)
    assert np.all((temp >= -40.0) & (temp <= 105.0))
    assert temp[1] > temp[0]  # starts heading up
    ramp = TemperatureRamp(25.0, 105.0, 800.0)
    np.testing.assert_allclose(ramp(np.array([-1.0, 400.0, 800.0, 9999.0])), [25.0, 65.0, 105.0, 105.0])
    steps = PiecewiseTemperature((0, 100, 110, 200), (-40, -40, 85, 85))
    np.testing.assert_allclose(steps(np.array([50.0, 105.0, 150.0])), [-40.0, 22.5, 85.0])
    scn = with_temperature(Vehicle(), ramp)
    tr = scn.truth(np.array([0.0, 400.0]))
    np.testing.assert_allclose(tr.temperature_c, [25.0, 65.0])
    plain = Vehicle().truth(np.array([0.0, 400.0]))
    np.testing.assert_allclose(tr.specific_force_g, plain.specific_force_g)
    assert FixedPose().with_temperature(-10.0).truth(np.array([1.0])).temperature_c[0] == -10.0
    day = DiurnalTemperature(min_c=10.0, max_c=40.0, start_h=14.0)
    assert day(np.array([0.0, 12 * 3600.0])) == pytest.approx([40.0, 10.0])


@pytest.mark.parametrize("kind", ["fixed", "sweep", "solar_day", "vehicle", "vibration"])
def test_make_scenario_for_every_config_choice(kind: str) -> None:
    s = EmulatorSettings(scenario=kind, pitch_deg=5.0, roll_deg=-3.0, temperature_c=40.0)
    tr = make_scenario(s).truth(np.linspace(0, 60, 601))
    assert tr.specific_force_g.shape == (601, 3) and np.all(np.isfinite(tr.specific_force_g))
    np.testing.assert_allclose(tr.temperature_c, 40.0)
    if kind == "fixed":
        p, r = angles_from_up(tr.up)
        np.testing.assert_allclose(p, 5.0, atol=1e-12)
        np.testing.assert_allclose(r, -3.0, atol=1e-12)


def test_make_scenario_replay_and_its_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"sensor\.emulator\.replay_file"):
        make_scenario(EmulatorSettings(scenario="replay"))
    f = tmp_path / "r.csv"
    f.write_text("t,pitch_deg,roll_deg\n0,1,2\n10,3,4\n")
    tr = make_scenario(EmulatorSettings(scenario="replay", replay_file=str(f), temperature_c=50.0)).truth(
        np.array([5.0]))
    assert angles_from_up(tr.up)[0][0] == pytest.approx(2.0)
    assert tr.temperature_c[0] == 50.0
    with pytest.raises(ValueError, match="sweep_amplitude_deg"):
        make_scenario(EmulatorSettings(scenario="sweep", pitch_deg=85.0, sweep_amplitude_deg=10.0))


# ------------------------------------------------------------------------------------ error model


def test_noise_rms_follows_an5551_eq13() -> None:
    n = 20000  # relative standard error of an RMS: 1/sqrt(2n) = 0.5 %; bound 3 % = 6 such errors
    for odr, expect_ug in ((52.0, 15.0 * math.sqrt(26.0 * 1.6)), (50.0, 15.0 * math.sqrt(25.0 * 1.6))):
        phys = SensorPhysics(FixedPose(), ErrorModel.ideal("iis2iclx"), seed=7)
        a = phys.sample(np.arange(n) / odr, odr).accel_g
        rms = (a - a.mean(axis=0)).std(axis=0) * 1e6
        np.testing.assert_allclose(rms, expect_ug, rtol=0.03)
        np.testing.assert_allclose(a.mean(axis=0), [0, 0, 1], atol=4 * expect_ug * 1e-6 / math.sqrt(n))
    assert 15.0 * math.sqrt(25.0 * 1.6) == pytest.approx(95.0, abs=0.5)  # AN5551's "around 95 µg"
    # white: lag-1 autocorrelation within 4 standard errors (1/sqrt(n)) of 0
    x = a[:, 0] - a[:, 0].mean()
    assert abs(np.mean(x[1:] * x[:-1]) / x.var()) < 4 / math.sqrt(n)
    # Gaussian: excess kurtosis within ~4 standard errors (sqrt(24/n) = 0.035)
    assert abs(np.mean(x**4) / x.var() ** 2 - 3.0) < 0.14


def test_gyro_noise_and_the_two_axis_chip_has_no_gyro() -> None:
    n, odr = 20000, 104.0
    phys = SensorPhysics(FixedPose(), ErrorModel.ideal("ism330dhcx"), seed=2)
    s = phys.sample(np.arange(n) / odr, odr)
    np.testing.assert_allclose(s.gyro_dps.std(axis=0), 5e-3 * math.sqrt(52.0 * 1.6), rtol=0.03)
    np.testing.assert_allclose(s.accel_g[:, :2].std(axis=0), 60e-6 * math.sqrt(52.0 * 1.6), rtol=0.03)
    # accel and gyro noise are independent streams
    assert abs(np.corrcoef(s.accel_g[:, 0], s.gyro_dps[:, 0])[0, 1]) < 4 / math.sqrt(n)
    two = SensorPhysics(PlaneRotation(10.0), ErrorModel.typical("iis2iclx", 3), seed=2).sample(
        np.arange(100) / odr, odr)
    assert np.all(two.gyro_dps == 0.0)
    with pytest.raises(ValueError, match="no gyroscope"):
        ErrorModel.none("iis2iclx", gyro_bias_dps=1.0)


def test_none_model_reads_the_truth_exactly_and_ideal_adds_only_noise() -> None:
    scn = SlowSweep((3.0, 4.0), 15.0, 20.0)
    t = np.arange(1000) / 52.0
    exact = SensorPhysics(scn, ErrorModel.none("ism330dhcx"), seed=1, oversample=1).sample(t, 52.0)
    tr = scn.truth(t)
    np.testing.assert_allclose(exact.accel_g, tr.specific_force_g, atol=1e-15)
    np.testing.assert_allclose(exact.gyro_dps, tr.rate_dps, atol=1e-9)
    # with the anti-alias average (4 instants over 1/ODR): a slow sweep is unchanged to O((w/ODR)^2)
    avg = SensorPhysics(scn, ErrorModel.none("ism330dhcx"), seed=1).sample(t, 52.0)
    np.testing.assert_allclose(avg.accel_g, tr.specific_force_g, atol=2e-5)
    np.testing.assert_allclose(avg.gyro_dps, tr.rate_dps, rtol=1e-3, atol=1e-6)


def pinned(chip: str = "iis2iclx", **kw: object) -> SensorPhysics:
    return SensorPhysics(FixedPose(), ErrorModel.none(chip, **kw), seed=1, oversample=1)


def read_at(phys: SensorPhysics, pitch: float, roll: float, temp: float = 25.0) -> np.ndarray:
    phys.scenario = with_temperature(FixedPose(pitch, roll), temp)
    return phys.sample(np.array([1.0]), 52.0).accel_g[0]


def test_bias_sensitivity_cross_axis_and_nonlinearity_show_up_as_configured() -> None:
    # the calibration issue's pinned device: +8/-8 mg, +2 %/-2 %, 1 % cross-axis x<-y
    cross = [[0, 0.01, 0], [0, 0, 0], [0, 0, 0]]
    phys = pinned(accel_bias_mg=(8.0, -8.0, 0.0), accel_sensitivity_error=(0.02, -0.02, 0.0),
                  accel_cross_axis=cross)
    np.testing.assert_allclose(read_at(phys, 0, 0), [0.008, -0.008, 1.0], atol=1e-15)
    np.testing.assert_allclose(read_at(phys, 90, 0), [1.02 + 0.008, -0.008, 0.0], atol=1e-12)
    np.testing.assert_allclose(read_at(phys, -90, 0), [-1.02 + 0.008, -0.008, 0.0], atol=1e-12)
    # roll 90: y up, so x sees 1 % of it
    np.testing.assert_allclose(read_at(phys, 0, 90), [0.01 * 1.02 + 0.008, 0.98 - 0.008, 0.0], atol=1e-12)
    # cubic nonlinearity: 0.1 % of the 2 g reference at ±2 g, so (0.001 / 4) g at 1 g
    nl = pinned(accel_nonlinearity=0.001)
    np.testing.assert_allclose(read_at(nl, 90, 0)[0], 1.0 + 0.001 / 4, atol=1e-15)
    np.testing.assert_allclose(read_at(nl, -90, 0)[0], -1.0 - 0.001 / 4, atol=1e-15)
    with pytest.raises(ValueError, match="diagonal must be 0"):
        ErrorModel.none("iis2iclx", accel_cross_axis=np.eye(3))
    with pytest.raises(ValueError, match="unknown error-model override 'bias_mg'"):
        ErrorModel.none("iis2iclx", bias_mg=1.0)


def test_temperature_drift_of_offset_and_sensitivity() -> None:
    phys = pinned(accel_bias_tempco_mg_per_c=(0.02, -0.02, 0.0), accel_sensitivity_tempco_per_c=1e-4)
    # AN5551 §5: 0.02 mg/°C gives ±1.6 mg at 105 °C (80 °C above the 25 °C reference)
    np.testing.assert_allclose(read_at(phys, 0, 0, 105.0)[:2], [0.0016, -0.0016], atol=1e-15)
    np.testing.assert_allclose(read_at(phys, 0, 0, -40.0)[:2], [-0.0013, 0.0013], atol=1e-15)
    # 0.01 %/°C over +80 °C: 0.8 % more gain on 1 g
    assert read_at(phys, 0, 0, 105.0)[2] == pytest.approx(1.008, abs=1e-12)
    # along a ramp, the drift follows the die temperature sample by sample
    ramp = SensorPhysics(FixedPose().with_temperature(TemperatureRamp(25.0, 105.0, 80.0)),
                         ErrorModel.none("iis2iclx", accel_bias_tempco_mg_per_c=0.02), seed=1, oversample=1)
    s = ramp.sample(np.arange(0, 81, 10.0), 52.0)
    np.testing.assert_allclose(s.accel_g[:, 0] * 1e3, 0.02 * np.arange(0, 81, 10.0), atol=1e-9)
    np.testing.assert_allclose(s.temperature_c, 25.0 + np.arange(0, 81, 10.0), atol=1e-9)


def test_gyro_bias_scale_and_random_walk() -> None:
    phys = SensorPhysics(PlaneRotation(rate_dps=100.0),
                         ErrorModel.none("ism330dhcx", gyro_bias_dps=(0.5, -0.5, 1.0),
                                         gyro_sensitivity_error=(0, 0, 0.01),
                                         gyro_bias_tempco_dps_per_c=0.005),
                         seed=1, oversample=1)
    phys.scenario = with_temperature(PlaneRotation(rate_dps=100.0), 45.0)
    g = phys.sample(np.array([0.5, 1.5]), 104.0).gyro_dps
    np.testing.assert_allclose(g[:, :2], [[0.6, -0.4]] * 2, atol=1e-6)  # +0.005 dps/°C * 20 °C
    np.testing.assert_allclose(np.abs(g[:, 2] - 1.1), 101.0, atol=1e-5)  # 1 % of 100 dps
    # random walk: increments over 1 s are N(0, K^2) (n = 20000 gives 0.5 % on sigma; bound 3 %)
    k = 2e-4
    rw = SensorPhysics(FixedPose(), ErrorModel.none("ism330dhcx", gyro_bias_rw_dps_per_rt_s=k), seed=4)
    t = np.arange(20001, dtype=float)
    w = rw.sample(t, 1.0).gyro_dps
    np.testing.assert_allclose(np.diff(w, axis=0).std(axis=0), k, rtol=0.03)
    np.testing.assert_allclose(w[0], 0.0, atol=1e-15)  # the walk starts at 0 at t = 0
    # and over 10 s steps the variance is ten times as big (a walk, not white noise)
    np.testing.assert_allclose(np.diff(w[::10], axis=0).std(axis=0), k * math.sqrt(10.0), rtol=0.07)


def test_random_walk_is_pure_in_t_across_blocks() -> None:
    key = stream_key(3, 9)
    a = RandomWalk(key, block=16)
    t = np.linspace(0, 100, 777)
    whole = a(t)
    b = RandomWalk(key, block=16)
    parts = np.vstack([b(c) for c in np.array_split(t[::-1], 13)])[::-1]  # even backwards
    np.testing.assert_array_equal(whole, parts)
    np.testing.assert_allclose(RandomWalk(key, block=16)(np.array([50.0])), a(np.array([50.0])))


def test_counter_normals_are_pure_and_independent() -> None:
    key = stream_key(1, 1)
    c = np.arange(50000) * 19231  # instants of a 52 Hz grid in microseconds
    z = counter_normals(key, c, 6)
    np.testing.assert_array_equal(z[:, :3], counter_normals(key, c, 3))
    np.testing.assert_array_equal(z[100:200], counter_normals(key, c[100:200], 6))
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=0.02)  # 4.5 standard errors at n = 50000
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=0.02)
    cc = np.corrcoef(z.T)
    assert np.max(np.abs(cc - np.eye(6))) < 0.02
    assert not np.array_equal(z, counter_normals(stream_key(2, 1), c, 6))


@pytest.mark.parametrize("lookahead_s", [0.0, 0.5])
def test_reproducible_with_a_seed_and_independent_of_chunking(lookahead_s: float) -> None:
    scn = with_temperature(Vehicle(), TemperatureSweep(period_s=50.0))

    def phys(seed: int) -> SensorPhysics:
        return SensorPhysics(scn, ErrorModel.typical("ism330dhcx", 11), seed=seed, lookahead_s=lookahead_s)

    t = 3.0 + np.arange(6000) / 208.0
    whole = phys(5).sample(t, 208.0)
    cuts = np.sort(np.random.default_rng(0).choice(np.arange(1, 6000), 400, replace=False))
    p = phys(5)
    parts = [p.sample(c, 208.0) for c in np.split(t, cuts)]
    accel = np.vstack([s.accel_g for s in parts])
    gyro = np.vstack([s.gyro_dps for s in parts])
    # Bound: chunking changes only float rounding of sample instants and of batched matrix products
    # (~1e-15 g, ~1e-12 dps from the rate's window difference), 7 orders below one LSB (15 µg, 4 mdps).
    np.testing.assert_allclose(accel, whole.accel_g, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gyro, whole.gyro_dps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.concatenate([s.temperature_c for s in parts]), whole.temperature_c,
                               rtol=0, atol=1e-12)
    other = phys(6).sample(t, 208.0)
    assert np.std(other.accel_g[:, 0] - whole.accel_g[:, 0]) > 1e-4  # another seed, other noise


def test_lookahead_serves_the_chip_grid_and_stays_exact_with_inserted_instants() -> None:
    """The chip asks for its ODR grid plus, now and then, temperature instants between grid points."""
    scn = SlowSweep((0, 0), 10.0, 20.0)
    odr = 833.0 * (1 + 0.0015 * 7)  # a trimmed ODR
    grid = 0.2 + np.arange(4000) / odr
    temps = 0.2 + np.arange(1, 6) / 1.6 + 1e-4
    every = np.sort(np.concatenate([grid, temps]))
    fast = SensorPhysics(scn, ErrorModel.typical("iis2iclx", 2), seed=3)
    slow = SensorPhysics(scn, ErrorModel.typical("iis2iclx", 2), seed=3, lookahead_s=0.0)
    out_fast = np.vstack([fast.sample(c, odr).accel_g for c in np.array_split(every, 400)])
    out_slow = slow.sample(every, odr).accel_g
    np.testing.assert_allclose(out_fast, out_slow, rtol=0, atol=1e-12)
    assert fast.stats["reused"] > 0.8 * every.shape[0]  # most samples came from the precomputed grid
    assert fast.stats["computed"] < 1.3 * every.shape[0]


def test_anti_alias_average_attenuates_vibration_near_the_odr() -> None:
    vib = Vibration(freq_hz=50.0, amplitude_g=1.0)
    m_inst = 4
    for odr in (52.0, 833.0):
        phys = SensorPhysics(vib, ErrorModel.none("iis2iclx"), seed=1, oversample=m_inst)
        t = np.arange(int(odr * 4)) / odr
        z = phys.sample(t, odr).accel_g[:, 2] - 1.0
        # expected gain of the m-instant boxcar over one period: |mean(exp(i w offs))|
        offs = ((np.arange(m_inst) + 0.5) / m_inst - 0.5) / odr
        gain = abs(np.mean(np.exp(2j * np.pi * 50.0 * offs)))
        assert np.max(np.abs(z)) == pytest.approx(gain, rel=0.02)
    assert gain > 0.99  # at 833 Hz a 50 Hz signal passes
    # a point sampler at 52 Hz would alias the full 1 g to a 2 Hz wobble; the average leaves 4 %
    point = SensorPhysics(vib, ErrorModel.none("iis2iclx"), seed=1, oversample=1)
    zp = point.sample(np.arange(208) / 52.0, 52.0).accel_g[:, 2] - 1.0
    assert np.max(np.abs(zp)) > 0.9


def test_vibration_rectification_survives_the_filter() -> None:
    # AN5551 Table 2: 1 mg VRE at 50 Hz, 2.5 g RMS -> q = 0.16 mg/g^2 along the vibrating axis
    vib = Vibration(freq_hz=50.0, amplitude_g=2.5 * math.sqrt(2.0), direction=(1.0, 0.0, 0.0))
    for odr in (52.0, 833.0):
        phys = SensorPhysics(vib, ErrorModel.none("iis2iclx", accel_vre_mg_per_g2=0.16), seed=1)
        x = phys.sample(np.arange(int(odr * 2)) / odr, odr).accel_g[:, 0]
        assert x.mean() * 1e3 == pytest.approx(1.0, abs=0.05)


def test_typical_draws_are_seeded_devices_with_typical_spread() -> None:
    a, b = ErrorModel.typical("iis2iclx", 42), ErrorModel.typical("iis2iclx", 42)
    assert a == b
    assert ErrorModel.typical("iis2iclx", 43) != a
    devs = [ErrorModel.typical("iis2iclx", s) for s in range(1500)]
    bias = np.array([d.accel.bias_mg for d in devs])
    sens = np.array([d.accel.sensitivity_error for d in devs])
    tc = np.array([d.accel.bias_tempco_mg_per_c for d in devs])
    cross = np.array([d.accel.cross_axis for d in devs])
    # 1-sigma = typical (AN5551 Table 2 footnote); n = 4500 draws: 1.1 % standard error, bound 5 %
    np.testing.assert_allclose(bias.std(), 8.0, rtol=0.05)
    np.testing.assert_allclose(sens.std(), 0.02, rtol=0.05)
    np.testing.assert_allclose(tc.std(), 0.02, rtol=0.05)
    assert np.max(np.abs(tc)) <= 0.075  # clipped at the AN5551 maximum
    np.testing.assert_allclose(cross[:, [0, 0, 1, 1, 2, 2], [1, 2, 0, 2, 0, 1]].std(), 0.01, rtol=0.05)
    assert np.all(cross[:, [0, 1, 2], [0, 1, 2]] == 0.0)
    assert all(d.accel.noise_density_ug == (15.0, 15.0, 15.0) for d in devs[:5])
    dh = ErrorModel.typical("ism330dhcx", 1)
    assert dh.gyro.bias_rw_dps_per_rt_s == (2e-4,) * 3 and any(dh.gyro.bias_dps)
    pinned_dev = ErrorModel.typical("iis2iclx", 42, accel_bias_mg=(8, -8, 0))
    assert pinned_dev.accel.bias_mg == (8.0, -8.0, 0.0)
    assert pinned_dev.accel.sensitivity_error == a.accel.sensitivity_error  # the rest of the draw stays


def test_make_physics_from_config() -> None:
    for errors in ("typical", "ideal", "none"):
        s = SensorSettings(chip="ism330dhcx", emulator=EmulatorSettings(scenario="fixed", pitch_deg=20.0,
                                                                        errors=errors, seed=9))
        phys = make_physics(s)
        assert phys.chip == "ism330dhcx" and phys.seed == 9
        out = phys.sample(np.arange(2000) / 104.0, 104.0)
        p = math.degrees(math.asin(out.accel_g[:, 0].mean()))
        if errors == "none":
            assert np.all(np.ptp(out.accel_g, axis=0) < 1e-12)  # no noise: only float rounding
            assert p == pytest.approx(20.0, abs=1e-9)
        elif errors == "ideal":
            assert p == pytest.approx(20.0, abs=0.01)  # noise only: 60 µg·sqrt(83)/sqrt(2000) ≈ 0.001°
        np.testing.assert_allclose(phys.truth(np.array([0.0])).up, up_from_angles(20.0, 0.0), atol=1e-12)
    with pytest.raises(ValueError, match="unknown error model"):
        ErrorModel.from_name("bogus", "iis2iclx")
    with pytest.raises(ValueError, match="unknown chip"):
        ErrorModel.typical("lis3dh", 1)


def test_accel_errors_validate_their_fields() -> None:
    with pytest.raises(ValueError, match="accel_bias_mg: must be finite"):
        AccelErrors(bias_mg=(1.0, math.nan, 0.0))
    with pytest.raises(ValueError, match=">= 0"):
        AccelErrors(noise_density_ug=-1.0)
    assert AccelErrors(bias_mg=2.0).bias_mg == (2.0, 2.0, 2.0)


def test_docs_error_table_is_current() -> None:
    assert spec_table_markdown() in DOCS.read_text(encoding="utf-8"), \
        "docs/emulator.md: paste gatewayd.emulator.errors.spec_table_markdown() into it"
    assert all(spec.source for chip in SPECS.values() for spec in chip.values())
