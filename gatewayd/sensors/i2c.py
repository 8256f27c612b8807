"""The real bus: ``/dev/i2c-N`` through smbus2, with errors that name the adapter."""

from __future__ import annotations

import errno
from collections.abc import Sequence
from typing import Any

from gatewayd.sensors.base import SensorError, SensorNotFound


class I2cBus:
    """`SensorBus` on a Linux I2C adapter; a thin wrapper so messages say which /dev/i2c-N failed."""

    def __init__(self, number: int) -> None:
        import smbus2

        self.number = int(number)
        self.name = f"/dev/i2c-{self.number}"
        try:
            self._bus = smbus2.SMBus(self.number)
        except FileNotFoundError as exc:
            raise SensorNotFound(f"I2C adapter {self.name} does not exist (is the i2c-dev module loaded, "
                                 f"is sensor.bus.number right?)", bus=self.name) from exc
        except PermissionError as exc:
            raise SensorError(f"no permission to open {self.name} (run as a member of group i2c)",
                              bus=self.name) from exc
        except OSError as exc:
            raise SensorError(f"cannot open {self.name}: {errno.errorcode.get(exc.errno or 0, exc.errno)} "
                              f"{exc.strerror}", bus=self.name) from exc

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self._bus.read_byte_data(i2c_addr, register)

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._bus.write_byte_data(i2c_addr, register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        return self._bus.read_i2c_block_data(i2c_addr, register, length)

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        self._bus.write_i2c_block_data(i2c_addr, register, list(data))

    def i2c_rdwr(self, *i2c_msgs: Any) -> None:
        self._bus.i2c_rdwr(*i2c_msgs)

    def close(self) -> None:
        self._bus.close()
