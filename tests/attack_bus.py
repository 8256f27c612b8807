"""A bus factory for attacks from outside the daemon's process (``[sensor.bus] kind = "factory"``,
``factory = "tests.attack_bus:open_bus"``): the register-level emulator behind a switch that a test
flips over a unix datagram socket, the way a flaky USB-I2C bridge or a second master would act.

The daemon runs in its own process (``python -m gatewayd run``); the test sends one word to the
socket named by ``$GATEWAYD_ATTACK_SOCK`` and the next transfer obeys it:

- ``ok``: plain emulator;
- ``short``: block reads return 3 bytes fewer than asked (USB bridges do this);
- ``valueerror``: every transfer raises ValueError (a bridge library's own exception);
- ``absent``: every transfer NACKs (OSError EREMOTEIO): no chip;
- ``silent``: FIFO_STATUS reads 0 (the chip answers, but no sample comes);
- ``fs``: once, CTRL1_XL's full-scale bits are changed behind the driver (a second master, an ESD
  reset of one register); then plain again.

Environment: ``GATEWAYD_ATTACK_MODE`` is the mode at start, ``GATEWAYD_ATTACK_PITCH`` the pose
(deg), ``GATEWAYD_ATTACK_CHIP``/``GATEWAYD_ATTACK_ODR`` the chip and rate the emulated chip is.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
from collections.abc import Sequence
from typing import Any

CTRL1_XL = 0x10
FIFO_STATUS1 = 0x3A
FS_BITS = 0x0C


class AttackBus:
    """smbus2 subset around an `EmulatedBus`, switched by datagrams (see the module docstring)."""

    def __init__(self, inner: Any, control: str | None, mode: str = "ok") -> None:
        self.inner = inner
        self.name = "attack"
        self.mode = mode
        self._sock: socket.socket | None = None
        if control:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(control)
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.bind(control)
            self._sock.setblocking(False)

    def _poll(self) -> None:
        if self._sock is None:
            return
        while True:
            try:
                word = self._sock.recv(64).decode().strip()
            except (BlockingIOError, OSError):
                return
            self.mode = word

    def _enter(self) -> None:
        self._poll()
        if self.mode == "valueerror":
            raise ValueError("bridge: unexpected response frame")
        if self.mode == "absent":
            raise OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))
        if self.mode == "fs":
            self.mode = "ok"
            addr = next(iter(self.inner.chips))  # the one emulated chip
            value = self.inner.read_byte_data(addr, CTRL1_XL)
            self.inner.write_byte_data(addr, CTRL1_XL, value ^ FS_BITS)  # another full scale

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        self._enter()
        return self.inner.read_byte_data(i2c_addr, register)

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._enter()
        self.inner.write_byte_data(i2c_addr, register, value)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        self._enter()
        if self.mode == "silent" and register == FIFO_STATUS1:
            return [0] * length
        data = self.inner.read_i2c_block_data(i2c_addr, register, length)
        if self.mode == "short":
            return list(data)[: max(length - 3, 0)]
        return data

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int]) -> None:
        self._enter()
        self.inner.write_i2c_block_data(i2c_addr, register, data)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


_OPEN: dict[str, AttackBus] = {}


def open_bus() -> AttackBus:
    """The factory: one emulated chip per process, kept across the daemon's re-opens (like a board)."""
    from gatewayd.emulator import make_emulated_bus
    from gatewayd.sensors.clock import SystemClock
    from gatewayd.sensors.settings import EmulatorSettings, SensorSettings

    key = "bus"
    if key in _OPEN:
        bus = _OPEN[key]
        return bus
    pitch = float(os.environ.get("GATEWAYD_ATTACK_PITCH", "5.0"))
    settings = SensorSettings(chip=os.environ.get("GATEWAYD_ATTACK_CHIP", "iis2iclx"),
                              odr_hz=float(os.environ.get("GATEWAYD_ATTACK_ODR", "52")),
                              emulator=EmulatorSettings(scenario="fixed", pitch_deg=pitch, errors="ideal"))
    inner = make_emulated_bus(settings, SystemClock())
    mode = os.environ.get("GATEWAYD_ATTACK_MODE", "ok")
    bus = AttackBus(inner, os.environ.get("GATEWAYD_ATTACK_SOCK"), mode)
    bus.close = lambda: None  # type: ignore[method-assign]  # the daemon closes on re-open: keep the chip
    _OPEN[key] = bus
    return bus


def send(control: str, mode: str) -> None:
    """The test's side: switch the bus of the daemon listening at ``control``."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.sendto(mode.encode(), control)
