"""Faults an emulated chip can be told to show at run time (tests, fault-recovery drills).

Each is what a real installation produces: a NACK (Linux i2c-dev raises OSError EREMOTEIO), a
bus timeout (ETIMEDOUT, e.g. a stretched clock), a cut cable (NACK until reconnected), a stuck
output (the FIFO and OUT registers repeat the last word), a brown-out (all registers back to their
reset values, FIFO cleared) and a foreign part answering at the address (wrong WHO_AM_I).
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass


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

    def check_transfer(self) -> None:
        """Raise the OSError the Linux adapter would give for this transfer, if a fault is armed."""
        if self.disconnected:
            raise nack_error()
        if self.nack_transfers > 0:
            self.nack_transfers -= 1
            raise nack_error()
        if self.timeout_transfers > 0:
            self.timeout_transfers -= 1
            raise timeout_error()
