"""The web output for tests: a daemon config serving the page (optionally Modbus TCP beside it), an
in-process start that waits until the page serves, and the page's base URL."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from gatewayd.config.load import loads_config
from gatewayd.outputs.web.server import WebOutput
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import wait_for

PITCH, ROLL = 4.0, -3.0


def config_text(tmp: Path, web_port: int, *, writes: bool = True, modbus_port: int | None = None,
                extra: str = "", odr: float = 104.0, scenario: str = "fixed") -> str:
    modbus = (f"[outputs.modbus.tcp]\nhost = \"127.0.0.1\"\nport = {modbus_port}\n" if modbus_port
              else "[outputs.modbus]\nenabled = false\n")
    return f"""
[gateway]
id = "webtest"
state_dir = "{tmp}"
[sensor]
chip = "iis2iclx"
odr_hz = {odr:g}
read_timeout_s = 0.3
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "{scenario}"
pitch_deg = {PITCH}
roll_deg = {ROLL}
errors = "ideal"
seed = 3
[slope]
source = "pitch_roll"
[daemon]
recovery_backoff_s = 0.05
recovery_backoff_max_s = 0.2
[outputs.jsonlines]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.canopen]
enabled = false
[outputs.j1939]
enabled = false
{modbus}
[outputs.web]
port = {web_port}
writes = {"true" if writes else "false"}
{extra}
"""


async def start(text: str, **kw: Any) -> tuple[Daemon, asyncio.Task[int], WebOutput]:
    d = Daemon(loads_config(text, "<test>"), None, notifier=Notifier(env={}), **kw)
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 10.0)
    web = next(r.output for r in d.runners if r.name == "web")
    assert isinstance(web, WebOutput)
    await wait_for(lambda: web._runner is not None and web.last_snapshot is not None, 10.0, "web serving")
    return d, task, web


def base(web: WebOutput) -> str:
    return f"http://127.0.0.1:{web.port}"
