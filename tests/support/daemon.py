"""An in-process Daemon on the emulated chip for tests: the noise model, a config, an output that
collects what it is given, and start/stop with that output bound."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

from gatewayd.config.load import loads_config
from gatewayd.estimators.result import TiltResult
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import stop_daemon as stop
from tests.support.config import build_config

__all__ = ["Collect", "accel_sigma_g", "angle_sigmas_deg", "config_text", "start", "stop"]

# --- the noise bound -------------------------------------------------------------------------------
# AN5551 gives the IIS2ICLX noise as ~95 µg RMS at ODR 50 Hz (bandwidth ODR/2 = 25 Hz); white noise
# scales with sqrt(bandwidth). The 16-bit quantisation at +-2 g (61 µg/LSB) adds 61/sqrt(12) µg RMS.
# For a 2-axis sensor pitch = asin(x) and roll = asin(y / cos(pitch)), so one sample's angle noise
# is sigma_a / cos(pitch) and sigma_a / (cos(pitch) cos(roll)) radians. A single line may be off
# by 6 sigma at most (Gaussian: p ~ 2e-9 per line); the mean of n lines by 5 sigma / sqrt(n).


def accel_sigma_g(odr_hz: float) -> float:
    return math.hypot(95e-6 * math.sqrt((odr_hz / 2) / 25.0), 61e-6 / math.sqrt(12))


def angle_sigmas_deg(odr_hz: float, pitch_deg: float, roll_deg: float) -> tuple[float, float]:
    s = accel_sigma_g(odr_hz)
    cp, cr = math.cos(math.radians(pitch_deg)), math.cos(math.radians(roll_deg))
    return math.degrees(s / cp), math.degrees(s / (cp * cr))


def config_text(tmp_path: Path, *, pitch: float = 10.0, roll: float = -20.0, odr: int = 104,
                speed: float = 4.0, rate_hz: float = 10.0, extra: str = "") -> str:
    """The daemon tests' config: a fixed ideal pose, fast recovery, JSON lines to stdout; the servers
    are off (these tests are about the daemon, not the servers, which have their own tests)."""
    return build_config({
        "gateway": {"id": "test-gw", "state_dir": tmp_path},
        "sensor": {"chip": "iis2iclx", "odr_hz": odr, "accel_full_scale_g": 2.0, "bus": {"kind": "emulator"},
                   "emulator": {"scenario": "fixed", "pitch_deg": pitch, "roll_deg": roll, "errors": "ideal",
                                "seed": 3, "speed": speed}},
        "daemon": {"recovery_backoff_s": 0.05, "recovery_backoff_max_s": 0.2},
        "outputs": {"jsonlines": {"path": "-", "rate_hz": rate_hz}, "modbus": {"enabled": False},
                    "zenoh": {"enabled": False}},
    }, extra=extra, validate=False)


class Collect(Output):
    """An output that keeps every result it is given (and the last snapshot)."""

    name = "collect"

    def __init__(self) -> None:
        super().__init__()
        self.results: list[TiltResult] = []

    async def start(self) -> None: ...

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        self.results.append(snapshot.result)

    async def stop(self) -> None: ...


async def start(tmp_path: Path, **kw: Any) -> tuple[Daemon, asyncio.Task[int], Collect]:
    """A daemon on ``config_text(tmp_path, **kw)`` with a Collect output, once it is ready."""
    out = Collect()
    cfg = loads_config(config_text(tmp_path, **kw), "<test>")
    d = Daemon(cfg, None, notifier=Notifier(env={}), outputs=[("collect", out, 0.0)])
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 5.0)
    return d, task, out
