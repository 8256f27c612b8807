"""Bus selection (`open_bus`, `make_driver`), the real I2C wrapper's errors and the clocks."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from gatewayd.config.schema import BusSettings, EmulatorSettings, SensorSettings
from gatewayd.emulator.bus import EmulatedBus
from gatewayd.emulator.chip import Lsm6dsxChip, PoseSource
from gatewayd.sensors.base import SensorNotFound
from gatewayd.sensors.clock import ManualClock, ScaledClock, SystemClock
from gatewayd.sensors.iis2iclx import Iis2iclxDriver
from gatewayd.sensors.ism330dhcx import Ism330dhcxDriver
from gatewayd.sensors.open import bus_name, default_clock, make_driver, open_bus

CLOCK = ManualClock()


def _factory_module() -> str:
    """Register a user module whose factories return an emulated bus, an incomplete one, or junk."""
    mod = types.ModuleType("user_bridge_for_tests")

    def good() -> EmulatedBus:
        bus = EmulatedBus(name="usb-bridge")
        bus.attach(0x6A, Lsm6dsxChip("iis2iclx", PoseSource(accel_g=(0.0, 0.5, 0.87)), CLOCK))
        return bus

    class Partial:
        def read_byte_data(self, a: int, r: int) -> int:
            return 0

    mod.good = good
    mod.partial = Partial
    mod.not_callable = 42
    sys.modules[mod.__name__] = mod
    return mod.__name__


def test_factory_bus_runs_the_real_driver() -> None:
    name = _factory_module()
    settings = SensorSettings(chip="iis2iclx", bus=BusSettings(kind="factory", factory=f"{name}:good"))
    bus = open_bus(settings, CLOCK)
    drv = make_driver(settings, bus, CLOCK)
    assert isinstance(drv, Iis2iclxDriver) and drv.bus_name == f"factory {name}:good"
    drv.open()
    CLOCK.advance(0.5)
    b = drv.read_batch()
    assert len(b) == pytest.approx(26 - 2, abs=1)
    assert np.all(b.accel_g[:, 1] == round(0.5 / 0.061e-3) * 0.061e-3)


@pytest.mark.parametrize(("spec", "message"), [
    ("nocolon", "expected \"module:callable\""),
    ("no_such_module_xyz:f", "cannot import module 'no_such_module_xyz'"),
    ("{m}:missing", "has no callable 'missing'"),
    ("{m}:not_callable", "has no callable 'not_callable'"),
    ("{m}:partial", "lacks the bus method\\(s\\) write_byte_data, read_i2c_block_data"),
])
def test_factory_errors_name_the_key(spec: str, message: str) -> None:
    spec = spec.format(m=_factory_module())
    settings = SensorSettings(bus=BusSettings(kind="factory", factory=spec))
    with pytest.raises(ValueError, match=r"sensor\.bus\.factory = .*" + message):
        open_bus(settings, CLOCK)


def test_emulator_kind_and_make_driver_by_chip() -> None:
    settings = SensorSettings(chip="ism330dhcx", address=0x6B, odr_hz=104.0, accel_full_scale_g=4.0,
                              bus=BusSettings(kind="emulator"), emulator=EmulatorSettings(freq_fine=7))
    clock = ManualClock()
    bus = open_bus(settings, clock)
    assert isinstance(bus, EmulatedBus) and 0x6B in bus.chips
    assert bus.read_byte_data(0x6B, 0x63) == 7
    drv = make_driver(settings, bus, clock)
    assert isinstance(drv, Ism330dhcxDriver) and drv.bus_name == "emulator"
    assert isinstance(default_clock(settings), ScaledClock)
    assert isinstance(default_clock(SensorSettings(bus=BusSettings(kind="i2c"))), SystemClock)


def test_missing_i2c_adapter_names_the_device() -> None:
    settings = SensorSettings(bus=BusSettings(kind="i2c", number=254))
    assert bus_name(settings) == "/dev/i2c-254"
    with pytest.raises(SensorNotFound, match=r"/dev/i2c-254 does not exist.*bus /dev/i2c-254"):
        open_bus(settings, CLOCK)


def test_clocks() -> None:
    c = ManualClock(5.0)
    c.sleep(0.25)
    c.advance(0.75)
    assert c.now() == 6.0
    with pytest.raises(ValueError):
        c.advance(-1.0)
    s = ScaledClock(1000.0)
    t0 = s.now()
    s.sleep(0.5)  # 0.5 ms of wall time
    assert 0.5 <= s.now() - t0 < 50.0  # at least the emulated half second, generous upper bound for load
    with pytest.raises(ValueError):
        ScaledClock(0.0)
