"""The sensor bus seam: the subset of ``smbus2.SMBus`` the drivers use, and its implementations.

A driver talks to a `SensorBus` and nothing else, so the same driver runs on a real ``/dev/i2c-N``
(smbus2), on the register-level emulator, or on any object a user's ``factory`` returns (a USB-I2C
bridge, a test rig). Implementations follow python-can's bus abstraction: one small interface, one
module per implementation; `open_bus` picks one from ``[sensor.bus]``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class SensorBus(Protocol):
    """What a driver may call. Addresses are 7-bit; registers are 8-bit."""

    def read_byte_data(self, i2c_addr: int, register: int) -> int: ...

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None: ...

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]: ...

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: list[int]) -> None: ...

    def i2c_rdwr(self, *i2c_msgs: Any) -> None:
        """Combined transfer of ``smbus2.i2c_msg`` messages (write register, repeated start, read N)."""
        ...

    def close(self) -> None: ...
