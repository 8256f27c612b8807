"""The daemon: wiring and supervision, no computation of its own.

One asyncio loop runs:

- the **sensor task**: paced by the FIFO watermark (sleep watermark/ODR, then read what is there),
  it runs ``verify_configuration`` (once a second), ``read_batch`` and the pipeline in one call on a
  dedicated worker thread (blocking I2C never stalls the loop, one thread keeps the driver
  single-threaded) and offers the results to the outputs;
- one **output task** per output, fed through its own latest-value `Mailbox`: a slow output drops
  intermediate results (counted in its health), a raising one is counted and logged, and neither
  blocks the sensor task or the other outputs;
- supervision: sensor faults (SensorError/OSError, a bus call that hangs, no sample for
  ``sensor.read_timeout_s``, a stuck output) publish an invalid result at once, are counted by kind
  (`fault_kind`) and logged once per episode, and are recovered from by re-opening with exponential
  backoff; a relapse before the recovery is confirmed (`CONFIRM_SAMPLES` good samples) continues
  the same episode. Data faults the chip reports in the batch (saturation, temperature out of
  range, FIFO overrun) invalidate the affected rows and are counted and logged once per episode
  without a re-open (the chip is fine, the physics is not). A **stale watchdog** task flags the
  outputs STALE when the read itself stalls (the sensor task cannot, it is waiting for the bus).
  Signals (TERM/INT stop, HUP reloads); sd_notify READY/STATUS/WATCHDOG/RELOADING/STOPPING; a
  local status socket (`gatewayd.status`) for `gatewayd status`.

Time: sensor-side durations (ODR, watermark, read timeout) are seconds of sensor time; with the
emulator at ``speed`` s they pass s times faster on the wall clock, so the daemon divides them by
the speed. Supervision intervals (backoff, status, watchdog, verify) are wall-clock seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from gatewayd.calibration.commands import calibration_status  # also registers the calibration commands
from gatewayd.commands import CommandLayer, GatewayStatus, firmware_version, load_saved_parameters
from gatewayd.config.schema import Config, SensorSettings
from gatewayd.estimators.result import ResultFlag, TiltBatch, TiltResult
from gatewayd.outputs import REGISTRY, build_outputs
from gatewayd.outputs.base import Output, Snapshot
from gatewayd.profiles.stage import ProfileStage
from gatewayd.sensors.base import (
    BatchFlag,
    SampleBatch,
    SensorConfigError,
    SensorDriver,
    SensorError,
    SensorIdentityError,
    SensorInfo,
    SensorIOError,
    SensorNotFound,
)
from gatewayd.systemd import Notifier

log = logging.getLogger("gatewayd.daemon")

VERIFY_INTERVAL_S = 1.0  # wall s between verify_configuration() calls: a chip reset is caught within ~1 s
MIN_POLL_S = 0.002  # wall s: a sped-up emulator at 833 Hz would otherwise wake the loop every 1-2 ms
MIN_TIMEOUT_S = 0.1  # wall s floor of the read timeout: scheduling jitter is not a dead sensor
OPEN_TIMEOUT_S = 10.0  # wall s for open() (reset, boot waits, settling): longer means a hung bus
OUTPUT_RETRY_S = (1.0, 30.0)  # wall s: first and longest wait before retrying a failed Output.start()
STOP_TIMEOUT_S = 2.0  # wall s an output's stop() or the driver's close() may take at shutdown
# Good samples after a re-open before a recovery counts: twice the driver's stuck-output run (32),
# so a chip that comes back stuck is one episode, not a new fault per backoff cycle.
CONFIRM_SAMPLES = 64

# Fault kinds, the keys of DaemonStats.faults_by_kind (and of the status counters).
FAULT_KINDS = ("i2c_nack", "i2c_timeout", "bus_hung", "not_found", "wrong_who_am_i", "chip_reset",
               "stale", "stuck", "saturated", "temperature_range", "fifo_overrun", "other")
# Data faults: the chip works, the rows carrying these flags are invalid (FIFO_OVERRUN rows are
# marked STALE: they arrive late, the reader fell behind by more than the FIFO holds).
DATA_FAULTS = (("saturated", ResultFlag.SATURATED), ("temperature_range", ResultFlag.TEMPERATURE_RANGE),
               ("fifo_overrun", ResultFlag.FIFO_OVERRUN))

BusOpener = Callable[[SensorSettings, Any], Any]
DriverMaker = Callable[[SensorSettings, Any, Any], SensorDriver]


# --- worker thread ---------------------------------------------------------------------------------


class _Worker:
    """One daemon thread running blocking driver calls in order.

    Not an executor: if an I2C transfer hangs in the kernel, the daemon abandons this worker for a
    new one, and a daemon thread does not hold up the process exit the way executor threads do.
    """

    def __init__(self, name: str) -> None:
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            loop, fut, fn, args = item
            try:
                res, exc = fn(*args), None
            except BaseException as e:  # handed to the awaiting task
                res, exc = None, e
            with contextlib.suppress(RuntimeError):  # loop closed: nobody waits any more
                loop.call_soon_threadsafe(_settle, fut, res, exc)

    async def call(self, fn: Callable[..., Any], *args: Any, timeout: float | None = None) -> Any:
        """``fn(*args)`` on the thread; TimeoutError after ``timeout`` s (the call itself goes on)."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        # a timer on the future, not asyncio.wait_for: no extra task per call at 50 calls/s
        handle = None if timeout is None else loop.call_later(timeout, _settle, fut, None, TimeoutError())
        self._q.put((loop, fut, fn, args))
        try:
            return await fut
        finally:
            if handle is not None:
                handle.cancel()

    def close(self) -> None:
        self._q.put(None)


def _settle(fut: asyncio.Future[Any], res: Any, exc: BaseException | None) -> None:
    if fut.done():
        return
    if exc is None:
        fut.set_result(res)
    else:
        fut.set_exception(exc)


# --- outputs ---------------------------------------------------------------------------------------


class Mailbox:
    """The newest ``capacity`` snapshots for one output; older ones are dropped and counted.

    Capacity 1 is the classic latest-value mailbox. An output that publishes several results per
    FIFO batch (a high rate, or every sample) gets room for one batch's worth (the newest batch
    always fits whole), so it loses nothing while it keeps up and only the backlog of a slow output
    is thrown away.
    """

    def __init__(self, capacity: int = 1) -> None:
        self._items: deque[Snapshot] = deque()
        self.capacity = max(1, capacity)
        self.dropped = 0
        self._event = asyncio.Event()

    def put(self, item: Snapshot) -> None:
        self.put_many((item,))

    def put_many(self, items: Iterable[Snapshot]) -> None:
        """Add one batch's results; the room grows to the batch when a batch is bigger than usual."""
        n = 0
        for item in items:
            self._items.append(item)
            n += 1
        keep = max(self.capacity, n)
        while len(self._items) > keep:
            self._items.popleft()
            self.dropped += 1
        if n:
            self._event.set()

    def take(self) -> Snapshot | None:
        if not self._items:
            self._event.clear()
            return None
        return self._items.popleft()

    async def wait(self) -> None:
        await self._event.wait()

    def __len__(self) -> int:
        return len(self._items)


class OutputRunner:
    """One output's task: start (retried), then publish what its mailbox holds, at the output's rate.

    The rate is applied in sensor time by the sensor task (`offer_batch`): the first sample of each
    1/rate interval is due, so a 10 Hz output of an 833 Hz sensor gets exactly 10 results per sensor
    second whatever the batch size or emulator speed. Fault and stale results bypass the rate.
    """

    def __init__(self, name: str, output: Output, rate_hz: float) -> None:
        self.name = name
        self.output = output
        self.rate_hz = max(0.0, float(rate_hz))
        self.mailbox = Mailbox()
        self.task: asyncio.Task[None] | None = None
        self.started = False
        self._last_bucket: int | None = None
        self._failing = False

    def configure(self, odr_hz: float, batch_samples: int) -> None:
        """Size the mailbox for one FIFO batch worth of due results."""
        per_s = odr_hz if self.rate_hz <= 0 else min(self.rate_hz, odr_hz)
        self.mailbox.capacity = max(1, math.ceil(per_s * batch_samples / odr_hz))

    def offer_batch(self, tb: TiltBatch, status: GatewayStatus) -> None:
        """The due results of one batch, each with the status the daemon computed for this push."""
        n = len(tb)
        if n == 0:
            return
        if self.rate_hz <= 0:
            idx: Iterable[int] = range(n)
        else:
            buckets = np.floor(np.asarray(tb.t, dtype=float) * self.rate_hz).astype(np.int64)
            prev = np.empty_like(buckets)
            prev[0] = buckets[0] - 1 if self._last_bucket is None else self._last_bucket
            prev[1:] = buckets[:-1]
            idx = np.flatnonzero(buckets != prev).tolist()  # != also restarts after a timestamp reset
            self._last_bucket = int(buckets[-1])
        self.mailbox.put_many(Snapshot(tb.at(i), status) for i in idx)
        self.output.health().dropped = self.mailbox.dropped

    def offer(self, snapshot: Snapshot) -> None:
        """An urgent snapshot (fault, stale): delivered next, whatever the rate."""
        self.mailbox.put(snapshot)
        self.output.health().dropped = self.mailbox.dropped

    def health_text(self) -> str:
        h = self.output.health()
        h.dropped = self.mailbox.dropped
        state = "ok" if h.ok and self.started else ("starting" if not self.started else "ERROR")
        extra = f", {h.dropped} dropped" if h.dropped else ""
        return f"{self.name} {state}{extra}"

    def run(self) -> None:
        self.task = asyncio.create_task(self._main(), name=f"output-{self.name}")

    async def _main(self) -> None:
        backoff = OUTPUT_RETRY_S[0]
        while True:
            try:
                await self.output.start()
            except Exception as exc:
                self._record_error(f"start failed: {exc!r}", retry_in=backoff)
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, OUTPUT_RETRY_S[1])
                continue
            break
        self.started = True
        if self._failing:
            log.info("output %s: started after earlier failures", self.name)
            self._failing = False
        health = self.output.health()
        while True:
            await self.mailbox.wait()
            while (item := self.mailbox.take()) is not None:
                errors_before = health.errors
                try:
                    await self.output.publish(item)
                except Exception as exc:
                    self._record_error(f"publish raised {exc!r}")
                    continue
                health.dropped = self.mailbox.dropped
                if health.errors == errors_before:
                    health.published += 1
                    if self._failing:
                        log.info("output %s: publishing again", self.name)
                        self._failing = False

    def _record_error(self, message: str, retry_in: float | None = None) -> None:
        h = self.output.health()
        h.ok = False
        h.errors += 1
        h.last_error = message
        if not self._failing:  # once per episode, not once per result
            suffix = f"; retrying in {retry_in:g} s" if retry_in is not None else ""
            log.error("output %s: %s%s (further errors counted, not logged)", self.name, message, suffix)
            self._failing = True

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self.task
        try:
            await asyncio.wait_for(self.output.stop(), STOP_TIMEOUT_S)
        except Exception as exc:  # stop() must not raise; if it does, shutdown goes on
            log.warning("output %s: stop failed: %r", self.name, exc)


# --- the daemon ------------------------------------------------------------------------------------


class _Stale(Exception):
    """No new sample within the read timeout."""


class _Stuck(Exception):
    """The driver flagged a stuck output: re-initialise the chip."""


def fault_kind(exc: BaseException) -> str:
    """The counter a sensor exception belongs to (see FAULT_KINDS)."""
    if isinstance(exc, _Stale):
        return "bus_hung" if "did not return" in str(exc) else "stale"
    if isinstance(exc, _Stuck):
        return "stuck"
    if isinstance(exc, SensorIdentityError):
        return "wrong_who_am_i"
    if isinstance(exc, SensorNotFound):
        return "not_found"
    if isinstance(exc, SensorConfigError):
        return "chip_reset"
    cause = exc if isinstance(exc, OSError) else exc.__cause__
    if isinstance(exc, SensorIOError) and "did not finish" in str(exc):
        return "bus_hung"
    if isinstance(cause, OSError):
        return "i2c_timeout" if cause.errno == errno.ETIMEDOUT else "i2c_nack"
    return "other"


@dataclass(slots=True)
class DaemonStats:
    """Counters for STATUS, the status log, `gatewayd status` and tests."""

    samples: int = 0  # samples through the pipeline since start
    batches: int = 0
    dropped_samples: int = 0  # lost in the chip (FIFO overrun, timestamp gaps) before reaching us
    faults: int = 0  # fault episodes (each one logged once), sensor and data faults together
    faults_by_kind: dict[str, int] = field(default_factory=dict)
    recoveries: int = 0
    open_attempts: int = 0
    reloads: int = 0
    reloads_refused: int = 0
    loop_latency_ms: float = 0.0  # last batch: bus read + pipeline + hand-over to the outputs
    loop_latency_max_ms: float = 0.0  # worst since start
    loop_latency_sum_ms: float = 0.0

    def count_fault(self, kind: str) -> None:
        self.faults += 1
        self.faults_by_kind[kind] = self.faults_by_kind.get(kind, 0) + 1


def _default_open_bus(settings: SensorSettings, clock: Any) -> Any:
    from gatewayd.sensors.open import open_bus

    return open_bus(settings, clock)


def _default_make_driver(settings: SensorSettings, bus: Any, clock: Any) -> SensorDriver:
    from gatewayd.sensors.open import make_driver

    return make_driver(settings, bus, clock)


def time_scale(sensor: SensorSettings) -> float:
    """Sensor seconds per wall second: the emulator's speed, 1 for real hardware."""
    return float(sensor.emulator.speed) if sensor.bus.kind == "emulator" else 1.0


def make_clock(sensor: SensorSettings) -> Any:
    """A ScaledClock at the emulator's speed, the system clock on hardware."""
    from gatewayd.sensors.open import default_clock

    return default_clock(sensor)


class Daemon:
    """Wires sensor -> pipeline -> outputs and supervises them (see the module docstring).

    ``open_bus``/``make_driver`` default to `gatewayd.sensors.open`; tests pass their own to keep
    a handle on the emulated bus (fault injection). ``outputs`` replaces the outputs built from the
    config (name, output, rate_hz) and is kept across reloads.
    """

    def __init__(self, config: Config, config_path: Path | None = None, *,
                 notifier: Notifier | None = None, open_bus: BusOpener | None = None,
                 make_driver: DriverMaker | None = None,
                 outputs: list[tuple[str, Output, float]] | None = None) -> None:
        self.config = config
        self.config_path = config_path
        self.notifier = notifier if notifier is not None else Notifier()
        self._open_bus = open_bus or _default_open_bus
        self._make_driver = make_driver or _default_make_driver
        self._fixed_outputs = outputs
        self.stats = DaemonStats()
        self.runners: list[OutputRunner] = []
        self.driver: SensorDriver | None = None
        self.info: SensorInfo | None = None
        self.pipeline: Any = None
        self.last_result: TiltResult | None = None
        self.fault: str | None = None  # the current fault episode's reason, None when healthy
        self.ready = asyncio.Event()  # first batch went through (READY=1 sent)
        self.exit_code = 0
        self._worker = _Worker("gatewayd-sensor")
        self._stop = asyncio.Event()
        self._woken = False  # set by stop/reload: the sensor task's sleeps return early
        self._sleeper: asyncio.Future[Any] | None = None
        self._restart_sensor = False
        self._reload_lock = asyncio.Lock()
        self._last_sample_wall = time.monotonic()
        self._tasks: list[asyncio.Task[Any]] = []
        self._sensor_task: asyncio.Task[None] | None = None
        self._retry_in = 0.0
        self._fault_since = 0.0
        self._started_wall = time.monotonic()
        self.fault_kind: str | None = None  # kind of the open sensor fault episode
        self._confirm_at: int | None = None  # samples count at which a pending recovery is confirmed
        self._stale_flagged = False  # the stale watchdog published STALE for the current gap
        self._stale_since = 0.0
        self._episode_kinds: set[str] = set()
        self._backoff = config.daemon.recovery_backoff_s
        self.data_faults: dict[str, float] = {}  # open data-fault episodes: kind -> wall start
        self.status_server: Any = None
        self.commands = CommandLayer(self, base=config)  # the Gateway handle outputs get
        self.profiles = ProfileStage(config.profiles, config.gateway.state_dir, config.slope)

    # --- lifecycle ---------------------------------------------------------------------------------

    async def run(self, install_signals: bool = True) -> int:
        """Run until stopped; returns the process exit code (0 for a clean stop)."""
        loop = asyncio.get_running_loop()
        signals: list[int] = []
        if install_signals:
            for sig, handler in ((signal.SIGTERM, self.request_stop), (signal.SIGINT, self.request_stop),
                                 (signal.SIGHUP, self.request_reload)):
                loop.add_signal_handler(sig, handler)
                signals.append(sig)
        check_state_dir(self.config.gateway.state_dir)
        self.commands._loop = loop
        self.config, self.commands.overrides, problem = load_saved_parameters(self.config)
        if problem:
            log.error("saved parameters ignored, running on the config file: %s", problem)
        elif self.commands.overrides:
            log.info("saved parameters applied: %s", ", ".join(sorted(self.commands.overrides)))
        log.info("gatewayd starting: %s, sensor %s %s at 0x%02X on %s, %g Hz, config %s",
                 self.config.gateway.id, self.config.sensor.id, self.config.sensor.chip,
                 self.config.sensor.address, self.config.sensor.bus.kind, self.config.sensor.odr_hz,
                 self.config_path or "embedded default")
        self._start_outputs(self._build_outputs(self.config))
        self._sensor_task = asyncio.create_task(self._sensor_main(), name="sensor")
        self._tasks += [asyncio.create_task(self._status_main(), name="status"),
                        asyncio.create_task(self._stale_main(), name="stale-watchdog")]
        await self._start_status_server()
        if self.notifier.watchdog_interval_s is not None:
            self._tasks.append(asyncio.create_task(self._watchdog_main(), name="watchdog"))
        try:
            await self._stop.wait()
        finally:
            await self._shutdown()
            for sig in signals:
                loop.remove_signal_handler(sig)
        return self.exit_code

    def request_stop(self) -> None:
        if not self._stop.is_set():
            log.info("stopping")
            self._stop.set()
            self._wake_up()

    def request_reload(self) -> None:
        self._spawn(self.reload(), "reload")

    def _spawn(self, coro: Any, name: str) -> None:
        """A short-lived task that shutdown cancels like the others (and that is not garbage-collected)."""
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.append(task)
        task.add_done_callback(lambda t: self._tasks.remove(t) if t in self._tasks else None)

    async def _shutdown(self) -> None:
        self.notifier.stopping()
        self._wake_up()
        if self._sensor_task is not None:
            # let it leave by itself (it checks the stop flag after each step), so a driver being
            # opened right now is still closed; cancel only if a bus call hangs
            done, _ = await asyncio.wait({self._sensor_task}, timeout=STOP_TIMEOUT_S)
            if not done:
                self._sensor_task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await self._sensor_task
        for t in self._tasks:
            t.cancel()
        for t in list(self._tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        await self._close_driver()
        for r in self.runners:
            await r.stop()
        if self.status_server is not None:
            await self.status_server.stop()
        self._worker.close()
        log.info("stopped: %d samples, %d faults", self.stats.samples, self.stats.faults)
        self.notifier.close()

    def _fail(self, exc: BaseException, where: str) -> None:
        """A bug, not a sensor fault: log it with its traceback and exit non-zero (systemd restarts us)."""
        log.critical("%s crashed: %r", where, exc, exc_info=exc)
        self.exit_code = 1
        self.request_stop()

    # --- outputs -----------------------------------------------------------------------------------

    def _build_outputs(self, config: Config) -> list[tuple[str, Output, float]]:
        if self._fixed_outputs is not None:
            return list(self._fixed_outputs)
        return build_outputs(config.outputs)

    def _start_outputs(self, specs: list[tuple[str, Output, float]]) -> None:
        last = None if self.last_result is None else Snapshot(self.last_result, self.push_status())
        for name, output, rate in specs:
            output.bind(self.commands, last)
            runner = OutputRunner(name, output, rate)
            runner.configure(self.config.sensor.odr_hz, self.config.sensor.fifo_watermark)
            runner.run()
            self.runners.append(runner)

    def _publish_batch(self, tb: TiltBatch) -> None:
        """One push per batch: the newest result and one status computed for it, to every output."""
        self.last_result = tb.latest()
        status = self.push_status()
        for r in self.runners:
            r.offer_batch(tb, status)

    def _publish_urgent(self, result: TiltResult) -> None:
        self.last_result = result
        snapshot = Snapshot(result, self.push_status())
        for r in self.runners:
            r.offer(snapshot)

    # --- sensor ------------------------------------------------------------------------------------

    def _timing(self) -> tuple[float, float]:
        """(poll period, read timeout) in wall seconds for the current sensor settings."""
        s = self.config.sensor
        scale = time_scale(s)
        poll = max(s.fifo_watermark / s.odr_hz / scale, MIN_POLL_S)
        timeout = max(s.read_timeout_s / scale, MIN_TIMEOUT_S, 3 * poll)
        return poll, timeout

    async def _sleep(self, seconds: float) -> None:
        """Sleep, but return early on stop or a sensor restart (a bare timer: no task per poll)."""
        if seconds <= 0 or self._woken:
            return
        loop = asyncio.get_running_loop()
        fut = self._sleeper = loop.create_future()
        handle = loop.call_later(seconds, _settle, fut, None, None)
        try:
            await fut
        finally:
            handle.cancel()
            self._sleeper = None

    def _wake_up(self) -> None:
        self._woken = True
        if self._sleeper is not None:
            _settle(self._sleeper, None, None)

    async def _sensor_main(self) -> None:
        try:
            await self._sensor_loop()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self._fail(exc, "sensor task")

    async def _sensor_loop(self) -> None:
        self._backoff = self.config.daemon.recovery_backoff_s
        failed_opens = 0
        while not self._stop.is_set():
            self._woken = False
            self._restart_sensor = False
            self.stats.open_attempts += 1
            try:
                await self._open_sensor()
            except (SensorError, OSError) as exc:
                failed_opens += 1
                self._enter_fault(f"open failed: {exc}", ResultFlag.SENSOR_FAULT, fault_kind(exc))
                log.debug("sensor open attempt %d failed: %s; next in %.2f s", failed_opens, exc,
                          self._backoff)
                await self._back_off()
                continue
            if self.fault is not None:
                # data flows again; the episode ends once CONFIRM_SAMPLES good samples went through
                # (the backoff stays where it is until then, so a flapping chip is retried ever slower)
                self._confirm_at = self.stats.samples + CONFIRM_SAMPLES
                self._failed_opens = failed_opens
                self.fault = None
            failed_opens = 0
            try:
                await self._read_loop()
            except (SensorError, OSError) as exc:
                self._enter_fault(str(exc), ResultFlag.SENSOR_FAULT, fault_kind(exc))
            except _Stale as exc:
                self._enter_fault(str(exc), ResultFlag.SENSOR_FAULT | ResultFlag.STALE, fault_kind(exc))
            except _Stuck as exc:
                self._enter_fault(str(exc), ResultFlag.SENSOR_FAULT | ResultFlag.STUCK, "stuck")
            finally:
                await self._close_driver()
            if self.fault is not None and not self._stop.is_set():
                # not instantly: a chip that just reset or browned out needs a moment
                await self._back_off()

    async def _back_off(self) -> None:
        self._retry_in = self._backoff
        await self._sleep(self._backoff)
        self._backoff = min(self._backoff * 2, self.config.daemon.recovery_backoff_max_s)

    async def _open_sensor(self) -> None:
        settings = self.config.sensor
        worker = self._worker
        try:
            driver, info = await worker.call(self._open_blocking, settings, timeout=OPEN_TIMEOUT_S)
        except TimeoutError:
            self._replace_worker()
            raise SensorIOError(f"sensor open did not finish within {OPEN_TIMEOUT_S:g} s (bus hung?)",
                                bus=settings.bus.kind, address=settings.address) from None
        from gatewayd.pipeline import Pipeline

        self.driver, self.info = driver, info
        p = self.pipeline
        if p is not None and p.info == info and not _pipeline_changes(p.config, self.config):
            p.reset()  # same sensor after a recovery: keep the pipeline (calibration), let it settle again
        else:
            self.pipeline = Pipeline(self.config, info)
        for r in self.runners:
            r.configure(info.odr_hz, settings.fifo_watermark)
        log.info("sensor open: %s at 0x%02X on %s, %g Hz, +-%g g", info.chip, info.address, info.bus,
                 info.odr_hz, info.accel_full_scale_g)

    def _open_blocking(self, settings: SensorSettings) -> tuple[SensorDriver, SensorInfo]:
        clock = make_clock(settings)
        bus = self._open_bus(settings, clock)
        try:
            driver = self._make_driver(settings, bus, clock)
            info = driver.open()
        except BaseException:
            with contextlib.suppress(Exception):
                bus.close()
            raise
        return driver, info

    async def _close_driver(self) -> None:
        driver, self.driver = self.driver, None
        if driver is None:
            return
        try:
            await self._worker.call(driver.close, timeout=STOP_TIMEOUT_S)
        except TimeoutError:
            self._replace_worker()
            log.warning("sensor close did not return within %g s; abandoned", STOP_TIMEOUT_S)
        except Exception as exc:  # closing a failed chip may fail too; the re-open decides
            log.debug("sensor close failed: %r", exc)

    def _replace_worker(self) -> None:
        """The worker is stuck in a bus call: leave it behind (daemon thread) and use a fresh one."""
        self._worker.close()
        self._worker = _Worker("gatewayd-sensor")

    @staticmethod
    def _step(driver: SensorDriver, pipeline: Any, verify: bool,
              profiles: ProfileStage | None = None) -> tuple[SampleBatch, TiltBatch | None]:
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
        tb = pipeline.update(batch)
        return batch, tb if profiles is None else profiles.update(tb)

    async def _read_loop(self) -> None:
        driver = self.driver
        assert driver is not None
        self._last_sample_wall = time.monotonic()
        next_verify = time.monotonic() + VERIFY_INTERVAL_S
        while not self._stop.is_set() and not self._restart_sensor:
            poll, timeout = self._timing()
            t0 = time.monotonic()
            verify = t0 >= next_verify
            if verify:
                next_verify = t0 + VERIFY_INTERVAL_S
            try:
                batch, tb = await self._worker.call(self._step, driver, self.pipeline, verify,
                                                    self.profiles, timeout=timeout + 1.0)
            except TimeoutError:
                self._replace_worker()
                raise _Stale(f"sensor read did not return within {timeout + 1.0:.2f} s (bus hung?)") from None
            now = time.monotonic()
            if batch.flags & (BatchFlag.FIFO_OVERRUN | BatchFlag.TIMESTAMP_GAP):
                self.stats.dropped_samples += int(batch.dropped)  # lost, not settling discards
            if tb is not None and len(tb):
                stuck = self._check_data_faults(tb)
                if stuck:
                    raise _Stuck("output stuck: the same raw reading repeated beyond what noise allows")
                self._last_sample_wall = now
                if self._stale_flagged:
                    self._stale_flagged = False
                    log.info("samples again after a %.2f s gap", now - self._stale_since)
                self.stats.samples += len(batch)
                self.stats.batches += 1
                self._publish_batch(tb)
                lat = (time.monotonic() - t0) * 1e3
                st = self.stats
                st.loop_latency_ms = lat
                st.loop_latency_max_ms = max(st.loop_latency_max_ms, lat)
                st.loop_latency_sum_ms += lat
                if self._confirm_at is not None and st.samples >= self._confirm_at:
                    self._confirm_recovery()
                if not self.ready.is_set():
                    self.ready.set()
                    self.notifier.ready(self._status_text())
                    log.info("ready: first batch of %d samples through", len(batch))
            elif now - self._last_sample_wall > timeout:
                raise _Stale(f"no sample for {now - self._last_sample_wall:.2f} s "
                             f"(sensor.read_timeout_s = {self.config.sensor.read_timeout_s:g})")
            await self._sleep(poll - (time.monotonic() - t0))

    def _enter_fault(self, reason: str, flags: ResultFlag, kind: str = "other") -> None:
        """Outputs invalid at once; count and log once per episode, and once per new kind within it
        (a reset that is followed by a wrong WHO_AM_I on re-open shows both); repeats log at debug."""
        self._publish_urgent(self._fault_result(flags))
        continuing = (self.fault is not None or self._confirm_at is not None
                      or (self._stale_flagged and kind in ("stale", "bus_hung")))
        self._confirm_at = None
        if self.fault is None:
            self.fault = reason
        if continuing:
            if self._stale_flagged and self.fault_kind is None:
                self.fault_kind, self._fault_since = "stale", self._stale_since
                self._episode_kinds = {"stale"}
            if kind not in self._episode_kinds and kind not in ("stale", "bus_hung"):
                self._episode_kinds.add(kind)
                self.stats.faults_by_kind[kind] = self.stats.faults_by_kind.get(kind, 0) + 1
                self.fault = reason
                log.error("sensor fault continues as [%s]: %s", kind, reason)
            else:
                log.debug("sensor fault goes on [%s]: %s", kind, reason)
            return
        self.stats.count_fault(kind)
        self.fault_kind = kind
        self._episode_kinds = {kind}
        self._fault_since = time.monotonic()
        log.error("sensor fault [%s]: %s; outputs flagged %s, recovering (backoff %g s doubling to %g s)",
                  kind, reason, "|".join(f.name or "" for f in ResultFlag if f and f in flags),
                  self.config.daemon.recovery_backoff_s, self.config.daemon.recovery_backoff_max_s)
        self.notifier.status(self._status_text())

    def _confirm_recovery(self) -> None:
        self._confirm_at = None
        self._backoff = self.config.daemon.recovery_backoff_s
        self.stats.recoveries += 1
        log.info("sensor recovered from [%s] after %d failed re-open(s), %.2f s after the fault",
                 self.fault_kind, getattr(self, "_failed_opens", 0), time.monotonic() - self._fault_since)
        self.fault_kind = None
        self.notifier.status(self._status_text())

    def _check_data_faults(self, tb: TiltBatch) -> bool:
        """Open/close data-fault episodes from the batch's flags; True if the output is stuck."""
        seen = int(np.bitwise_or.reduce(tb.flags)) if len(tb) else 0
        if seen & ResultFlag.FIFO_OVERRUN:
            tb.flags[(tb.flags & int(ResultFlag.FIFO_OVERRUN)) != 0] |= int(ResultFlag.STALE)
        if seen & ResultFlag.STUCK:
            return True
        now = time.monotonic()
        for kind, flag in DATA_FAULTS:
            if seen & flag and kind not in self.data_faults:
                self.data_faults[kind] = now
                self.stats.count_fault(kind)
                log.error("data fault [%s]: results flagged %s invalid while it lasts%s", kind, flag.name,
                          "; samples lost in the chip's FIFO (the reader fell behind)"
                          if kind == "fifo_overrun" else "")
            elif not seen & flag and kind in self.data_faults:
                since = self.data_faults.pop(kind)
                self.stats.recoveries += 1
                log.info("data fault [%s] cleared after %.2f s", kind, now - since)
        return False

    async def _stale_main(self) -> None:
        """Flag outputs STALE when no batch arrived within the read timeout, even while a read hangs."""
        while True:
            poll, timeout = self._timing()
            await asyncio.sleep(max(poll, MIN_POLL_S))
            # not while stopping: the sensor task has left on purpose, that is no fault
            if (self.ready.is_set() and self.fault is None and not self._stale_flagged
                    and not self._stop.is_set() and time.monotonic() - self._last_sample_wall > timeout):
                self._stale_flagged = True
                self._stale_since = self._last_sample_wall
                self.stats.count_fault("stale")
                log.error("sensor fault [stale]: no sample for %.2f s; outputs flagged STALE",
                          time.monotonic() - self._last_sample_wall)
                self._publish_urgent(self._fault_result(ResultFlag.STALE))

    def _fault_result(self, flags: ResultFlag) -> TiltResult:
        """Where the data stopped (last sensor time and count), NaN angles, the fault flags."""
        from gatewayd.pipeline import fault_result

        last = self.last_result
        if last is None:
            return fault_result(math.nan, 0, flags, mode=self.config.estimator.mode).latest()
        return self.profiles.update(fault_result(last.t, last.sample_count, flags, mode=last.mode,
                                                 temperature_c=last.temperature_c)).latest()

    # --- reload ------------------------------------------------------------------------------------

    async def reload(self) -> bool:
        """SIGHUP: re-read the config file; refuse an invalid one, apply a valid one. True if applied."""
        async with self._reload_lock:
            if self.config_path is None:
                log.info("SIGHUP: running on the embedded default configuration (no file): nothing to reload")
                return False
            from gatewayd.config.load import ConfigError, load_config

            self.notifier.reloading()
            try:
                new = self.commands.rebase(load_config(self.config_path))
            except ConfigError as exc:
                self.stats.reloads_refused += 1
                problems = "; ".join(str(p) for p in exc.problems) or str(exc)
                log.error("reload refused, the running configuration stays: %s", problems)
                self._reload_done()
                return False
            changed = self.apply(new)
            self.stats.reloads += 1
            log.info("reloaded %s: %s", self.config_path, ", ".join(changed) + " changed" if changed
                     else "no change")
            self._reload_done()
            return True

    def _reload_done(self) -> None:
        """READY=1 ends the reload for systemd, but only once the first batch made us ready at all."""
        if self.ready.is_set():
            self.notifier.ready(self._status_text())
        else:
            self.notifier.status(self._status_text())

    def apply(self, new: Config) -> list[str]:
        """Switch to ``new``, rebuilding only what its changed sections need; returns their names."""
        old = self.config
        changed = [f.name for f in fields(Config) if getattr(old, f.name) != getattr(new, f.name)]
        self.config = new
        if "gateway" in changed:
            set_log_level(new.gateway.log_level)
            if new.gateway.state_dir != old.gateway.state_dir:
                check_state_dir(new.gateway.state_dir)
        if "profiles" in changed or "slope" in changed:
            self.profiles.reconfigure(new.profiles, new.slope)
        if "sensor" in changed:
            self._restart_sensor = True  # the sensor task closes and re-opens, with a new pipeline
            self._wake_up()
        elif _pipeline_changes(old, new) and self.pipeline is not None:
            # keeps a runtime calibration in progress and the learnt gyro bias across slope writes
            self.pipeline.reconfigure(new)
        if "outputs" in changed and self._fixed_outputs is None:
            self._spawn(self._rebuild_outputs(old, new), "outputs-rebuild")
        return changed

    async def _rebuild_outputs(self, old: Config, new: Config) -> None:
        """Restart the outputs whose table changed; the others keep running untouched."""
        changed = {n for n in REGISTRY if getattr(old.outputs, n, None) != getattr(new.outputs, n, None)}
        for r in [r for r in self.runners if r.name in changed]:
            await r.stop()
        self.runners = [r for r in self.runners if r.name not in changed]
        self._start_outputs(build_outputs(new.outputs, only=changed))

    # --- status and watchdog -----------------------------------------------------------------------

    def status_snapshot(self) -> GatewayStatus:
        """What the command layer reports to every output (status registers, objects, keys)."""
        return GatewayStatus(
            gateway_id=self.config.gateway.id, sensor_id=self.config.sensor.id, chip=self.config.sensor.chip,
            firmware_version=firmware_version(), uptime_s=time.monotonic() - self._started_wall,
            samples=self.stats.samples, faults=self.stats.faults, fault=self.fault,
            ready=self.ready.is_set(), last_result=self.last_result,
            outputs={r.name: r.health_text() for r in self.runners},
            calibration=calibration_status(self.pipeline),
            counters=self.counters(), stale=self.stale(),
        )

    def stale(self) -> bool:
        """No new sample within the read timeout (wall s at the emulator's speed): the STALE status."""
        _, timeout = self._timing()
        return self._stale_flagged or time.monotonic() - self._last_sample_wall > timeout

    def push_status(self) -> GatewayStatus:
        """The status pushed with results: `status_snapshot` plus what only the command layer knows
        (saved parameters), computed once per push and shared by every output."""
        return self.commands.status()

    def counters(self) -> dict[str, Any]:
        """Every counter `gatewayd status` and the status outputs show (see gatewayd.status)."""
        st = self.stats
        by_kind = dict.fromkeys(FAULT_KINDS, 0)
        by_kind.update(st.faults_by_kind)
        healths = {r.name: r.output.health() for r in self.runners}
        return {
            "samples": st.samples, "batches": st.batches, "dropped_samples": st.dropped_samples,
            "faults": st.faults, "faults_by_kind": by_kind, "recoveries": st.recoveries,
            "fault_kind": self.fault_kind, "active_data_faults": sorted(self.data_faults),
            "output_errors": {n: h.errors for n, h in healths.items()},
            "output_dropped": {n: r.mailbox.dropped for n, r in zip(healths, self.runners, strict=True)},
            "output_published": {n: h.published for n, h in healths.items()},
            "loop_latency_ms": {"last": st.loop_latency_ms, "max": st.loop_latency_max_ms,
                                "mean": st.loop_latency_sum_ms / st.batches if st.batches else 0.0},
            "open_attempts": st.open_attempts, "reloads": st.reloads, "reloads_refused": st.reloads_refused,
        }

    async def _start_status_server(self) -> None:
        """The `gatewayd status` socket under the state dir; without one the daemon runs on (logged)."""
        from gatewayd.status import StatusServer, socket_path

        path = socket_path(self.config.gateway.state_dir)
        server = StatusServer(path, self.status_snapshot)
        try:
            await server.start()
        except OSError as exc:
            log.warning("status socket %s not available (%s): `gatewayd status` will not answer", path,
                        exc.strerror or exc)
            return
        self.status_server = server
        log.info("status socket: %s", path)

    def healthy(self) -> bool:
        """Fresh samples and no fault: what the watchdog vouches for."""
        _, timeout = self._timing()
        return self.fault is None and self.ready.is_set() and \
            time.monotonic() - self._last_sample_wall <= timeout

    def _status_text(self, rate: float | None = None) -> str:
        parts = []
        if self.fault is not None:
            parts.append(f"SENSOR FAULT ({self.fault}), retry in {self._retry_in:g} s")
        elif not self.ready.is_set():
            parts.append("starting")
        if rate is not None:
            parts.append(f"{rate:.1f} samples/s")
        r = self.last_result
        if r is not None:
            if r.valid:
                parts.append(f"valid, pitch {r.pitch_deg:.3f} roll {r.roll_deg:.3f} deg")
            else:
                parts.append(f"invalid ({'|'.join(f.name or '' for f in ResultFlag if f and f in r.flags)})")
        parts.append(f"{self.stats.faults} faults")
        if self.runners:
            parts.append("outputs: " + ", ".join(r.health_text() for r in self.runners))
        return "; ".join(parts)

    async def _status_main(self) -> None:
        last_samples, last_t = self.stats.samples, time.monotonic()
        while True:
            await asyncio.sleep(self.config.daemon.status_interval_s)
            now = time.monotonic()
            rate = (self.stats.samples - last_samples) / max(now - last_t, 1e-9)
            last_samples, last_t = self.stats.samples, now
            text = self._status_text(rate)
            self.notifier.status(text)
            log.info("status: %s", text)

    async def _watchdog_main(self) -> None:
        interval = self.notifier.watchdog_interval_s
        assert interval is not None
        log.info("systemd watchdog: pinging every %.3g s while samples are fresh", interval)
        while True:
            if self.healthy():
                self.notifier.watchdog()
            await asyncio.sleep(interval)


# --- helpers ---------------------------------------------------------------------------------------


# profiles: the daemon's own stage, reconfigured in place (alarm states and latches kept)
_NOT_PIPELINE = frozenset({"gateway", "outputs", "daemon", "profiles"})


def _pipeline_changes(old: Config, new: Config) -> list[str]:
    """Changed sections the pipeline depends on (all but identity, outputs and supervision)."""
    return [f.name for f in fields(Config)
            if f.name not in _NOT_PIPELINE and getattr(old, f.name) != getattr(new, f.name)]


def check_state_dir(path: str) -> bool:
    """Create the state directory if it is missing (systemd's StateDirectory= does it for the unit; a
    hand-started daemon does it here); log and carry on without saved state if that is not possible."""
    p = Path(path)
    if not p.exists():
        with contextlib.suppress(OSError):
            p.mkdir(mode=0o750, parents=True)
            log.info("state directory %s (gateway.state_dir) created", path)
    if p.is_dir() and os.access(p, os.W_OK | os.X_OK):
        return True
    why = "does not exist" if not p.exists() else \
        ("is not a directory" if not p.is_dir() else "is not writable")
    log.warning("state directory %s (gateway.state_dir) %s: continuing without saved state", path, why)
    return False


_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                    logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """``<priority>`` prefixes that journald turns into the entry's level (no timestamps: it adds them)."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{prio}>" + super().format(record).replace("\n", "\n" + f"<{prio}>")


def setup_logging(level: str) -> None:
    """One line per event to stderr: journald priorities under systemd, timestamps in a terminal."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        if os.environ.get("JOURNAL_STREAM"):
            handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
        else:
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    set_log_level(level)


def set_log_level(level: str) -> None:
    logging.getLogger("gatewayd").setLevel(level.upper())


def run_daemon(config: Config, config_path: Path | None) -> int:
    """`gatewayd run`: run the daemon until SIGTERM/SIGINT; returns the exit code."""
    setup_logging(config.gateway.log_level)

    async def main() -> int:
        return await Daemon(config, config_path).run()

    return asyncio.run(main())
