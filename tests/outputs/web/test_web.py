"""The web output end to end: a real daemon (emulated chip), the real aiohttp server, an aiohttp client.

Checks the page and its data are served from package data (nothing external), that the event stream
follows the results at no more than its rate, that writes go through the command layer and are
refused without the token (403), from another origin (403) or when the page is read-only (403), and
that a browser which stops reading does not slow the sensor loop.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import stat
import time
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from gatewayd.config.schema import Config
from gatewayd.estimators.result import ResultFlag
from gatewayd.outputs.web.payload import FLAG_WORDS
from gatewayd.outputs.web.security import load_or_create_token, same_origin
from gatewayd.outputs.web.settings import TOKEN_HEADER
from tests.helpers import free_port, stop_daemon, wait_for
from tests.support.web import PITCH, ROLL, base, config_text, start


async def read_events(resp: aiohttp.ClientResponse, seconds: float) -> list[tuple[str, Any]]:
    """The SSE events (name, data) read from an open stream for ``seconds``."""
    events: list[tuple[str, Any]] = []
    name, end = "message", time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            line = await asyncio.wait_for(resp.content.readline(), max(0.01, end - time.monotonic()))
        except TimeoutError:
            break
        text = line.decode().rstrip("\n")
        if text.startswith("event: "):
            name = text[7:]
        elif text.startswith("data: "):
            events.append((name, json.loads(text[6:])))
            name = "message"
    return events


# --- pieces -------------------------------------------------------------------------------------------


def test_embedded_default_serves_the_page_on_loopback_8080_read_only() -> None:
    w = Config().outputs.web
    assert (w.enabled, w.host, w.port, w.writes, w.rate_hz) == (True, "127.0.0.1", 8080, False, 10.0)


def test_every_result_flag_has_words() -> None:
    missing = [f.name for f in ResultFlag if f and f.name not in FLAG_WORDS]
    assert missing == []


def test_token_file_is_created_once_with_mode_0600(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "web-token"
    token, created = load_or_create_token(path)
    assert created and len(token) >= 32  # 24 random bytes, base64
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    again, created_again = load_or_create_token(path)
    assert (again, created_again) == (token, False)


@pytest.mark.parametrize(("headers", "ok"), [
    ({"Host": "127.0.0.1:8080", "Origin": "http://127.0.0.1:8080"}, True),
    ({"Host": "127.0.0.1:8080", "Origin": "http://evil.example"}, False),
    ({"Host": "127.0.0.1:8080", "Origin": "null"}, False),
    ({"Host": "127.0.0.1:8080", "Referer": "http://127.0.0.1:8080/#commission"}, True),
    ({"Host": "127.0.0.1:8080", "Referer": "http://127.0.0.1:9999/"}, False),
    ({"Host": "127.0.0.1:8080"}, True),  # curl/scripts: no CSRF concern; the token still decides
    ({"Host": "gw1.local", "Origin": "https://gw1.plant.example"}, True),  # allowed_origins
])
def test_same_origin(headers: dict[str, str], ok: bool) -> None:
    assert same_origin(headers, ["https://gw1.plant.example"])[0] is ok


# --- end to end ---------------------------------------------------------------------------------------


async def test_page_state_downloads_and_live_stream(tmp_path: Path) -> None:
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False))
    try:
        async with aiohttp.ClientSession() as http:
            async with http.get(base(web) + "/") as r:
                html = await r.text()
                assert r.status == 200 and r.headers["X-Frame-Options"] == "DENY"
                assert "default-src 'self'" in r.headers["Content-Security-Policy"]
            for name in ("app.js", "style.css"):
                async with http.get(f"{base(web)}/static/{name}") as r:
                    body = await r.text()
                    assert r.status == 200
                    # works offline: no external resource anywhere in the page's files
                    assert not re.search(r"(src|href)=\"?https?://|url\(https?:|import .* from \"http", body)
            assert not re.search(r"(src|href)=\"https?://", html)
            async with http.get(base(web) + "/static/../server.py") as r:
                assert r.status == 404
            async with http.get(base(web) + "/api/state") as r:
                state = await r.json()
            assert state["settings"]["writes"] is False
            names = {c["name"] for c in state["commands"]}
            assert {"zero_set", "preset", "alarm_set", "calibration_start"} <= names
            assert state["status"]["gateway_id"] == "webtest"
            assert state["endpoints"]["web"] == base(web) + "/"
            assert state["tumble"]["accel_axes"] == 2 and len(state["tumble"]["positions"]) == 4
            r0 = state["live"]["result"]
            # the emulator's pose, ideal errors: within 0.05 deg (noise of one sample is ~0.01 deg)
            assert abs(r0["pitch_deg"] - PITCH) < 0.05 and abs(r0["roll_deg"] - ROLL) < 0.05
            for name, marker in (("gatewayd.eds", "[DeviceInfo]"), ("gatewayd-j1939.dbc", "BO_ "),
                                 ("modbus-map.csv", "address"), ("gatewayd.toml", 'id = "webtest"')):
                async with http.get(f"{base(web)}/download/{name}") as r:
                    assert r.status == 200, name
                    assert "attachment" in r.headers["Content-Disposition"]
                    assert marker in await r.text(), name
            async with http.get(base(web) + "/api/events") as r:
                assert r.headers["Content-Type"].startswith("text/event-stream")
                events = await read_events(r, 2.0)
        lives = [e for n, e in events if n == "live"]
        counts = [e["result"]["sample_count"] for e in lives]
        assert counts == sorted(counts) and counts[-1] > counts[0]  # follows the results, in order
        # 10 Hz for 2 s = 20 events; one extra at connect, scheduling slack: at most 24, at least 5
        assert 5 <= len(lives) <= 24, len(lives)
        assert any(n == "status" for n, _ in events)
    finally:
        await stop_daemon(d, task)


async def test_writes_need_token_same_origin_and_writes_on(tmp_path: Path) -> None:
    d, task, web = await start(config_text(tmp_path, free_port(), writes=True))
    token = (tmp_path / "web-token").read_text().strip()
    url = base(web) + "/api/command/preset"
    origin = {"Origin": base(web)}
    body = {"axis": "lateral", "value_deg": 1.5}
    try:
        async with aiohttp.ClientSession() as http:
            async with http.post(url, json=body, headers=origin) as r:
                assert r.status == 403 and (await r.json())["kind"] == "FORBIDDEN"
            async with http.post(url, json=body, headers={**origin, TOKEN_HEADER: "wrong"}) as r:
                assert r.status == 403
            async with http.post(url, json=body, headers={"Origin": "http://evil.example",
                                                          TOKEN_HEADER: token}) as r:
                assert r.status == 403 and "cross-origin" in (await r.json())["error"]
            assert d.config.slope.lateral.offset_deg == 0.0  # nothing was changed by the refusals
            async with http.post(url, json={"axis": "lateral", "value_deg": 999.0},
                                 headers={**origin, TOKEN_HEADER: token}) as r:
                assert r.status == 400 and "value_deg" in (await r.json())["error"]  # the command's range
            async with http.post(base(web) + "/api/command/no_such", json={},
                                 headers={**origin, TOKEN_HEADER: token}) as r:
                assert r.status == 404
            async with http.post(url, json=body, headers={**origin, TOKEN_HEADER: token}) as r:
                assert r.status == 200, await r.text()
            # preset: the lateral slope now reads 1.5 deg: offset = 1.5 - roll (-3) within the noise
            assert abs(d.config.slope.lateral.offset_deg - (1.5 - ROLL)) < 0.05
            too_far = {"changes": {"slope.lateral.offset_deg": 1e6}}
            async with http.post(base(web) + "/api/config", json=too_far,
                                 headers={**origin, TOKEN_HEADER: token}) as r:
                doc = await r.json()
                assert r.status == 400 and "slope.lateral.offset_deg" in doc["error"]
            async with http.post(base(web) + "/api/save", headers={**origin, TOKEN_HEADER: token}) as r:
                assert r.status == 200
            assert "offset_deg" in (tmp_path / "parameters.toml").read_text()
    finally:
        await stop_daemon(d, task)


async def test_read_only_page_refuses_writes_even_with_a_token(tmp_path: Path) -> None:
    (tmp_path / "web-token").write_text("secret\n")
    d, task, web = await start(config_text(tmp_path, 0, writes=False))  # port 0: any free port
    assert web.port > 0 and web.url == f"http://127.0.0.1:{web.port}/"
    try:
        async with aiohttp.ClientSession() as http, http.post(
                base(web) + "/api/command/zero_set", json={}, headers={TOKEN_HEADER: "secret"}) as r:
            assert r.status == 403 and "read-only" in (await r.json())["error"]
    finally:
        await stop_daemon(d, task)


async def test_client_caps_and_a_stalled_browser_does_not_slow_the_sensor_loop(tmp_path: Path) -> None:
    extra = "max_clients = 2\nmax_clients_per_address = 2\nrate_hz = 50\nsend_timeout_s = 0.5"
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False, extra=extra, odr=833.0))
    port = web.port
    stalled = socket.create_connection(("127.0.0.1", port))
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.sendall(f"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())  # never read
    try:
        async with aiohttp.ClientSession() as http, http.get(base(web) + "/api/events") as ok:
            assert ok.status == 200
            await wait_for(lambda: sum(web.clients.values()) == 2, 5.0, "two streams open")
            async with http.get(base(web) + "/api/events") as third:
                assert third.status == 503 and third.headers["Retry-After"]
            s0, t0 = d.stats.samples, time.monotonic()
            await read_events(ok, 2.0)
            rate = (d.stats.samples - s0) / (time.monotonic() - t0)
        # the sensor keeps its 833 Hz with one browser stalled and one reading: at least 80 % of it
        assert rate > 0.8 * 833, rate
        # ... and the reader kept up: no sample lost in the chip's FIFO (it holds 0.55 s at 833 Hz)
        assert d.stats.dropped_samples == 0
    finally:
        stalled.close()
        await stop_daemon(d, task)
