"""The daemon's CANopen node for tests: the node id, the EDS, the emulated pose and what a master
reads for it (CiA 410 dual plane), the config and a start that waits for a valid node."""

from __future__ import annotations

import asyncio
import math
import struct
from pathlib import Path
from typing import Any

from gatewayd.config.load import loads_config
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import wait_for

EDS = str(Path(__file__).resolve().parents[2] / "docs" / "gatewayd.eds")
NODE = 10
PITCH, ROLL = 12.5, -3.25
SIGMA6_DEG = 0.006  # 6 sigma of the 64-sample mean at 104 Hz (test_canopen_device: SDO values)
# dual plane (AN5551 eq. 4/5): theta = asin(up_x) = pitch, psi = asin(up_y) = asin(sin(roll) cos(pitch))
THETA = PITCH
PSI = math.degrees(math.asin(math.sin(math.radians(ROLL)) * math.cos(math.radians(PITCH))))


def config_text(state: Path, channel: str, extra: str = "") -> str:
    return f"""
[gateway]
state_dir = "{state}"
[sensor]
odr_hz = 104
fifo_watermark = 4
[sensor.emulator]
scenario = "fixed"
pitch_deg = {PITCH}
roll_deg = {ROLL}
errors = "ideal"
[estimator]
average_samples = 64
[outputs.jsonlines]
enabled = false
[outputs.modbus]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.web]
enabled = false
[outputs.canopen]
enabled = true
channel = "{channel}"
node_id = {NODE}
heartbeat_ms = 100
{extra}
"""




async def start_daemon(text: str, **kw: Any) -> tuple[Daemon, asyncio.Task[int]]:
    d = Daemon(loads_config(text, "<test>"), None, notifier=Notifier(env={}), **kw)
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 5.0)
    await wait_for(lambda: _runner_started(d), 3.0, "canopen output started")
    # the 64-sample average settles in 0.6 s at 104 Hz (results flagged SETTLING until then)
    await wait_for(lambda: d.last_result is not None and d.last_result.valid, 3.0, "a valid result")
    # ... and the node has it (its mailbox may still hold settling results, which read 0x8000)
    await wait_for(lambda: _node_valid(d), 3.0, "2100h.4 valid on the node")
    return d, task


def _node_valid(d: Daemon) -> bool:
    device = next((r.output.device for r in d.runners if r.name == "canopen"), None)  # type: ignore[attr-defined]
    return device is not None and device._raw.get((0x2100, 4)) == 1


def _runner_started(d: Daemon) -> bool:
    return any(r.name == "canopen" and r.started for r in d.runners)


def i16(hexdata: str) -> int:
    return struct.unpack("<h", bytes.fromhex(hexdata))[0]


def u(hexdata: str) -> int:
    return int.from_bytes(bytes.fromhex(hexdata), "little")
