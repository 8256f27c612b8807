"""Dynamic mode wired end to end: emulator scenarios through the real chip model and driver,
`gatewayd run` with ``mode = "dynamic"``, and `gatewayd replay --mode dynamic` of a BROAD trial."""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gatewayd import geometry
from gatewayd.emulator import scenarios
from gatewayd.estimators.dynamic import DynamicTilt
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings
from gatewayd.estimators.result import ResultFlag
from tests.helpers import REPO_ROOT

ROOT = REPO_ROOT


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"gatewayd_bench_{name}",
                                                  ROOT / "benchmarks" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


emulated = _load("emulated")
broad = _load("broad")


def run_dynamic(r) -> tuple[np.ndarray, np.ndarray, DynamicTilt]:
    f = DynamicTilt(DynamicTiltSettings(), r.info)
    outs = [f.update(b) for b in r.batches]
    up = np.concatenate([o.up for o in outs])
    flags = np.concatenate([o.flags for o in outs])
    return broad.inclination_error_deg(up, r.up_true), flags, f


def test_shocks_scenario_is_a_fixed_pose_with_zero_net_velocity() -> None:
    scn = scenarios.Shocks(peak_g=10.0)
    t = np.arange(0.0, 1.4, 1e-4)
    tr = scn.truth(t)
    np.testing.assert_allclose(tr.up, np.broadcast_to(geometry.up_from_angles(12.0, -20.0), tr.up.shape),
                               atol=1e-12)
    assert np.abs(tr.rate_dps).max() == 0.0
    lin = tr.specific_force_g - tr.up
    assert np.linalg.norm(lin, axis=1).max() == pytest.approx(10.0, rel=1e-3)
    # push and stop: each 10 ms sine period integrates to zero velocity (no drift away)
    assert np.abs(lin.sum(axis=0) * 1e-4).max() < 1e-6
    with pytest.raises(ValueError, match="duration_s"):
        scenarios.Shocks(duration_s=1.0, period_s=0.5)


# Bounds: measured (benchmarks/fusion.py, 120 s; here 30 s, evaluated after 10 s) with margin, and the
# best peer's number for scale; each catches a regression to the old behaviour in brackets.
@pytest.mark.parametrize(("key", "bound", "why"), [
    ("vehicle", 3.0, "measured ~1.7-1.8 deg; every peer 4.8-7.5 deg (slow-path gate lost: ~6 deg)"),
    ("vibration", 0.03, "measured 0.006 deg, Mahony 0.006 (direct path lost: 0.6 deg)"),
    ("shocks", 0.03, "measured 0.006 deg, Mahony 0.14 (motion-bias runaway: 1.5-21 deg)"),
    ("tracker", 0.12, "measured ~0.05 deg, Madgwick 0.055 (direct path lost: 0.7 deg)"),
])
def test_emulator_scenario_through_chip_and_driver(key: str, bound: float, why: str) -> None:
    name, scn = next((n, s) for n, s in emulated.scenarios().items() if key in n)
    r = emulated.run_scenario(name, scn, 30.0, seed=7)
    assert np.all(np.diff(r.t) > 0) and r.info.has_gyro
    err, flags, f = run_dynamic(r)
    keep = r.t - r.t[0] >= 10.0
    rmse = math.sqrt(np.mean(err[keep] ** 2))
    assert rmse < bound, f"{name}: RMSE {rmse:.3f} deg >= {bound} ({why})"
    assert (flags & ResultFlag.DYNAMIC).all() and not (flags[keep] & ResultFlag.SETTLING).any()
    if key == "shocks":
        # the typical device's gyro bias is learnt, not run away (the old defect: 10-29 dps)
        # (10-29 dps). At a fixed pose only the part perpendicular to gravity is observable: it must be
        # learnt to the noise level (0.07 dps over 30 s: mdps; bound 0.02 dps); the part along gravity
        # is not observable and must just stay within its prior (2 dps 1-sigma) instead of running away.
        d = np.subtract(f.gyro_bias_dps, emulated.device_model(7).gyro.bias_dps)
        up = r.up_true[-1]
        along = float(d @ up)
        assert np.linalg.norm(d - along * up) < 0.02, d
        assert abs(along) < 1.0, d


def _cfg(tmp_path: Path, extra: str = "") -> Path:
    p = tmp_path / "gatewayd.toml"
    p.write_text(f"""
[gateway]
state_dir = "{tmp_path}"
[sensor]
chip = "ism330dhcx"
address = 0x6B
odr_hz = 416
accel_full_scale_g = 16.0
gyro_full_scale_dps = 4000.0
{extra}
[estimator]
mode = "dynamic"
""")
    return p


def test_gatewayd_run_in_dynamic_mode(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path, """
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "fixed"
pitch_deg = 10.0
roll_deg = -20.0
errors = "ideal"
seed = 3
speed = 5.0
[outputs.jsonlines]
path = "-"
rate_hz = 10.0
[outputs.modbus]
enabled = false
[outputs.zenoh]
enabled = false
""")
    proc = subprocess.Popen([sys.executable, "-m", "gatewayd", "run", "--config", str(cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[dict] = []
    try:
        assert proc.stdout is not None
        for raw in proc.stdout:
            d = json.loads(raw)
            if d["valid"]:
                lines.append(d)
            if len(lines) >= 20:
                break
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert len(lines) == 20, err
    for d in lines:
        assert d["mode"] == "dynamic" and "DYNAMIC" in d["flag_names"]
        # ideal device, 1.6 mg accel noise through the direct path: ~0.02 deg; 0.3 deg catches a frame,
        # sign or unit error (those are degrees)
        assert abs(d["pitch_deg"] - 10.0) < 0.3 and abs(d["roll_deg"] + 20.0) < 0.3, d
        assert len(d["quaternion"]) == 4 and len(d["gyro_bias_dps"]) == 3
        g, lin = np.array(d["gravity_g"]), np.array(d["linear_accel_g"])
        assert np.linalg.norm(g) == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(lin) < 0.02  # at rest: only noise and quantisation (mg)
        assert 0.0 < d["error_deg"] < 1.0


def test_replay_of_a_broad_trial_matches_the_benchmark(tmp_path: Path) -> None:
    path = broad.find_trial("24_")
    if path is None:
        pytest.skip(f"BROAD trial 24 not found in {broad.broad_dir()} (set GATEWAYD_BROAD_DIR)")
    tr = broad.load_trial(path).segment(0.0, 60.0)
    src = tmp_path / "in.csv"
    with src.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "ax", "ay", "az", "gx", "gy", "gz"])
        for i in range(len(tr.t)):
            w.writerow([repr(float(tr.t[i])), *(repr(float(v)) for v in tr.accel_g[i]),
                        *(repr(float(v)) for v in tr.gyro_dps[i])])
    out = tmp_path / "out.csv"
    cfg = _cfg(tmp_path)
    rc = subprocess.run([sys.executable, "-m", "gatewayd", "replay", str(src), "-o", str(out), "--config",
                         str(cfg), "--mode", "dynamic"], capture_output=True, text=True, timeout=60)
    assert rc.returncode == 0, rc.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True)
    up_replay = np.stack([rows["up_x"], rows["up_y"], rows["up_z"]], axis=1)
    fusion = _load("fusion")
    case = fusion.Case(tr.name, "BROAD", tr.fs, tr.t, tr.accel_g, tr.gyro_dps, tr.up_ref, tr.mask)
    up_bench = fusion.run_ours(case)
    assert up_replay.shape == up_bench.shape
    # the replay derives the ODR from the median interval (equal to fs within 1e-12) and prints 9 digits
    assert np.abs(up_replay - up_bench).max() < 1e-7
    e_r = broad.error_stats(broad.inclination_error_deg(up_replay, tr.up_ref), tr.mask)
    e_b = broad.error_stats(broad.inclination_error_deg(up_bench, tr.up_ref), tr.mask)
    assert e_r["rmse"] == pytest.approx(e_b["rmse"], abs=1e-6)
