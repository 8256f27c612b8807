"""From ``[sensor]`` settings to a bus and a driver: the only place that knows the implementations."""

from __future__ import annotations

import importlib
import inspect
from typing import TYPE_CHECKING, Any

from gatewayd.sensors import registers as R
from gatewayd.sensors.base import SensorDriver
from gatewayd.sensors.bus import SensorBus
from gatewayd.sensors.clock import Clock, ScaledClock, SystemClock

if TYPE_CHECKING:
    from gatewayd.sensors.lsm6dsx import Lsm6dsxDriver
    from gatewayd.sensors.settings import SensorSettings

REQUIRED_BUS_METHODS = ("read_byte_data", "write_byte_data", "read_i2c_block_data",
                        "write_i2c_block_data", "close")  # i2c_rdwr is optional (block reads instead)


def bus_name(settings: SensorSettings) -> str:
    """How messages name the bus: /dev/i2c-N, emulator, or the factory."""
    kind = settings.bus.kind
    if kind == "i2c":
        return f"/dev/i2c-{settings.bus.number}"
    if kind == "factory":
        return f"factory {settings.bus.factory}"
    return "emulator"


def default_clock(settings: SensorSettings) -> Clock:
    """Wall time on hardware; the emulator's `speed` scales it."""
    if settings.bus.kind == "emulator":
        return ScaledClock(settings.emulator.speed)
    return SystemClock()


def open_bus(settings: SensorSettings, clock: Clock) -> SensorBus:
    """The bus ``[sensor.bus]`` asks for; ValueError naming the key for a bad factory."""
    kind = settings.bus.kind
    if kind == "i2c":
        from gatewayd.sensors.i2c import I2cBus

        return I2cBus(settings.bus.number)
    if kind == "emulator":
        from gatewayd.emulator import make_emulated_bus

        return make_emulated_bus(settings, clock)
    if kind == "factory":
        return _factory_bus(settings.bus.factory, settings)
    raise ValueError(f"sensor.bus.kind = {kind!r}: expected one of 'i2c', 'emulator', 'factory'")


def resolve_factory(spec: str, key: str = "sensor.bus.factory") -> Any:
    """The callable a ``"module:callable"`` spec names, checked without calling it: the module imports
    (importing is what a factory module is for), the attribute exists, is callable and accepts a
    call without arguments. ValueError naming the key otherwise (check-config and open alike)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"{key} = {spec!r}: expected \"module:callable\", e.g. \"mypkg.bridge:open_bus\"")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or whatever the module raises while importing
        raise ValueError(f"{key} = {spec!r}: cannot import module {module_name!r}: {exc}") from exc
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise ValueError(f"{key} = {spec!r}: module {module_name!r} has no callable {attr!r}")
    try:
        inspect.signature(factory).bind()
    except TypeError as exc:
        raise ValueError(f"{key} = {spec!r}: {attr} cannot be called without arguments ({exc}); expected a "
                         "function returning the bus") from None
    except ValueError:
        pass  # no signature to inspect (some builtins): the call decides
    return factory


def _factory_bus(spec: str, settings: SensorSettings) -> SensorBus:
    key = "sensor.bus.factory"
    factory = resolve_factory(spec, key)
    try:
        bus = factory()
    except Exception as exc:
        raise ValueError(f"{key} = {spec!r}: the factory raised {type(exc).__name__}: {exc}") from exc
    missing = [m for m in REQUIRED_BUS_METHODS if not callable(getattr(bus, m, None))]
    if missing:
        raise ValueError(f"{key} = {spec!r}: the returned {type(bus).__name__} lacks the bus method(s) "
                         f"{', '.join(missing)} (smbus2.SMBus subset: {', '.join(REQUIRED_BUS_METHODS)})")
    return bus


def driver_class(chip: str) -> type[Lsm6dsxDriver]:
    """The driver class for ``sensor.chip``; config validation asks it for the register arithmetic."""
    if chip == R.IIS2ICLX:
        from gatewayd.sensors.iis2iclx import Iis2iclxDriver

        return Iis2iclxDriver
    if chip == R.ISM330DHCX:
        from gatewayd.sensors.ism330dhcx import Ism330dhcxDriver

        return Ism330dhcxDriver
    raise ValueError(f"sensor.chip = {chip!r}: expected one of {', '.join(R.CHIPS)}")


def make_driver(settings: SensorSettings, bus: SensorBus, clock: Clock) -> SensorDriver:
    """The driver for ``sensor.chip`` (not opened yet)."""
    return driver_class(settings.chip)(settings, bus, clock, bus_name(settings))
