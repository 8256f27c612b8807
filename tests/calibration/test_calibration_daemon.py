"""Calibration in the running daemon: named commands, the store across restarts, bad files refused."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import numpy as np
import pytest

from gatewayd.calibration import store
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, SensorIdentity
from gatewayd.commands import COMMANDS, CommandError, CommandErrorKind
from gatewayd.config.load import loads_config
from gatewayd.estimators.result import ResultFlag
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.support.daemon import Collect, start, stop

EMULATED = SensorIdentity("iis2iclx", "emulator", 0x6A)


def test_the_contract_names_and_arguments() -> None:
    import gatewayd.commands  # noqa: F401  (registers)

    assert {"zero_set", "preset", "calibration_start", "calibration_stop", "calibration_reset"} <= set(
        COMMANDS
    )
    assert [a.name for a in COMMANDS["zero_set"].args] == ["axis"]
    assert COMMANDS["zero_set"].args[0].choices == ("both", "longitudinal", "lateral")
    assert [a.name for a in COMMANDS["preset"].args] == ["axis", "value_deg"]
    assert COMMANDS["calibration_start"].args[0].choices == ("runtime",)
    assert COMMANDS["calibration_stop"].args == () and COMMANDS["calibration_reset"].args == ()


async def recent_mean(out: object, n: int = 10) -> tuple[float, float]:
    await asyncio.sleep(0.6)  # > 2 results at 10 Hz after the pipeline rebuild
    rs = [r for r in out.results[-n:] if r.valid]  # type: ignore[attr-defined]
    return float(np.mean([r.slope_long_deg for r in rs])), float(np.mean([r.slope_lat_deg for r in rs]))


async def test_zero_set_and_preset_make_the_slope_read_what_was_asked(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    gw = out.gateway
    await asyncio.sleep(0.3)
    res = await gw.command("zero_set", {"axis": "both"}, source="test")
    assert set(res["offset_deg"]) == {"longitudinal", "lateral"}
    assert d.config.slope.longitudinal.offset_deg == res["offset_deg"]["longitudinal"]
    long_deg, lat_deg = await recent_mean(out)
    # single results: 97 µg noise at 52 Hz -> ~0.006 deg (104 Hz: 0.008); zero taught from a 0.5 s
    # mean (52 samples: 0.0011 deg). 0.03 deg = 4 sigma of one result plus the teach error.
    assert long_deg == pytest.approx(0.0, abs=0.03) and lat_deg == pytest.approx(0.0, abs=0.03)
    await gw.command("preset", {"axis": "lateral", "value_deg": 12.5}, source="test")
    long_deg, lat_deg = await recent_mean(out)
    assert lat_deg == pytest.approx(12.5, abs=0.03) and long_deg == pytest.approx(0.0, abs=0.03)
    with pytest.raises(CommandError) as err:
        await gw.command("preset", {"axis": "lateral", "value_deg": 400.0}, source="test")
    assert err.value.kind is CommandErrorKind.INVALID_VALUE
    st = gw.status().calibration
    assert st["state"] == "uncalibrated" and st["valid"] is True and st["quality"] == "UNKNOWN"
    await stop(d, task)


async def test_runtime_run_without_diversity_is_not_applied(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    gw = out.gateway
    st = await gw.command("calibration_start", {"method": "runtime"}, source="test")
    assert st["state"] == "collecting"
    await asyncio.sleep(0.5)
    assert out.results[-1].flags & ResultFlag.CALIBRATING
    res = await gw.command("calibration_stop", {}, source="test")
    assert res["applied"] is False and res["last_run"]["quality"] == "UNKNOWN"  # one fixed pose
    assert not store.store_path(tmp_path).exists()
    await stop(d, task)


async def test_stored_calibration_is_applied_after_a_restart_and_reset_removes_it(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    raw = out.results[-1]
    await stop(d, task)
    # a bias of +10 mg on x, as a previous calibration run would have stored it
    store.save(
        tmp_path,
        CalibrationRecord(EMULATED, "tumble4", "GOOD", 0.01, accel=AccelCalibration(bias_g=(0.01, 0.0, 0.0))),
    )
    d, task, out = await start(tmp_path)
    gw = out.gateway
    st = gw.status().calibration
    assert (
        st["state"] == "calibrated" and st["valid"] and st["method"] == "tumble4" and st["quality"] == "GOOD"
    )
    await asyncio.sleep(0.3)
    cal = out.results[-1]
    # x - 10 mg at pitch 10 deg: theta moves by about -0.01 / cos(10 deg) rad = -0.58 deg
    assert cal.theta_deg - raw.theta_deg == pytest.approx(-0.582, abs=0.03)
    res = await gw.command("calibration_reset", {}, source="test")
    assert res["removed"] and not store.store_path(tmp_path).exists()
    assert gw.status().calibration["state"] == "uncalibrated"
    await stop(d, task)


@pytest.mark.parametrize("damage", ["truncate", "hand_edit", "other_sensor"])
async def test_bad_calibration_file_is_refused_and_the_daemon_keeps_running(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    rec = CalibrationRecord(
        EMULATED if damage != "other_sensor" else SensorIdentity("iis2iclx", "/dev/i2c-1", 0x6B),
        "tumble4",
        "GOOD",
        accel=AccelCalibration(bias_g=(0.01, 0.0, 0.0)),
    )
    path = store.save(tmp_path, rec)
    text = path.read_text()
    if damage == "truncate":
        path.write_text(text[: len(text) // 2])
    elif damage == "hand_edit":
        d = json.loads(text)
        d["accel"]["bias_g"][0] = 0.02
        path.write_text(json.dumps(d))
    expect = {
        "truncate": "not valid JSON",
        "hand_edit": "checksum",
        "other_sensor": "is for iis2iclx at 0x6B",
    }
    with caplog.at_level(logging.ERROR, logger="gatewayd.calibration"):
        d, task, out = await start(tmp_path)
        # a slope write rebuilds the pipeline, which reads the store again: still one log line
        await out.gateway.set_config({"slope.lateral.invert": True}, source="test")
    refusals = [r.message for r in caplog.records if "calibration refused" in r.message]
    assert len(refusals) == 1, refusals
    assert str(path) in refusals[0] and expect[damage] in refusals[0]
    st = out.gateway.status().calibration
    assert st["valid"] is False and st["state"] == "invalid" and expect[damage] in st["reason"]
    await asyncio.sleep(0.2)
    last = out.results[-1]
    assert last.flags & ResultFlag.CALIBRATION_INVALID and not last.valid
    # zero-set needs a valid reading (teaching zero on a reading flagged invalid would hide it)
    with pytest.raises(CommandError) as err:
        await out.gateway.command("zero_set", {"axis": "both"}, source="test")
    assert err.value.kind is CommandErrorKind.DENIED
    res = await out.gateway.command("calibration_reset", {}, source="test")  # the way out
    assert res["valid"] is True
    await asyncio.sleep(0.2)
    assert out.results[-1].valid
    await stop(d, task)


def imu_config(state: Path, replay: Path) -> str:
    return f"""
[gateway]
state_dir = "{state}"
[sensor]
chip = "ism330dhcx"
odr_hz = 52
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "replay"
replay_file = "{replay}"
errors = "typical"
seed = 4
speed = 40
[calibration.runtime]
min_collection_s = 10
[outputs.jsonlines]
enabled = false
[outputs.modbus]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.canopen]
enabled = false
"""


async def start_imu(state: Path, replay: Path) -> tuple[Daemon, asyncio.Task[int], Collect]:
    out = Collect()
    d = Daemon(loads_config(imu_config(state, replay), "<test>"), None, notifier=Notifier(env={}),
               outputs=[("collect", out, 0.0)])
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 5.0)
    return d, task, out


async def test_3_axis_runtime_calibration_in_the_daemon_ends_good_is_stored_and_survives_a_restart(
    tmp_path: Path,
) -> None:
    """An emulated ISM330DHCX (datasheet-typical draw) held still in 24 random poses, 2 s each: the
    ellipsoid run started by the command ends by itself once GOOD, is applied, stored, and loaded
    by the next daemon."""
    rng = np.random.default_rng(12)
    u = rng.normal(size=(24, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rows = ["t,pitch_deg,roll_deg"]
    for i, (x, y, z) in enumerate(u):
        p, r = np.degrees(np.arcsin(x)), np.degrees(np.arctan2(y, z))
        rows += [f"{2.0 * i + 0.5},{p:.4f},{r:.4f}", f"{2.0 * i + 2.0},{p:.4f},{r:.4f}"]
    replay = tmp_path / "poses.csv"
    replay.write_text("\n".join(rows) + "\n")
    state = tmp_path / "state"
    state.mkdir()
    d, task, out = await start_imu(state, replay)
    try:
        gw = out.gateway
        st = await gw.command("calibration_start", {"method": "runtime"}, source="test")
        assert st["state"] == "collecting"
        await asyncio.sleep(0.3)
        assert out.results[-1].flags & ResultFlag.CALIBRATING
        for _ in range(100):  # 48 s of poses at speed 40: ~1.2 s
            await asyncio.sleep(0.05)
            if gw.status().calibration["state"] != "collecting":
                break
        cal = gw.status().calibration
        assert cal["state"] == "calibrated" and cal["method"] == "ellipsoid", cal
        assert cal["quality"] == "GOOD" and cal["valid"] is True
        # the stage's noise model: 0.5 s window means of 0.55 mg -> 0.1 mg; a GOOD fit's residual
        # is within 3 sigma + 0.3 mg for nonlinearity
        assert cal["residual_mg"] < 0.7
        await asyncio.sleep(0.2)
        assert not out.results[-1].flags & ResultFlag.CALIBRATING
    finally:
        await stop(d, task)
    rec = store.load(state)
    assert rec is not None and rec.method == "ellipsoid" and rec.sensor.chip == "ism330dhcx"
    # a typical draw: offsets of ~10 mg and sensitivity of ~1 % found (a fit that did nothing fails)
    assert max(abs(v) for v in rec.accel.bias_g) > 0.002
    d, task, out = await start_imu(state, replay)
    try:
        cal = out.gateway.status().calibration
        assert cal["state"] == "calibrated" and cal["method"] == "ellipsoid" and cal["valid"]
    finally:
        await stop(d, task)
