"""`EmulatedBus`: the smbus2 subset of `SensorBus`, routing by 7-bit address to emulated chips.

It behaves like a Linux ``/dev/i2c-N`` seen through smbus2: a missing address NACKs (OSError
EREMOTEIO), ``read_i2c_block_data`` is limited to 32 bytes (ValueError, as smbus2), and
``i2c_rdwr`` takes ``smbus2.i2c_msg`` messages (write register + repeated start + read N, or a
plain write). It accumulates the CPU time spent inside the emulation in `busy_s` so a benchmark
can report the emulator's own cost apart from the driver's.
"""

from __future__ import annotations

import ctypes
import time
from collections.abc import Sequence
from typing import Any

from gatewayd.emulator.chip import Lsm6dsxChip
from gatewayd.emulator.faults import ChipFaults, nack_error

SMBUS_BLOCK_MAX = 32
I2C_M_RD = 0x0001
I2C_MSG_MAX = 8192  # Linux I2C_RDWR rejects longer messages (EINVAL)


class EmulatedBus:
    """One emulated I2C segment with chips at their addresses."""

    def __init__(self, chips: dict[int, Lsm6dsxChip] | None = None, name: str = "emulator") -> None:
        self.name = name
        self.chips: dict[int, Lsm6dsxChip] = dict(chips or {})
        self.busy_s = 0.0
        self.transfers = 0
        self.closed = False

    def attach(self, address: int, chip: Lsm6dsxChip) -> None:
        if not 0x03 <= address <= 0x77:
            raise ValueError(f"{self.name}: 0x{address:02X} is not a 7-bit I2C device address")
        self.chips[address] = chip

    def faults(self, address: int) -> ChipFaults:
        return self.chips[address].faults

    def _chip(self, address: int) -> Lsm6dsxChip:
        self.transfers += 1
        chip = self.chips.get(address)
        if chip is None:
            raise nack_error()
        chip.faults.check_transfer()
        return chip

    # --- smbus2 subset -----------------------------------------------------------------------
    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        t = time.perf_counter()
        try:
            return self._chip(i2c_addr).read(register, 1)[0]
        finally:
            self.busy_s += time.perf_counter() - t

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        t = time.perf_counter()
        try:
            self._chip(i2c_addr).write(register, (value,))
        finally:
            self.busy_s += time.perf_counter() - t

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if length > SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        t = time.perf_counter()
        try:
            return list(self._chip(i2c_addr).read(register, length))
        finally:
            self.busy_s += time.perf_counter() - t

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        t = time.perf_counter()
        try:
            self._chip(i2c_addr).write(register, bytes(data))
        finally:
            self.busy_s += time.perf_counter() - t

    def i2c_rdwr(self, *i2c_msgs: Any) -> None:
        """Combined transfers: [write reg, read N] pairs and [write reg + data] messages, in order."""
        t = time.perf_counter()
        try:
            pending_reg: tuple[int, int] | None = None  # (address, register) set by a 1-byte write
            for msg in i2c_msgs:
                if msg.len > I2C_MSG_MAX:
                    raise OSError(22, f"i2c_msg of {msg.len} bytes exceeds the {I2C_MSG_MAX}-byte limit")
                if msg.flags & I2C_M_RD:
                    if pending_reg is None or pending_reg[0] != msg.addr:
                        raise OSError(22, "emulated chips need the register address written before a read")
                    data = self._chip(msg.addr).read(pending_reg[1], msg.len)
                    ctypes.memmove(msg.buf, data, msg.len)
                    pending_reg = None
                else:
                    payload = ctypes.string_at(msg.buf, msg.len)
                    if not payload:
                        self._chip(msg.addr)  # address probe
                        continue
                    if len(payload) == 1:
                        self._chip(msg.addr)
                        pending_reg = (msg.addr, payload[0])
                    else:
                        self._chip(msg.addr).write(payload[0], payload[1:])
                        pending_reg = None
        finally:
            self.busy_s += time.perf_counter() - t

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> EmulatedBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
