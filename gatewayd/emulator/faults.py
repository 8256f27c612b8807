"""Faults an emulated chip can be told to show at run time (tests, fault-recovery drills).

Each is what a real installation produces: a NACK (Linux i2c-dev raises OSError EREMOTEIO), a
bus timeout (ETIMEDOUT, e.g. a stretched clock), a cut cable (NACK until reconnected), a stuck
output (the FIFO and OUT registers repeat the last word), a brown-out (all registers back to their
reset values, FIFO cleared) and a foreign part answering at the address (wrong WHO_AM_I).

Physical conditions enter *before* the chip's digital side, so the chip model quantises, clips and
batches them exactly as the silicon would: an extra specific force (a shock or a mounting knock
beyond full scale saturates the int16 words), a die temperature override (out of the operating
range), and a transfer that blocks for a while (a stalled reader: the FIFO keeps filling and
overruns, as when the host is starved of CPU or the bus is clock-stretched).
"""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass

import numpy as np


def nack_error() -> OSError:
    return OSError(errno.EREMOTEIO, os.strerror(errno.EREMOTEIO))


def timeout_error() -> OSError:
    return OSError(errno.ETIMEDOUT, os.strerror(errno.ETIMEDOUT))


@dataclass
class ChipFaults:
    """Switches read by the chip model and the bus on every transfer. Mutate them while running."""

    nack_transfers: int = 0  # the next n transfers NACK, then the chip answers again
    timeout_transfers: int = 0  # the next n transfers time out
    disconnected: bool = False  # every transfer NACKs until `reconnect()`
    stuck: bool = False  # FIFO and OUT registers repeat the last sample word
    who_am_i: int | None = None  # WHO_AM_I reads this instead of 0x6B
    reset_pending: bool = False  # brown-out applied at the next access
    extra_accel_g: tuple[float, float, float] | None = None  # added to the specific force (g, sensor axes)
    temperature_c: float | None = None  # die temperature the element reads instead of the source's
    stall_s: float = 0.0  # the next transfer blocks this many wall seconds, then goes through

    def nack(self, transfers: int = 1) -> None:
        self.nack_transfers += transfers

    def timeout(self, transfers: int = 1) -> None:
        self.timeout_transfers += transfers

    def disconnect(self) -> None:
        self.disconnected = True

    def reconnect(self) -> None:
        self.disconnected = False

    def brownout(self) -> None:
        """Registers to reset values and FIFO cleared, as after a supply dip (applied at the next access)."""
        self.reset_pending = True

    def shock(self, accel_g: tuple[float, float, float] | None) -> None:
        """Add a specific force (g) to what the element feels; None ends it. Past full scale: saturation."""
        self.extra_accel_g = None if accel_g is None else tuple(float(a) for a in accel_g)  # type: ignore

    def temperature(self, celsius: float | None) -> None:
        """Force the die temperature (None: back to the source's)."""
        self.temperature_c = None if celsius is None else float(celsius)

    def stall(self, seconds: float) -> None:
        """Block the next transfer for ``seconds`` of wall time (a stalled reader; the FIFO overruns)."""
        self.stall_s = float(seconds)

    def apply_analog(self, accel_g: np.ndarray, temperature_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The element's inputs with the armed physical conditions added (new arrays; no-op when none)."""
        if self.extra_accel_g is not None:
            accel_g = accel_g + np.asarray(self.extra_accel_g, dtype=float)
        if self.temperature_c is not None:
            temperature_c = np.full_like(temperature_c, self.temperature_c)
        return accel_g, temperature_c

    @property
    def analog_active(self) -> bool:
        return self.extra_accel_g is not None or self.temperature_c is not None

    def check_transfer(self) -> None:
        """Raise the OSError the Linux adapter would give for this transfer, if a fault is armed."""
        if self.stall_s > 0:
            seconds, self.stall_s = self.stall_s, 0.0
            time.sleep(seconds)
        if self.disconnected:
            raise nack_error()
        if self.nack_transfers > 0:
            self.nack_transfers -= 1
            raise nack_error()
        if self.timeout_transfers > 0:
            self.timeout_transfers -= 1
            raise timeout_error()
