"""Profiles: alarm state machine at its boundaries, leveling, rollover, solar target vs pvlib."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd.profiles.alarms import Alarm, AlarmLevel, AlarmSettings
from gatewayd.profiles.leveling import (
    Leveling,
    LevelingSettings,
    LevelWindow,
    SupportPoint,
    height_corrections,
)
from gatewayd.profiles.rollover import EVENTS_FILE, Rollover, RolloverSettings
from gatewayd.profiles.solar import (
    SolarSettings,
    SolarTracker,
    parse_utc,
    pvlib_angles,
    sun_position,
    tracker_angles,
)


def run(alarm: Alarm, samples: list[tuple[float, float]]) -> list[AlarmLevel]:
    return [alarm.update(t, v).level for t, v in samples]


W, T, OK = AlarmLevel.WARN, AlarmLevel.TRIP, AlarmLevel.OK


def test_thresholds_and_hysteresis_exact_at_the_boundaries() -> None:
    # binary fractions so that "exactly at" is exact in floating point
    a = Alarm(AlarmSettings(enabled=True, direction="above", warn=5.0, trip=10.0, hysteresis=0.5))
    seq = [4.9999, 5.0, 9.9999, 10.0, 9.75, 9.5, 9.4999, 4.5, 4.4999]
    assert run(a, [(i * 0.1, v) for i, v in enumerate(seq)]) == [OK, W, W, T, T, T, W, W, OK]


def test_below_and_abs_directions() -> None:
    b = Alarm(AlarmSettings(enabled=True, direction="below", warn=40.0, trip=20.0, hysteresis=5.0))
    assert run(b, [(0, 40.0001), (1, 40.0), (2, 20.0), (3, 25.0), (4, 25.0001), (5, 45.0), (6, 45.0001)]) == [
        OK,
        W,
        T,
        T,
        W,
        W,
        OK,
    ]
    c = Alarm(AlarmSettings(enabled=True, direction="abs", warn=5.0, trip=10.0, hysteresis=0.0))
    assert run(c, [(0, -4.9999), (1, -5.0), (2, -10.0), (3, 9.9999)]) == [OK, W, T, W]


def test_activation_and_release_delays_exact() -> None:
    a = Alarm(
        AlarmSettings(
            enabled=True,
            direction="above",
            warn=5.0,
            trip=10.0,
            hysteresis=1.0,
            activation_delay_s=0.5,
            release_delay_s=1.0,
        )
    )
    # above trip from t=0: still OK at 0.25 and at 0.4375 (< 0.5), TRIP exactly at t - t0 = 0.5
    assert run(a, [(0.0, 11.0), (0.25, 11.0), (0.4375, 11.0), (0.5, 11.0)]) == [OK, OK, OK, T]
    # a break of one sample restarts the count
    b = Alarm(a.settings)
    assert run(b, [(0.0, 11.0), (0.375, 11.0), (0.4375, 4.0), (0.5, 11.0), (0.9375, 11.0), (1.0, 11.0)]) == [
        OK,
        OK,
        OK,
        OK,
        OK,
        T,
    ]
    # release: must stay below trip - hysteresis (9) for 1.0 s; inside the band (9..10) restarts it
    seq = [(1.0, 8.0), (1.5, 9.5), (1.75, 8.0), (2.5, 8.0), (2.75, 8.0)]
    levels = run(b, seq)
    assert levels == [T, T, T, T, W]  # released at 2.75 = 1.75 + 1.0 (warn still active: 8 >= 5)
    assert b.state.trips == 1


def test_latched_trip_needs_reset_and_a_clear_value() -> None:
    a = Alarm(
        AlarmSettings(enabled=True, direction="above", warn=5.0, trip=10.0, hysteresis=0.0, latched=True)
    )
    assert run(a, [(0, 10.0), (1, 0.0)]) == [T, T]
    assert a.state.latched
    a.reset()
    assert run(a, [(2, 0.0)]) == [OK]
    assert run(a, [(3, 12.0)]) == [T]
    a.reset()  # reset while still above trip: stays tripped (and re-latches)
    assert run(a, [(4, 12.0), (5, 6.0)]) == [T, T]


def test_invalid_input_holds_or_fails_safe() -> None:
    a = Alarm(AlarmSettings(enabled=True, direction="above", warn=5.0, trip=10.0, activation_delay_s=1.0))
    run(a, [(0, 6.0), (1, 6.0)])  # WARN
    st = a.update(1.5, math.nan)
    assert st.level == W and st.fault
    assert a.update(2.0, 11.0).level == W  # the NaN stopped the count: a fresh 1 s starts at 2.0
    assert a.update(3.0, 11.0).level == T
    fs = Alarm(AlarmSettings(enabled=True, warn=5.0, trip=10.0, fail_safe=True))
    assert fs.update(0, math.nan).level == T


def test_leveling_reached_window_and_heights() -> None:
    s = LevelingSettings(
        enabled=True,
        deployed=LevelWindow(deadband_long_deg=0.1, deadband_lat_deg=0.1),
        stowed=LevelWindow(deadband_long_deg=2.0, deadband_lat_deg=2.0, warn_deg=8.0, trip_deg=10.0),
        settle_s=0.5,
        hysteresis_deg=0.05,
        supports=(
            SupportPoint("fl", 2.0, 1.0),
            SupportPoint("fr", 2.0, -1.0),
            SupportPoint("rl", -2.0, 1.0),
            SupportPoint("rr", -2.0, -1.0),
        ),
    )
    lv = Leveling(s)
    assert not lv.update(0.0, 0.1, -0.1).level_reached  # exactly on the deadband: inside, settle starts
    assert lv.update(0.5, 0.1, -0.1).level_reached  # settled for exactly 0.5 s
    assert lv.update(0.6, 0.15, 0.0).level_reached  # inside deadband + hysteresis: holds
    assert not lv.update(0.7, 0.1501, 0.0).level_reached
    # corrections: 1 deg longitudinal nose-up (+x high), 0.5 deg lateral (+y high); lift keeps min at 0
    corr = dict(height_corrections(s, 1.0, 0.5))
    hx, hy = 2.0 * math.sin(math.radians(1.0)), 1.0 * math.sin(math.radians(0.5))
    assert corr["rr"] == pytest.approx(2 * hx + 2 * hy, abs=1e-12) and corr["fl"] == 0.0
    assert corr["fr"] == pytest.approx(2 * hy, abs=1e-12)
    # after applying the corrections the four points are level (heights equal)
    h = {
        p.name: p.x_m * math.sin(math.radians(1.0)) + p.y_m * math.sin(math.radians(0.5)) + corr[p.name]
        for p in s.supports
    }
    assert max(h.values()) - min(h.values()) < 1e-12
    # machine state stowed: wider window, so 1.5 deg is level there but not deployed
    lv2 = Leveling(s)
    assert lv2.update(0.0, 1.5, 0.0).alarm.level == OK
    from dataclasses import replace

    lv2.reconfigure(replace(s, state="stowed", settle_s=0.0))
    assert lv2.update(1.0, 1.5, 0.0).level_reached


def test_rollover_bump_does_not_trip_sustained_slope_does(tmp_path) -> None:
    s = RolloverSettings(enabled=True, stability_lateral_deg=30.0)  # warn 40 %, trip 20 % after 0.5 s
    r = Rollover(s, str(tmp_path))
    dt = 0.01
    t = 0.0
    # 10 deg side slope (margin 66.7 %), a 0.3 s bump to 27 deg (margin 10 %): shorter than 0.5 s
    for k in range(300):
        lat = 27.0 if 100 <= k < 130 else 10.0
        rep = r.update(t, 0.0, lat, None, False)
        t += dt
        assert rep.alarm.level != T
    assert rep.margin_pct == pytest.approx(100 * (1 - 10 / 30), abs=1e-9)
    # sustained 25 deg (margin 16.7 %): trips once it persisted 0.5 s
    first = None
    for _ in range(100):
        rep = r.update(t, 0.0, 25.0, None, False)
        if rep.alarm.level == T and first is None:
            first = t
        t += dt
    assert first is not None and first - 3.0 == pytest.approx(0.5, abs=dt + 1e-9)
    assert rep.event_count == 1
    ev = json.loads((tmp_path / EVENTS_FILE).read_text())["events"]
    assert ev[0]["lateral_deg"] == 25.0 and ev[0]["margin_pct"] == pytest.approx(16.6667, abs=1e-3)
    # latched: back on the 10 deg slope it stays tripped; the log survives a restart
    assert r.update(t + 5, 0.0, 10.0, None, False).alarm.level == T
    assert Rollover(s, str(tmp_path)).log.events == ev
    # dynamic mode: lateral acceleration adds to the load angle, the rate comes from the slope's derivative
    d = Rollover(s)
    rep = d.update(0.0, 0.0, 10.0, (0.0, math.tan(math.radians(5.0)), 0.0), True)
    assert rep.lateral_deg == pytest.approx(15.0, abs=1e-9)
    for k in range(1, 200):  # rolling at 2 deg/s: the filtered rate converges to 2
        rep = d.update(k * 0.01, 0.0, 10.0 + 2.0 * k * 0.01, None, True)
    assert rep.roll_rate_dps == pytest.approx(2.0, abs=1e-6)


def test_solar_target_matches_pvlib_for_a_full_day() -> None:
    """Golden, Colorado (NREL), 21 June and 21 December 2026, every minute, backtracking on."""
    pytest.importorskip("pvlib")  # in the [test] extra; skipped only on a bare install

    for day in ("2026-06-21", "2026-12-21"):
        s = SolarSettings(
            enabled=True, latitude_deg=39.742, longitude_deg=-105.18, gcr=0.4, axis_tilt_deg=2.0
        )
        t = parse_utc(f"{day}T00:00:00Z") + np.arange(0.0, 86400.0, 60.0)
        zen, az = sun_position(t, s.latitude_deg, s.longitude_deg)
        ours, _ = tracker_angles(zen, az, s)
        ref = pvlib_angles(t, s)[0]  # pvlib's own sun position (SPA) and singleaxis backtracking
        assert np.array_equal(np.isnan(ours), np.isnan(ref))  # same sunrise/sunset minute
        day_rows = ~np.isnan(ref)
        assert day_rows.sum() > 500
        # acceptance: 0.1 deg (measured 0.035 deg max: NOAA vs SPA sun position, amplified ~2x by
        # the backtracking law near sunrise)
        assert np.max(np.abs(ours[day_rows] - ref[day_rows])) < 0.1
        bt = np.abs(ref[day_rows]) < 54.9  # backtracking happens on this day (flat at dawn, ramp to 55)
        assert bt.sum() > 20


def test_solar_tracker_modes_and_sign() -> None:
    s = SolarSettings(
        enabled=True, clock="sensor", clock_start_utc="2026-06-21T15:00:00Z", target_interval_s=0
    )
    tr = SolarTracker(s)
    morning = tr.update(0.0, 0.0, -30.0)  # 15:00 UTC = 08:00 MST, sun in the east
    assert morning.target_deg < 0 and morning.mode in ("tracking", "backtracking")
    assert morning.tracking_error_deg == pytest.approx(-30.0 - morning.target_deg)
    from dataclasses import replace

    tr.reconfigure(replace(s, clock_start_utc="2026-06-21T23:00:00Z"))  # 16:00 MST: west, positive
    assert tr.update(0.0, 0.0, 0.0).target_deg > 0
    tr.reconfigure(replace(s, wind_stow=True, stow_angle_deg=30.0))
    rep = tr.update(0.0, 0.0, 0.0)
    assert rep.mode == "wind_stow" and rep.target_deg == 30.0
    tr.reconfigure(replace(s, clock_start_utc="2026-06-21T08:00:00Z"))  # 01:00 MST: night
    assert tr.update(0.0, 0.0, 0.0).mode == "night"


def test_roll_rate_from_the_gyro_in_dynamic_mode(tmp_path: Path) -> None:
    """ISM330DHCX through the chip emulator, the driver, the EKF and the stage: a 20 deg roll in 2 s."""
    from gatewayd.config.load import apply_overrides
    from gatewayd.config.schema import Config
    from gatewayd.emulator import make_emulated_bus
    from gatewayd.emulator.kinematics import WithTemperature
    from gatewayd.emulator.physics import ErrorModel, SensorPhysics
    from gatewayd.emulator.scenarios import PoseTrajectory
    from gatewayd.emulator.temperature import ConstantTemperature
    from gatewayd.pipeline import Pipeline
    from gatewayd.profiles.stage import ProfileStage
    from gatewayd.sensors.clock import ManualClock
    from gatewayd.sensors.open import make_driver

    cfg = apply_overrides(
        Config(),
        {
            "gateway.state_dir": str(tmp_path),  # its own store (the default may be unreadable)
            "sensor.chip": "ism330dhcx",
            "sensor.odr_hz": 104.0,
            "estimator.mode": "dynamic",
            "sensor.emulator.errors": "ideal",
            "profiles.rollover.enabled": True,
            "profiles.rollover.rate_filter_hz": 5.0,
        },
        "<test>",
    )
    traj = PoseTrajectory.from_angles([0.0, 4.0, 6.0, 30.0], [0.0] * 4, [0.0, 0.0, 20.0, 20.0])
    clock = ManualClock()
    phys = SensorPhysics(
        WithTemperature(traj, ConstantTemperature(25.0)),
        ErrorModel.from_name("ideal", cfg.sensor.chip, 1),
        seed=1,
    )
    drv = make_driver(cfg.sensor, make_emulated_bus(cfg.sensor, clock, phys), clock)
    pipe, stage = Pipeline(cfg, drv.open()), ProfileStage(cfg.profiles, None, cfg.slope)
    t, rate, lat, acc = [], [], [], []
    for _ in range(80):
        clock.advance(0.1)
        for p in stage.update(pipe.update(drv.read_batch())).profile or ():
            t.append(p.t)
            rate.append(p.rollover.roll_rate_dps)
            lat.append(p.rollover.lateral_deg)
            acc.append(p.rollover.lateral_accel_g)
    drv.close()
    t, rate, lat = np.array(t), np.array(rate), np.array(lat)

    def roll_true(tt: np.ndarray) -> np.ndarray:  # the quintic ease of the keyframes, 20 deg over 4-6 s
        u = np.clip((tt - 4.0) / 2.0, 0.0, 1.0)
        return 20.0 * u**3 * (10 - 15 * u + 6 * u * u)

    # the sensor's time base starts when the driver opened the chip, the scenario's at clock 0: find
    # the offset from the angles themselves (1 ms grid), then compare rates on the same time base
    move = (t > 3.5) & (t < 6.5)
    offsets = np.arange(-0.1, 0.1, 0.001)
    delta = offsets[np.argmin([np.mean((lat[move] - roll_true(t[move] + d)) ** 2) for d in offsets])]
    tt = t + delta
    u = np.clip((tt - 4.0) / 2.0, 0.0, 1.0)
    true_rate = 10.0 * 30.0 * u**2 * (1 - u) ** 2  # peak 18.75 dps at 5 s
    filt = np.zeros_like(true_rate)  # the stage's first-order 5 Hz low-pass (time constant 32 ms)
    for i in range(1, len(t)):
        a = 1 - math.exp(-2 * math.pi * 5.0 * (t[i] - t[i - 1]))
        filt[i] = filt[i - 1] + a * (true_rate[i] - filt[i - 1])
    sel = t > 2.0  # after the EKF settled
    assert abs(delta) < 0.1 and np.nanmax(rate[sel]) == pytest.approx(18.75 * 0.99, abs=0.3)
    # bound: the backward difference (half a sample, 4.8 ms = 0.13 dps at the steepest 27 dps/s) plus
    # derivative noise (0.02 dps at rest, benchmarks/profiles.py) and the EKF's own lag
    err = np.abs(rate[sel] - filt[sel])
    assert err.max() < 0.3, err.max()
    # the rate integrates to the 20 deg turn
    dt = np.diff(t[sel])
    assert float(np.sum(rate[sel][1:] * dt)) == pytest.approx(20.0, abs=0.05)
    # at rest afterwards: lateral load angle 20 deg, no lateral acceleration
    rest = t > 7.0
    assert np.mean(np.array(lat)[rest]) == pytest.approx(20.0, abs=0.05)
    assert np.max(np.abs(np.array(acc)[rest])) < 0.005
