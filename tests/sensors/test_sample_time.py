"""Sample times are the emulator's physics time: a pose step at a known emulator time shows in the
driver's samples, and in the daemon's results, at that time.

The chip model samples its physics at clock instants t0 + k / ODR of the emulator clock (a
`ScaledClock`, time 0 when the sensor is opened, running `speed` times faster than the wall). A scenario
stepping at T_STEP therefore first shows the new pose in the first grid sample at or after T_STEP:
with LPF2 off that sample crosses the midpoint of the two poses; with LPF2 on (the emulator's one-pole
``beta = exp(-2 pi / divisor)``) the crossing comes within the filter's group delay
``beta / (1 - beta)`` samples more. So the step must appear in [T_STEP, T_STEP + (1 + delay) / ODR].

The bound has ORIGIN_TOL_PERIODS of one period either side for the driver's origin (the timestamp
counter read back under the clock, the tightest of three brackets: a host preempted during every read
would widen it). The bug this guards against put the step 0.2-0.5 s early: the sample timeline counted
from the counter's reset, which lies the whole bus set-up and open (power-up wait, SW_RESET, BOOT, on a
loaded host times the speed) after the emulator's time 0. Two speeds, both chips, LPF2 on and off.
"""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gatewayd.config.load import loads_config
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.kinematics import WithTemperature
from gatewayd.emulator.physics import ErrorModel, SensorPhysics
from gatewayd.emulator.scenarios import PoseTrajectory
from gatewayd.emulator.temperature import ConstantTemperature
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from gatewayd.sensors.clock import ScaledClock
from gatewayd.sensors.open import make_driver
from tests.helpers import stop_daemon, wait_for

T_STEP = 3.0  # emulated s: after the open (power-up, reset, BOOT, start-up discard) even at speed 4
PITCH_BEFORE, PITCH_AFTER = 2.0, 20.0
ORIGIN_TOL_PERIODS = 0.5  # the driver's time origin, from bracketed reads (module docstring)
WALL_TIMEOUT_S = 30.0  # a loaded 2-core machine; the run itself is T_STEP / speed + 0.3 s


def step_scenario() -> PoseTrajectory:
    """Pitch steps from PITCH_BEFORE to PITCH_AFTER at exactly T_STEP (a repeated keyframe time)."""
    times = [0.0, T_STEP, T_STEP, 600.0]
    pitch = [PITCH_BEFORE, PITCH_BEFORE, PITCH_AFTER, PITCH_AFTER]
    return PoseTrajectory.from_angles(times, pitch, [0.0] * len(times))


def sensor_config(chip: str, odr: float, speed: float, lpf2: int, state: Path | None = None) -> Any:
    gateway = f'[gateway]\nstate_dir = "{state}"\n' if state else ""
    return loads_config(f"""{gateway}
[sensor]
chip = "{chip}"
odr_hz = {odr}
lpf2_divisor = {lpf2}
read_timeout_s = 3.0
[sensor.emulator]
speed = {speed}
errors = "ideal"
seed = 5
""", "<test>")


def scenario_bus(settings: Any, clock: Any) -> Any:
    """open_bus: the configured chip on the ideal error model, driven by `step_scenario`."""
    emu = settings.emulator
    phys = SensorPhysics(WithTemperature(step_scenario(), ConstantTemperature(25.0)),
                         ErrorModel.from_name(emu.errors, settings.chip, emu.seed), seed=emu.seed)
    return make_emulated_bus(settings, clock, phys)


def step_bounds(odr: float, lpf2: int) -> tuple[float, float]:
    """[earliest, latest] time the midpoint crossing may carry (module docstring)."""
    delay = 0.0
    if lpf2:
        beta = math.exp(-2.0 * math.pi / lpf2)
        delay = beta / (1.0 - beta)
    tol = ORIGIN_TOL_PERIODS / odr
    return T_STEP - tol, T_STEP + (1.0 + delay) / odr + tol


def crossing_time(t: np.ndarray, value: np.ndarray) -> float:
    """Time of the first sample past the midpoint between the settled values before and after."""
    before = np.median(value[t < T_STEP - 0.2])
    after = np.median(value[t > T_STEP + 0.2])
    assert abs(after - before) > 0.05, (before, after)  # the step is 0.3 g in accel x, 18 deg in pitch
    past = (value - 0.5 * (before + after)) * np.sign(after - before) > 0
    return float(t[np.argmax(past)])


@pytest.mark.parametrize(("chip", "odr", "speed", "lpf2"), [
    ("iis2iclx", 104.0, 1.5, 0),
    ("iis2iclx", 104.0, 4.0, 0),
    ("iis2iclx", 208.0, 4.0, 10),
    ("ism330dhcx", 104.0, 1.5, 0),
    ("ism330dhcx", 208.0, 4.0, 0),
])
def test_driver_sample_time_is_emulator_time(chip: str, odr: float, speed: float, lpf2: int) -> None:
    settings = sensor_config(chip, odr, speed, lpf2).sensor
    clock = ScaledClock(speed)
    drv = make_driver(settings, scenario_bus(settings, clock), clock)
    drv.open()
    t_parts, x_parts = [], []
    wall_end = time.monotonic() + WALL_TIMEOUT_S
    try:
        while not t_parts or t_parts[-1][-1] < T_STEP + 0.3:
            assert time.monotonic() < wall_end, "the emulated run did not reach the step in time"
            time.sleep(0.01)
            b = drv.read_batch()
            if len(b):
                t_parts.append(b.t)
                x_parts.append(b.accel_g[:, 0])
    finally:
        drv.close()
    t, x = np.concatenate(t_parts), np.concatenate(x_parts)
    assert t[0] < T_STEP - 0.3, f"the stream started at {t[0]:.3f} s, too late for the step at {T_STEP} s"
    lo, hi = step_bounds(odr, lpf2)
    at = crossing_time(t, x)
    assert lo <= at <= hi, f"step at {T_STEP} s of emulator time at {at:.4f} s (allowed {lo:.4f}..{hi:.4f})"


class Collect(Output):
    """Every result the daemon publishes (rate 0)."""

    name = "collect"

    def __init__(self) -> None:
        super().__init__()
        self.results: list[Any] = []

    async def start(self) -> None:
        return None

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        self.results.append(snapshot.result)

    async def stop(self) -> None:
        return None


@pytest.mark.parametrize(("chip", "speed"), [("iis2iclx", 4.0), ("ism330dhcx", 1.5)])
async def test_daemon_result_time_is_emulator_time(tmp_path: Path, chip: str, speed: float) -> None:
    odr = 104.0
    cfg = sensor_config(chip, odr, speed, 0, tmp_path)
    col = Collect()
    d = Daemon(cfg, None, notifier=Notifier(env={}), open_bus=scenario_bus, outputs=[("collect", col, 0.0)])
    task = asyncio.create_task(d.run(install_signals=False))
    try:
        await asyncio.wait_for(d.ready.wait(), 10.0)
        await wait_for(lambda: col.results and col.results[-1].t > T_STEP + 0.3, WALL_TIMEOUT_S,
                       "results past the step")
    finally:
        await stop_daemon(d, task)
    rows = [r for r in col.results if r.valid]
    t = np.array([r.t for r in rows])
    pitch = np.array([r.pitch_deg for r in rows])
    assert t[0] < T_STEP - 0.3, f"results started at {t[0]:.3f} s, too late for the step at {T_STEP} s"
    lo, hi = step_bounds(odr, 0)
    at = crossing_time(t, pitch)
    assert lo <= at <= hi, f"step at {T_STEP} s of emulator time at {at:.4f} s (allowed {lo:.4f}..{hi:.4f})"
