"""The web output for tests: a daemon config serving the page (optionally Modbus TCP beside it), an
in-process start that waits until the page serves, and the page's base URL."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from gatewayd import geometry
from gatewayd.calibration.fixture import Fixture
from gatewayd.config.load import loads_config
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.physics import SensorPhysics
from gatewayd.outputs.web.server import WebOutput
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import wait_for

PITCH, ROLL = 4.0, -3.0


class FixtureBus:
    """An ``open_bus`` whose emulated chip sits on a fixture the test can turn (kept across re-opens).

    ``errors`` overrides the ideal (noise-only) model, e.g. ``{"accel_bias_mg": (8, -5, 0)}`` for a
    device a calibration has something to find on."""

    def __init__(self, pitch_deg: float, roll_deg: float, errors: dict[str, Any] | None = None) -> None:
        self.fixture = Fixture(geometry.pose_matrix(pitch_deg, roll_deg)[0])
        self.errors = errors or {}
        self.bus: Any = None
        self.clock: Any = None

    def __call__(self, settings: Any, clock: Any) -> Any:
        if self.bus is None:
            model = ErrorModel.from_name("ideal", settings.chip, 3).replace(**self.errors)
            self.bus = make_emulated_bus(settings, clock, SensorPhysics(self.fixture, model, seed=3,
                                                                        lookahead_s=0.0))
            self.clock = clock
        return self.bus

    def turn(self, rotation: Any, seconds: float = 0.3) -> None:
        self.fixture.move_to(self.clock.now(), rotation, seconds)


def config_text(tmp: Path, web_port: int, *, writes: bool = True, modbus_port: int | None = None,
                extra: str = "", odr: float = 104.0, scenario: str = "fixed",
                canopen_channel: str | None = None) -> str:
    """``canopen_channel``: a CANopen node (heartbeat 100 ms) and a J1939 node (SSI2 every 10 ms) sharing
    that python-can ``virtual`` channel."""
    modbus = (f"[outputs.modbus.tcp]\nhost = \"127.0.0.1\"\nport = {modbus_port}\n" if modbus_port
              else "[outputs.modbus]\nenabled = false\n")
    canopen = (f"enabled = true\ninterface = \"virtual\"\nchannel = \"{canopen_channel}\"\n"
               "heartbeat_ms = 100\n" if canopen_channel else "enabled = false\n")
    j1939 = (f"enabled = true\ninterface = \"virtual\"\nchannel = \"{canopen_channel}\"\n"
             if canopen_channel else "enabled = false\n")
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
{canopen}[outputs.j1939]
{j1939}{modbus}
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
