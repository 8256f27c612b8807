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
from gatewayd.estimators.result import ResultFlag
from tests.test_commands import start, stop

EMULATED = SensorIdentity("iis2iclx", "emulator", 0x6A)


def test_the_contract_names_and_arguments() -> None:
    import gatewayd.calibration.commands  # noqa: F401  (registers)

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
    assert any(
        "calibration refused" in r.message and str(path) in r.message and expect[damage] in r.message
        for r in caplog.records
    ), [r.message for r in caplog.records]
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
