"""2-axis runtime calibration + reference in the running daemon, over drawn devices (issue 15).

Each device is an emulated IIS2ICLX with ``errors = "typical"`` and its own seed (every AN5551 Table 2
term drawn from the data file), replaying a stepped turn in the sensing plane (24 stops of 15 deg,
1 s still each), then still at 0 deg, then turned to 180 deg. Everything goes through the command
layer: ``calibration_start`` / ``calibration_stop`` (the runtime fit), ``calibration_reference
{angle_deg: 0}`` and ``{angle_deg: 180, reversal: true}``. The error is measured independently of the
estimate, as in tests/calibration_population.py: the device model's reading at every 5 deg of a turn
through the *stored* record's correction, the eq. 3 angle against the pose.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd.calibration import store
from gatewayd.calibration.runtime2d import cross_axis_max, unobservable_rotation_bound_deg
from gatewayd.calibration.stage import CalibrationStage, settings_from_record
from gatewayd.commands import CommandError, CommandErrorKind
from gatewayd.config.load import loads_config
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests import calibration_population as pop
from tests.support.daemon import Collect, stop

SEEDS = range(4000, 4012)  # 12 devices: ~4 s each
START_S, MOVE_S, DWELL_S, STOPS = 3.0, 0.5, 1.0, 24
TURN_END_S = START_S + STOPS * (MOVE_S + DWELL_S)  # back at 0 deg
HOLD_S = 16.0  # still at 0 deg, then at 180 deg: 0.8 s of wall time each at speed 20
AT_180_S = TURN_END_S + HOLD_S + 2.0  # 2 s from 0 to 180 deg


def plane_pose(angle_deg: float) -> tuple[float, float]:
    """(pitch, roll) whose up vector is (sin a, cos a, 0): the sensing-plane angle a of eq. 3."""
    a = (angle_deg + 180.0) % 360.0 - 180.0
    if abs(a) <= 90.0:
        return a, 90.0
    return (180.0 - a if a > 0 else -180.0 - a), -90.0


def turn_csv(path: Path) -> Path:
    keys = [(0.0, 0.0), (START_S, 0.0)]
    for i in range(STOPS):
        t0 = START_S + i * (MOVE_S + DWELL_S)
        keys += [(t0 + MOVE_S, 15.0 * (i + 1)), (t0 + MOVE_S + DWELL_S, 15.0 * (i + 1))]
    keys += [(TURN_END_S + HOLD_S, 360.0), (AT_180_S, 540.0), (AT_180_S + HOLD_S, 540.0)]
    rows = ["t,pitch_deg,roll_deg"]
    for (ta, aa), (tb, ab) in itertools.pairwise(keys):
        # dense rows: the pose is interpolated in the angle, not in pitch/roll
        for t in np.arange(ta, tb, 0.02):
            p, r = plane_pose(aa + (ab - aa) * (t - ta) / (tb - ta))
            rows.append(f"{t:.3f},{p:.5f},{r:.5f}")
    p, r = plane_pose(keys[-1][1])
    rows.append(f"{keys[-1][0]:.3f},{p:.5f},{r:.5f}")
    path.write_text("\n".join(rows) + "\n")
    return path


def config(state: Path, replay: Path, seed: int) -> str:
    return f"""
[gateway]
state_dir = "{state}"
[sensor]
chip = "iis2iclx"
odr_hz = 26
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "replay"
replay_file = "{replay}"
errors = "typical"
seed = {seed}
speed = 20
[calibration.runtime]
min_collection_s = 10000
[outputs.jsonlines]
enabled = false
[outputs.modbus]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.canopen]
enabled = false
"""


def wrap180(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


async def until_still_at(out: Collect, angle_deg: float, after: int = 0, n: int = 8,
                         tol_deg: float = 6.0, timeout_s: float = 20.0) -> int:
    """Wait until the last ``n`` results (from index ``after`` on) read ``angle_deg`` within ``tol_deg``
    (6 deg: the uncalibrated error is < 3.5 deg, the next stop 15 deg away); the index of the newest.

    Phases are found from the readings, not from the results' sensor time: on a loaded machine the
    emulated chip's FIFO may overrun at speed 20 and the sensor time then lags the scenario's."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while True:
        rs = out.results[after:][-n:]
        if len(rs) == n and all(abs(wrap180(r.tilt_atan_deg - angle_deg)) < tol_deg for r in rs):
            return len(out.results) - 1
        assert loop.time() < end, f"never still at {angle_deg} deg: last {[r.tilt_atan_deg for r in rs]}"
        await asyncio.sleep(0.01)


def stored_error_deg(state: Path, seed: int) -> float:
    rec = store.load(state)
    assert rec is not None
    return pop.worst_error_deg(pop.device(seed), CalibrationStage(settings_from_record(rec)), [25.0])


async def run_device(tmp: Path, replay: Path, seed: int) -> dict[str, float]:
    state = tmp / f"state{seed}"
    state.mkdir()
    out = Collect()
    d = Daemon(loads_config(config(state, replay, seed), "<test>"), None, notifier=Notifier(env={}),
               outputs=[("collect", out, 0.0)])
    task = asyncio.create_task(d.run(install_signals=False))
    try:
        await asyncio.wait_for(d.ready.wait(), 5.0)
        gw = out.gateway
        await gw.command("calibration_start", {"method": "runtime"}, source="test")
        # 200..340 deg: the last 140 deg of the turn, ~0.5 s of wall time (one reading marks it)
        late = await until_still_at(out, 270.0, n=1, tol_deg=70.0)
        await until_still_at(out, 0.0, after=late)  # the turn is done: still at 0 deg
        await asyncio.sleep(0.1)  # a further 4 s still at 0 deg
        res = await gw.command("calibration_stop", {}, source="test")
        assert res["applied"] is True and res["quality"] in ("OK", "GOOD"), res
        rec = store.load(state)
        assert rec is not None and rec.method == "runtime2d"
        bound = unobservable_rotation_bound_deg(cross_axis_max("iis2iclx"))
        # what the fit cannot see, said with the configured accuracy: reference proposed
        assert rec.notes["unobservable_deg"] == pytest.approx(bound, abs=1e-3)
        assert rec.notes["accuracy_deg"] == 0.05 and rec.notes["reference_needed"] is True
        assert "calibration_reference" in res["message"]
        runtime = stored_error_deg(state, seed)
        ref = await gw.command("calibration_reference", {"angle_deg": 0.0}, source="test")
        assert ref["reference"]["angle_deg"] == 0.0
        referenced = stored_error_deg(state, seed)
        await until_still_at(out, 180.0, after=len(out.results))
        await asyncio.sleep(0.1)
        rev = await gw.command("calibration_reference", {"angle_deg": 180.0, "reversal": True}, source="test")
        reversed_ = stored_error_deg(state, seed)
        assert store.load(state).accel.frame_rotation_deg == pytest.approx(rev["rotation_deg"])
        # the rotation found is the y-seeing-x cross-axis (triangular frame) within the fit's rest
        c_yx = pop.device(seed).accel.cross_axis[1][0]
        assert abs(rev["rotation_deg"]) == pytest.approx(abs(math.degrees(math.atan(c_yx))), abs=0.03)
        # a reversal without a matching first pose is refused, with the reason
        with pytest.raises(CommandError) as err:
            await gw.command("calibration_reference", {"angle_deg": 90.0, "reversal": True}, source="test")
        assert err.value.kind is CommandErrorKind.DENIED and "+ 180" in str(err.value)
        return {"runtime": runtime, "bound": bound, "reference": referenced, "reversal": reversed_}
    finally:
        await stop(d, task)


async def test_runtime_then_reference_through_the_daemon_on_drawn_devices(tmp_path: Path) -> None:
    replay = turn_csv(tmp_path / "turn.csv")
    rows = [await run_device(tmp_path, replay, seed) for seed in SEEDS]
    runtime = np.array([r["runtime"] for r in rows])
    # the stated bound (atan(cross-axis max) + 0.03 deg) holds on every drawn device; the runtime fit
    # alone is well above the configured accuracy on a typical device (0.57 deg at 1 sigma)
    assert np.all(runtime <= rows[0]["bound"]), runtime
    assert np.median(runtime) > 0.1
    # issue 15 / the brief: after the reference (one pose at 0 deg) <= 0.05 deg over the turn on
    # every device; the reversal (0 and 180 deg) also cancels the offset the fit left
    ref = np.array([r["reference"] for r in rows])
    rev = np.array([r["reversal"] for r in rows])
    assert np.all(ref <= 0.05), ref
    assert np.all(rev <= 0.05), rev


def test_reference_refusals_and_the_stored_rotation(tmp_path: Path) -> None:
    """The stage says why a reference cannot be taken, and the store keeps (and checks) the rotation."""
    from gatewayd.calibration.reference import ReferenceError
    from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, StoreError
    from gatewayd.emulator.scenarios import FixedPose, PoseTrajectory
    from gatewayd.geometry import plane_matrix
    from tests.calibration_rig import rig

    m = pop.device(4100)
    r = rig(PoseTrajectory.from_keyframes([0.0, 1.0], plane_matrix(np.array([0.0, 0.0]))), m, seed=5)
    stage = CalibrationStage(info=r.info, state_dir=str(tmp_path))
    with pytest.raises(ReferenceError, match="samples of the last"):
        stage.reference(0.0)  # nothing seen yet
    for b in r.read(2.0):
        stage.update(b)
    with pytest.raises(ReferenceError, match="more than a frame rotation"):
        stage.reference(30.0)  # the device is at 0 deg: the wrong angle given
    with pytest.raises(ReferenceError, match="take the reference at the first angle first"):
        stage.reference(180.0, reversal=True)
    res = stage.reference(0.0)  # uncalibrated: the rotation is the raw reading's angle error
    raw = np.mean(np.concatenate([b.accel_g[:, :2] for b in r.read(1.0)]), axis=0)
    assert res["rotation_deg"] == pytest.approx(math.degrees(math.atan2(raw[0], raw[1])), abs=0.01)
    rec = store.load(tmp_path)
    assert rec is not None and rec.method == "reference"
    assert rec.accel.frame_rotation_deg == pytest.approx(res["rotation_deg"])
    # after it the reading at 0 deg is 0 (the stored rotation applied after M(T))
    out = np.concatenate([stage.update(b).accel_g[:, :2] for b in r.read(1.0)])
    assert math.degrees(math.atan2(*out.mean(axis=0))) == pytest.approx(0.0, abs=0.005)
    r.close()
    # moving: refused with the spread it saw
    r2 = rig(PoseTrajectory.from_keyframes([0.0, 4.0], plane_matrix(np.array([0.0, 20.0]))), m, seed=6)
    moving = CalibrationStage(info=r2.info)
    for b in r2.read(2.0):
        moving.update(b)
    with pytest.raises(ReferenceError, match="not still"):
        moving.reference(0.0)
    r2.close()
    # a 3-axis part has no sensing plane
    r3 = rig(FixedPose(), pop.device(4100, chip="ism330dhcx"))
    with pytest.raises(ReferenceError, match="2-axis"):
        CalibrationStage(info=r3.info).reference(0.0)
    r3.close()
    # a stored rotation beyond any frame rotation is refused like any implausible record
    bad = CalibrationRecord(rec.sensor, "reference", "OK", accel=AccelCalibration(frame_rotation_deg=25.0))
    with pytest.raises(StoreError, match="accel_frame_rotation_deg"):
        store.check(bad)
