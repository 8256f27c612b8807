"""The sensor side of the daemon: timing in wall seconds, opening, one blocking read round.

Time: sensor-side durations (ODR, watermark, read timeout) are seconds of sensor time; with the
emulator at ``speed`` s they pass s times faster on the wall clock, so they are divided by the
speed here. Supervision intervals (backoff, status, watchdog, verify) are wall-clock seconds.
The blocking functions run on the `Worker` thread.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

from gatewayd.estimators.result import TiltBatch
from gatewayd.pipeline import Pipeline
from gatewayd.sensors import open as sensor_open
from gatewayd.sensors.base import SampleBatch, SensorDriver, SensorInfo
from gatewayd.sensors.settings import SensorSettings

VERIFY_INTERVAL_S = 1.0  # wall s between verify_configuration() calls: a chip reset is caught within ~1 s
MIN_POLL_S = 0.002  # wall s: a sped-up emulator at 833 Hz would otherwise wake the loop every 1-2 ms
MIN_TIMEOUT_S = 0.1  # wall s floor of the read timeout: scheduling jitter is not a dead sensor
OPEN_TIMEOUT_S = 10.0  # wall s for open() (reset, boot waits, settling): longer means a hung bus
BusOpener = Callable[[SensorSettings, Any], Any]
DriverMaker = Callable[[SensorSettings, Any, Any], SensorDriver]


def time_scale(sensor: SensorSettings) -> float:
    """Sensor seconds per wall second: the emulator's speed, 1 for real hardware."""
    return float(sensor.emulator.speed) if sensor.bus.kind == "emulator" else 1.0


def make_clock(sensor: SensorSettings) -> Any:
    """A ScaledClock at the emulator's speed, the system clock on hardware."""
    return sensor_open.default_clock(sensor)


def timing(s: SensorSettings) -> tuple[float, float]:
    """(poll period, read timeout) in wall seconds for the current sensor settings."""
    scale = time_scale(s)
    poll = max(s.fifo_watermark / s.odr_hz / scale, MIN_POLL_S)
    timeout = max(s.read_timeout_s / scale, MIN_TIMEOUT_S, 3 * poll)
    return poll, timeout


def open_blocking(settings: SensorSettings, open_bus: BusOpener, make_driver: DriverMaker
                  ) -> tuple[SensorDriver, SensorInfo]:
    """Open the bus and the driver (blocking: on the worker thread); the bus is closed on failure."""
    clock = make_clock(settings)
    bus = open_bus(settings, clock)
    try:
        driver = make_driver(settings, bus, clock)
        info = driver.open()
    except BaseException:
        with contextlib.suppress(Exception):
            bus.close()
        raise
    return driver, info


def step(driver: SensorDriver, pipeline: Pipeline, verify: bool) -> tuple[SampleBatch, TiltBatch | None]:
    """One blocking round on the worker thread: verify (now and then, and on an empty FIFO), read
    the FIFO, compute."""
    if verify:
        driver.verify_configuration()
    batch = driver.read_batch()
    if len(batch) == 0:
        # a watermark period passed and nothing came: a chip that lost its configuration (reset,
        # brown-out) stops sampling, so look now instead of at the next once-a-second check
        driver.verify_configuration()
        return batch, None
    return batch, pipeline.update(batch)
