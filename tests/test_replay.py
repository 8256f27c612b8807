"""`gatewayd replay`: a CSV round trip through the real CLI, chunking, flags, and bad input."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gatewayd import replay as rp
from gatewayd.config.schema import Config, EstimatorSettings, SensorSettings
from gatewayd.estimators.result import ResultFlag

ODR = 104.0
SIGMA = 1e-3  # g, the noise written into the test CSVs
TOML = """
[sensor]
chip = "{chip}"
odr_hz = 104
accel_full_scale_g = 2.0

[estimator]
average_samples = {n}
"""


def trajectory(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A slow sweep: pitch +-20 deg over 60 s, roll 15 +- 25 deg over 45 s; times and true up vectors."""
    t = np.arange(n) / ODR
    p = np.radians(20.0 * np.sin(2 * np.pi * t / 60.0))
    r = np.radians(15.0 + 25.0 * np.cos(2 * np.pi * t / 45.0))
    up = np.column_stack([np.sin(p), np.cos(p) * np.sin(r), np.cos(p) * np.cos(r)])
    return t, up, np.column_stack([np.degrees(p), np.degrees(r)])


def write_csv(path: Path, t: np.ndarray, a: np.ndarray, axes: int = 3, extra: str = "") -> None:
    names = ["t", "ax", "ay"] + (["az"] if axes == 3 else []) + ["temp"]
    with open(path, "w", encoding="utf-8") as f:
        f.write(",".join(names) + (",pitch_true" if extra else "") + "\n")
        for i in range(len(t)):
            cells = [f"{t[i]:.6f}"] + [f"{v:.7f}" for v in a[i, :axes]] + ["25.0"]
            f.write(",".join(cells) + (",0" if extra else "") + "\n")


def read_out(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def noisy(up: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    noise = np.clip(rng.normal(0.0, SIGMA, up.shape), -5 * SIGMA, 5 * SIGMA)  # truncated at 5 sigma
    return up + noise, noise


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "GATEWAYD_CONFIG"}
    return subprocess.run([sys.executable, "-m", "gatewayd", "replay", *map(str, args)], capture_output=True,
                          text=True, timeout=60, env=env, check=False)


def test_cli_round_trip_3axis(tmp_path: Path) -> None:
    n_avg = 4
    t, up, truth = trajectory(3000)
    a, _ = noisy(up, seed=1)
    src, out, cfg = tmp_path / "in.csv", tmp_path / "out.csv", tmp_path / "gw.toml"
    write_csv(src, t, a, extra="truth")  # an extra column is ignored
    cfg.write_text(TOML.format(chip="ism330dhcx", n=n_avg))
    proc = run_cli(src, "-o", out, "--config", cfg)
    assert proc.returncode == 0, proc.stderr
    o = read_out(out)
    assert list(o)[:8] == ["t", "pitch_deg", "roll_deg", "inclination_deg", "up_x", "up_y", "up_z", "valid"]
    assert {"theta_deg", "psi_deg", "phi_deg", "tilt_asin_deg", "tilt_acos_deg", "tilt_atan_deg",
            "error_deg", "flags"} <= set(o)
    np.testing.assert_allclose(o["t"], t, atol=1e-6)
    ok = o["valid"] == 1
    np.testing.assert_array_equal(ok, np.arange(len(t)) >= n_avg - 1)  # settling rows only
    # Bound: the average of 4 truncated-noise vectors is at most 5*sqrt(3)*SIGMA long, which tilts the
    # direction by at most asin(that / (1 - that)); the moving average also lags the sweep by 1.5
    # samples at <= 2.1 deg/s on pitch, 3.5 deg/s on roll (0.03 / 0.05 deg); CSV rounding is 1e-7 g.
    tilt = math.degrees(math.asin(5 * math.sqrt(3) * SIGMA / (1 - 5 * math.sqrt(3) * SIGMA)))
    lag_p = 1.5 / ODR * 20.0 * 2 * math.pi / 60.0
    lag_r = 1.5 / ODR * 25.0 * 2 * math.pi / 45.0
    assert np.all(np.abs(o["pitch_deg"][ok] - truth[ok, 0]) <= tilt + lag_p)
    cosp = np.cos(np.radians(np.abs(truth[ok, 0]) + tilt))
    assert np.all(np.abs(o["roll_deg"][ok] - truth[ok, 1]) <= np.degrees(np.arcsin(np.radians(tilt) / cosp))
                  + lag_r)
    np.testing.assert_allclose(np.linalg.norm(np.column_stack([o["up_x"], o["up_y"], o["up_z"]]), axis=1),
                               1.0, atol=1e-8)
    # the replay must equal the in-process pipeline on the same data (to the CSV's 6 decimals)
    direct = tmp_path / "direct.csv"
    cfg_obj = Config(sensor=SensorSettings(chip="ism330dhcx", odr_hz=104.0),
                     estimator=EstimatorSettings(average_samples=n_avg))
    assert rp.replay_csv(src, direct, cfg_obj) == 0
    d = read_out(direct)
    for k in o:
        np.testing.assert_array_equal(o[k], d[k])


def test_2axis_csv_and_chunking(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t, up, truth = trajectory(1000)
    a, _ = noisy(up, seed=2)
    src = tmp_path / "in.csv"
    write_csv(src, t, a, axes=2)
    cfg = Config(sensor=SensorSettings(chip="iis2iclx", odr_hz=104.0))
    assert rp.replay_csv(src, tmp_path / "whole.csv", cfg) == 0
    monkeypatch.setattr(rp, "CHUNK_ROWS", 77)  # many chunks: same result, rows in order
    assert rp.replay_csv(src, tmp_path / "chunked.csv", cfg) == 0
    w, c = read_out(tmp_path / "whole.csv"), read_out(tmp_path / "chunked.csv")
    for k in w:
        np.testing.assert_allclose(c[k], w[k], rtol=0, atol=2e-6)  # last printed digit
    assert np.all(w["up_z"] >= 0.0) and np.all(w["valid"] == 1)
    # 2-axis pitch = asin(x): 5 sigma of x at |x| <= sin 20 deg, sigma/(g cos) plus the clip margin
    bound = math.degrees(5 * SIGMA / math.sqrt(1 - (math.sin(math.radians(20)) + 5 * SIGMA) ** 2))
    assert np.all(np.abs(w["pitch_deg"] - truth[:, 0]) <= bound + 1e-6)


def test_gap_saturation_and_temperature_flags(tmp_path: Path) -> None:
    t, up, _ = trajectory(40)
    t = t.copy()
    t[20:] += 0.5  # a 0.5 s hole before row 20
    a = up.copy()
    a[30] = [2.0, 0.0, 0.0]  # full scale
    src = tmp_path / "in.csv"
    write_csv(src, t, a)
    lines = src.read_text().splitlines()
    lines[1 + 35] = lines[1 + 35].rsplit(",", 1)[0] + ",110.0"  # above 105 degC
    src.write_text("\n".join(lines) + "\n")
    cfg = Config(sensor=SensorSettings(chip="ism330dhcx"))
    assert rp.replay_csv(src, tmp_path / "o.csv", cfg, range_g=2.0) == 0  # the recorder's range, given
    o = read_out(tmp_path / "o.csv")
    flags = o["flags"].astype(int)
    gap = (flags & ResultFlag.TIMESTAMP_GAP) != 0
    sat = (flags & ResultFlag.SATURATED) != 0
    hot = (flags & ResultFlag.TEMPERATURE_RANGE) != 0
    np.testing.assert_array_equal(np.flatnonzero(gap), [20])
    np.testing.assert_array_equal(np.flatnonzero(sat), [30])
    np.testing.assert_array_equal(np.flatnonzero(hot), [35])
    np.testing.assert_array_equal(np.flatnonzero(o["valid"] == 0), [30, 35])  # a gap alone stays valid


BAD_CASES = [
    ("t,ax,az\n0,0,1\n0.01,0,1\n", r"in\.csv:1: missing column 'ay'"),
    ("t,ax,ay,az\n0,0,0,1\n0.01,abc,0,1\n", r"in\.csv:3: column 'ax': 'abc' is not a number"),
    ("t,ax,ay,az\n0,0,0,1\n0.01,0,,1\n", r"in\.csv:3: column 'ay': '' is not a number"),
    ("t,ax,ay,az\n0,0,0,1\n0.01,0,0,1\n0.01,0,0,1\n", r"in\.csv:4: column 't': '0\.01' is not after"),
    ("t,ax,ay,az\n0,0,0,1\n0.01,0,0\n", r"in\.csv:3: expected 4 columns"),
    ("t,ax,ay,az\n0,0,0,1\n0.01,nan,0,1\n", r"in\.csv:3: column 'ax': 'nan' is not a finite number"),
    ("t,ax,ay,gx\n0,0,0,1\n0.01,0,0,1\n", r"in\.csv:1: gyro columns need all of gx, gy, gz"),
    ("t,ax,ay,ax\n0,0,0,0\n", r"in\.csv:1: column 'ax' appears twice"),
    ("t,ax,ay\n0,0,0\n", r"in\.csv: needs at least 2 samples"),
    ("", r"in\.csv: empty file"),
]


@pytest.mark.parametrize(("text", "message"), BAD_CASES)
def test_bad_input_is_named_and_leaves_no_output(tmp_path: Path, text: str, message: str) -> None:
    src, out = tmp_path / "in.csv", tmp_path / "out.csv"
    src.write_text(text)
    with pytest.raises(rp.ReplayError, match=message):
        rp.replay_csv(src, out, Config())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]  # no output, no temp file


def test_late_error_keeps_previous_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t, up, _ = trajectory(500)
    src, out = tmp_path / "in.csv", tmp_path / "out.csv"
    write_csv(src, t, up)
    lines = src.read_text().splitlines()
    lines[450] = lines[450].replace("25.0", "warm")  # line 451, after several chunks were written
    src.write_text("\n".join(lines) + "\n")
    out.write_text("previous result\n")
    monkeypatch.setattr(rp, "CHUNK_ROWS", 100)
    with pytest.raises(rp.ReplayError, match=r"in\.csv:451: column 'temp': 'warm'"):
        rp.replay_csv(src, out, Config())
    assert out.read_text() == "previous result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv", "out.csv"]


def test_cli_bad_input_exit_code_2(tmp_path: Path) -> None:
    src, out = tmp_path / "in.csv", tmp_path / "out.csv"
    src.write_text("t,ax,ay,az\n0,0,0,1\n0.01,0,zero,1\n")
    proc = run_cli(src, "-o", out)
    assert proc.returncode == 2
    assert f"{src}:3: column 'ay': 'zero' is not a number" in proc.stderr
    assert not out.exists()


def test_sensor_info_from_config_and_file(tmp_path: Path) -> None:
    cfg = Config(sensor=SensorSettings(chip="iis2iclx", accel_full_scale_g=0.5, lpf2_divisor=10))
    t = np.arange(50) / 208.0
    si = rp.sensor_info(cfg, tmp_path / "x.csv", t, axes=2, has_gyro=False)
    assert si.odr_hz == pytest.approx(208.0) and si.accel_axes == 2 and not si.has_gyro
    assert si.accel_sensitivity_g_per_lsb == pytest.approx(0.015e-3)  # IIS2ICLX at 0.5 g
    assert si.bandwidth_hz == pytest.approx(20.8)


def test_replay_runs_the_profiles(tmp_path: Path) -> None:
    """`gatewayd replay` runs the same chain as the daemon, profiles included: with an alarm on the
    pitch the output carries the profile columns, and the alarm level follows the replayed pitch."""
    t, up, truth = trajectory(6240)  # 60 s: pitch sweeps +-20 deg once
    a, _ = noisy(up, seed=3)
    src, out, cfg = tmp_path / "in.csv", tmp_path / "out.csv", tmp_path / "gw.toml"
    write_csv(src, t, a)
    cfg.write_text(TOML.format(chip="iis2iclx", n=1) + """
[profiles.alarms.pitch]
enabled = true
warn = 10.0
trip = 15.0
hysteresis = 0.5
""")
    proc = run_cli(src, "-o", out, "--config", cfg)
    assert proc.returncode == 0, proc.stderr
    o = read_out(out)
    assert {"slope_long_deg", "slope_lat_deg", "alarm_level", "warn_bits", "trip_bits",
            "alarm_pitch"} <= set(o)
    level, pitch = o["alarm_pitch"], np.abs(truth[:, 0])
    # Bounds: the replayed pitch is within ~0.3 deg of the truth (5-sigma noise on 1 g, see above), and
    # the hysteresis is 0.5 deg, so 1 deg away from a threshold the level is decided by the truth alone.
    assert np.all(level[pitch > 16.0] == 2)  # TRIP
    assert np.all(level[(pitch > 11.0) & (pitch < 14.0)] >= 1)  # at least WARN (TRIP holds to 14.5 down)
    rising = np.r_[True, np.diff(pitch) > 0]
    assert np.all(level[(pitch > 11.0) & (pitch < 14.0) & rising] == 1)  # WARN on the way up
    assert np.all(level[pitch < 9.0] == 0)  # OK
    assert np.all(o["alarm_level"] == level)  # the only enabled alarm decides the overall level
    np.testing.assert_allclose(o["slope_long_deg"], o["theta_deg"], atol=1e-6)  # dual_plane, no offsets


def test_replay_without_profiles_has_no_profile_columns(tmp_path: Path) -> None:
    t, up, _ = trajectory(300)
    src, out, cfg = tmp_path / "in.csv", tmp_path / "out.csv", tmp_path / "gw.toml"
    write_csv(src, t, up)
    cfg.write_text(TOML.format(chip="iis2iclx", n=1))
    assert run_cli(src, "-o", out, "--config", cfg).returncode == 0
    assert not {"alarm_level", "slope_long_deg"} & set(read_out(out))


def write_imu_csv(path: Path, t: np.ndarray, a: np.ndarray, g: np.ndarray | None) -> None:
    names = ["t", "ax", "ay", "az"] + (["gx", "gy", "gz"] if g is not None else [])
    rows = np.column_stack([t, a] + ([g] if g is not None else []))
    np.savetxt(path, rows, delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def fast_rotation(n: int, shocks: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll +-60 deg at 0.5 Hz about x, optionally with 3 g shocks on x (a BROAD 'fast' trial's kind of
    motion): the gyro reaches 188 dps, the accel 3 g; times, accel (g), gyro (dps)."""
    t = np.arange(n) / ODR
    roll = np.radians(60.0) * np.sin(2 * np.pi * 0.5 * t)
    rate = np.degrees(np.radians(60.0) * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t))
    a = np.column_stack([np.zeros(n), np.sin(roll), np.cos(roll)])
    if shocks:
        a[(t % 2.0) < 0.05, 0] = 3.0  # short 3 g shocks along x
    g = np.column_stack([rate, np.zeros(n), np.zeros(n)])
    return t, a, g


def test_gyro_csv_on_the_default_config_replays_as_the_6_axis_chip(tmp_path: Path) -> None:
    # Issue 17: gx/gy/gz on the default (IIS2ICLX) config was a KeyError, --mode dynamic was refused.
    t, a, g = fast_rotation(1040)
    src = tmp_path / "imu.csv"
    write_imu_csv(src, t, a, g)
    for mode in ("static", "dynamic"):
        out = tmp_path / f"{mode}.csv"
        proc = run_cli(src, "-o", out, "--mode", mode)
        assert proc.returncode == 0, proc.stderr
        assert "Traceback" not in proc.stderr
        assert "gx, gy, gz columns: replayed as ism330dhcx" in proc.stderr
        summary = proc.stderr.splitlines()[-1]
        assert summary.startswith(f"replay {src}: 1040 samples, 104 Hz, 3-axis accel + gyro as ism330dhcx, "
                                  "0 gaps, saturation not checked"), summary
        o = read_out(out)
        # no range given: the 3 g shocks and 188 dps are not 'saturated' against the config's +-2 g
        assert not np.any(o["flags"].astype(int) & ResultFlag.SATURATED)
    truth = np.degrees(np.arctan2(a[:, 1], a[:, 2]))
    quiet = (t % 2.0) > 0.3  # away from the shocks (their 3 g on x is not a tilt)
    o = read_out(tmp_path / "static.csv")
    assert np.abs(o["roll_deg"] - truth)[quiet].max() < 1e-3  # noise-free input: the formula exactly
    # dynamic on the same motion without shocks: the EKF follows the 60 deg swing at 188 dps within 5 deg
    # after 2 s (measured ~2.7 deg in the first 2 s, ~1.5 deg later: the gyro bias settling)
    t, a, g = fast_rotation(1040, shocks=False)
    write_imu_csv(src, t, a, g)
    proc = run_cli(src, "-o", tmp_path / "dynamic.csv", "--mode", "dynamic")
    assert proc.returncode == 0, proc.stderr
    d = read_out(tmp_path / "dynamic.csv")
    assert np.isfinite(d["qw"]).all() and d["valid"][t > 2.0].all()  # valid once settled
    truth = np.degrees(np.arctan2(a[:, 1], a[:, 2]))
    assert np.abs(d["roll_deg"] - truth)[t > 2.0].max() < 5.0


def test_saturation_only_where_the_range_is_given(tmp_path: Path) -> None:
    t, a, g = fast_rotation(520)
    src = tmp_path / "imu.csv"
    write_imu_csv(src, t, a, g)
    out = tmp_path / "o.csv"
    proc = run_cli(src, "-o", out, "--range-g", "2", "--range-dps", "250")
    assert proc.returncode == 0, proc.stderr
    shocks = int(np.count_nonzero(a[:, 0] >= 2.0))
    assert shocks > 0
    # gyro peak 188 dps < 250: only the accel shocks count
    assert proc.stderr.splitlines()[-1].endswith(f", 0 gaps, {shocks} saturated (at ±2 g / ±250 dps)")
    sat = (read_out(out)["flags"].astype(int) & ResultFlag.SATURATED) != 0
    np.testing.assert_array_equal(np.flatnonzero(sat), np.flatnonzero(a[:, 0] >= 2.0))
    proc = run_cli(src, "-o", out, "--range-g", "16", "--range-dps", "125")  # 188 dps beyond 125
    assert proc.returncode == 0, proc.stderr
    over = int(np.count_nonzero(np.abs(g[:, 0]) >= 125.0))
    assert proc.stderr.splitlines()[-1].endswith(f", {over} saturated (at ±16 g / ±125 dps)")


@pytest.mark.parametrize(("toml", "args", "message"), [
    ('[sensor]\nchip = "ism330dhcx"\n', ("--mode", "dynamic"),
     "dynamic mode needs the gyro readings, and the CSV has no gx, gy, gz columns (use --mode static)"),
    ("", ("--chip", "ism330dhcx", "--range-dps", "500"),
     "--range-dps 500: the CSV has no gx, gy, gz columns"),
    ("", ("--range-g", "5"), "sensor.accel_full_scale_g = 5.0: expected one of"),
])
def test_replay_option_conflicts_exit_2(tmp_path: Path, toml: str, args: tuple[str, ...],
                                        message: str) -> None:
    t, up, _ = trajectory(50)
    src = tmp_path / "accel.csv"
    write_imu_csv(src, t, up, None)
    cfg = tmp_path / "c.toml"
    cfg.write_text(toml)
    proc = run_cli(src, "-o", tmp_path / "o.csv", "--config", cfg, *args)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert "chip iis2iclx" not in proc.stderr and "has none" not in proc.stderr  # the file lacks the gyro
    assert "Traceback" not in proc.stderr and not (tmp_path / "o.csv").exists()


def test_chip_without_gyro_for_gyro_columns_exits_2(tmp_path: Path) -> None:
    t, a, g = fast_rotation(50)
    src = tmp_path / "imu.csv"
    write_imu_csv(src, t, a, g)
    proc = run_cli(src, "-o", tmp_path / "o.csv", "--chip", "iis2iclx")
    assert proc.returncode == 2
    assert "--chip iis2iclx has no gyro, but the CSV has gx, gy, gz columns" in proc.stderr
