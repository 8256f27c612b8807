"""The guided tumble in the running daemon, driven from outside through the web API with the token.

A daemon on an emulated IIS2ICLX whose element has a known offset and sensitivity error sits on a
fixture; the test turns the fixture to each of the 4 positions about Z and posts ``tumble_step``
for it (``tumble_start`` first), exactly what the page's buttons do. The fit must find the emulated
device's errors, its quality must be OK or better, the calibration store must hold the new record,
and the live results must now read the corrected gravity.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np

from gatewayd.calibration import store
from gatewayd.calibration.fixture import pose_rotation
from tests.helpers import free_port, stop_daemon
from tests.support.web import FixtureBus, base, config_text, start

BIAS_MG = (8.0, -5.0, 0.0)  # the emulated element's zero-g offset
SENS = (0.012, -0.007, 0.0)  # and its sensitivity error (fraction)


async def post(session: aiohttp.ClientSession, url: str, token: str | None, body: dict[str, Any]) -> Any:
    headers = {"X-Gatewayd-Token": token} if token else {}
    async with session.post(url, json=body, headers=headers) as resp:
        return resp.status, await resp.json()


async def test_tumble_through_the_web_api_fits_applies_and_stores(tmp_path: Path) -> None:
    rig = FixtureBus(0.0, 0.0, errors={"accel_bias_mg": BIAS_MG, "accel_sensitivity_error": SENS})
    d, task, web = await start(config_text(tmp_path, free_port(), writes=True), open_bus=rig)
    token = (tmp_path / "web-token").read_text().strip()
    url = base(web) + "/api/command/"
    try:
        async with aiohttp.ClientSession() as s:
            async with s.get(base(web) + "/api/state") as resp:
                doc = await resp.json()
            assert doc["tumble"]["available"] is True  # the page enables its buttons
            assert [p["name"] for p in doc["tumble"]["positions"]] == ["0", "90", "180", "270"]
            assert doc["status"]["calibration"]["tumble"]["active"] is False

            status, body = await post(s, url + "tumble_step", token, {"position": "0"})
            assert status == 409, body  # no tumble started
            status, body = await post(s, url + "tumble_start", None, {})
            assert status == 403, body  # no token: refused
            status, body = await post(s, url + "tumble_start", token, {})
            assert status == 200 and body["result"]["active"] is True, body
            assert body["result"]["next"] == "0"

            status, body = await post(s, url + "tumble_step", token, {"position": "45"})
            assert status == 400 and "0, 90, 180, 270" in body["error"], body

            # wrong pose: the part stays at 0 deg and the operator claims 90: refused, nothing recorded
            rig.turn(pose_rotation("0", 2), 0.3)
            status, body = await post(s, url + "tumble_step", token, {"position": "90", "timeout_s": 15.0})
            assert status == 409 and "looks like 0" in body["error"], body

            for i, name in enumerate(("0", "90", "180", "270")):
                rig.turn(pose_rotation(name, 2), 0.3)
                await asyncio.sleep(0.4)  # the turn itself (the step then waits for 2 s of stillness)
                status, body = await post(s, url + "tumble_step", token, {"position": name,
                                                                          "timeout_s": 20.0})
                assert status == 200, body
                res = body["result"]
                assert res["done"] == ["0", "90", "180", "270"][: i + 1]
                assert (res["result"] is None) == (i < 3), res
            result = res["result"]
            assert res["next"] is None
            # 4 sigma of a 208-sample step mean + 0.3 mg is GOOD (tumble.py); the emulated element is
            # linear, so the residual is noise: well under 1 mg
            assert result["quality"] in ("GOOD", "OK"), result
            assert 0.0 <= result["residual_mg"] < 1.0, result
            assert result["applied"] is True

            async with s.get(base(web) + "/api/state") as resp:
                cal = (await resp.json())["status"]["calibration"]
            assert cal["method"] == "tumble4" and cal["quality"] == result["quality"], cal
            assert cal["tumble"]["active"] is False
            assert cal["tumble"]["result"]["quality"] == result["quality"]

        rec = store.load(tmp_path)
        assert rec is not None and rec.method == "tumble4" and rec.quality == result["quality"]
        # the fit found the emulated offset (noise of a 2 s mean ~ 10 ug; 0.3 mg allows the
        # reference-temperature and sensitivity coupling) and the sensitivity (0.2 %)
        assert np.allclose(np.asarray(rec.accel.bias_g)[:2] * 1e3, BIAS_MG[:2], atol=0.3), rec.accel.bias_g
        diag = np.diag(np.asarray(rec.accel.matrix))[:2]
        assert np.allclose(diag, [1.0 / (1.0 + SENS[0]), 1.0 / (1.0 + SENS[1])], atol=0.002), diag

        # the correction is live: at 90 deg (X up) the up-vector's Y part is 0 within 1e-3 (0.06 deg)
        # where the raw element's -5 mg offset over 1.02 g puts it at -4.9e-3
        rig.turn(pose_rotation("90", 2), 0.3)
        await asyncio.sleep(1.5)
        snap = web.last_snapshot
        assert snap is not None
        up = snap.result.up
        assert math.isfinite(up[0]) and up[0] > 0.999 and abs(up[1]) < 1e-3, up
    finally:
        await stop_daemon(d, task)


async def test_tumble_cancel_and_restart(tmp_path: Path) -> None:
    rig = FixtureBus(0.0, 0.0)
    d, task, web = await start(config_text(tmp_path, free_port(), writes=True), open_bus=rig)
    token = (tmp_path / "web-token").read_text().strip()
    url = base(web) + "/api/command/"
    try:
        async with aiohttp.ClientSession() as s:
            await post(s, url + "tumble_start", token, {})
            rig.turn(pose_rotation("0", 2), 0.3)
            await asyncio.sleep(0.4)
            status, body = await post(s, url + "tumble_step", token, {"position": "0", "timeout_s": 20.0})
            assert status == 200 and body["result"]["done"] == ["0"], body
            status, body = await post(s, url + "tumble_cancel", token, {})
            assert status == 200 and body["result"] == {"cancelled": True}, body
            status, body = await post(s, url + "tumble_step", token, {"position": "90"})
            assert status == 409, body  # cancelled: nothing to step
        assert store.load(tmp_path) is None  # nothing applied
    finally:
        await stop_daemon(d, task)
