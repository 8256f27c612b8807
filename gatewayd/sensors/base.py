"""What a sensor driver produces (`SampleBatch`) and promises (`SensorDriver`), and its errors.

A driver knows registers and units, nothing of angles or protocols. It turns FIFO words into a
`SampleBatch` in physical units (g, dps, degrees C, seconds of sensor time); calibration and the
estimators take it from there.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from enum import IntFlag

import numpy as np


class BatchFlag(IntFlag):
    """Conditions the driver saw while reading one batch; they travel with the data to every output."""

    NONE = 0
    FIFO_OVERRUN = 0x01  # FIFO_OVR_IA / OVR_LATCHED: samples were lost before this batch
    ACCEL_SATURATED = 0x02  # a raw accel word hit the int16 rail (full scale exceeded)
    GYRO_SATURATED = 0x04
    SETTLING = 0x08  # samples dropped as filter settling (after start or reconfiguration)
    TIMESTAMP_GAP = 0x10  # sensor time jumped more than 1.5 sample periods
    TEMPERATURE_RANGE = 0x20  # temperature outside the chip's operating range
    STUCK = 0x40  # output words identical beyond what noise allows (stuck output)


@dataclass(frozen=True, slots=True)
class SensorInfo:
    """Static facts about the configured sensor, fixed after `SensorDriver.open`."""

    chip: str
    bus: str  # human-readable bus name for messages, e.g. "/dev/i2c-1" or "emulator"
    address: int
    accel_axes: int  # 2 for IIS2ICLX, 3 for ISM330DHCX
    has_gyro: bool
    odr_hz: float  # nominal ODR
    accel_full_scale_g: float
    accel_sensitivity_g_per_lsb: float
    gyro_full_scale_dps: float = 0.0
    gyro_sensitivity_dps_per_lsb: float = 0.0
    lpf2_divisor: int = 0  # 0 = LPF2 off (bandwidth ODR/2)
    timestamp_tick_s: float = 25e-6  # after the INTERNAL_FREQ_FINE trim

    @property
    def bandwidth_hz(self) -> float:
        return self.odr_hz / (self.lpf2_divisor or 2)


@dataclass(frozen=True, slots=True)
class SampleBatch:
    """Consecutive samples read from the FIFO in one go, in physical units.

    Rows are samples. ``accel_g`` is always (N, 3); on a 2-axis sensor the z column is NaN so that
    code downstream never mistakes a missing axis for 0 g. ``gyro_dps`` is (N, 3) or None.
    """

    # (N,) seconds of sensor time: the FIFO timestamps (unwrapped) from the driver clock's time at the
    # counter's reset, so on that clock's scale (emulator time; time.monotonic() on hardware); monotonic
    t: np.ndarray
    accel_g: np.ndarray  # (N, 3)
    gyro_dps: np.ndarray | None = None  # (N, 3)
    temperature_c: float = math.nan  # latest temperature reading in or before this batch
    flags: BatchFlag = BatchFlag.NONE
    accel_axes: int = 3
    # samples LOST before or inside this batch (FIFO overrun, timestamp gap, a tick missing a word):
    # data the chip measured and nobody will see. Estimators treat it as a hole in the stream.
    dropped: int = 0
    # samples DISCARDED on purpose: filter settling after start or reconfiguration (ST's count and the
    # DRDY_MASK markers) and words that carry no complete sample yet. Not a fault: the stream starts.
    discarded: int = 0
    extra: dict[str, float] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def empty(cls, accel_axes: int = 3, has_gyro: bool = False) -> SampleBatch:
        return cls(
            t=np.zeros(0),
            accel_g=np.zeros((0, 3)),
            gyro_dps=np.zeros((0, 3)) if has_gyro else None,
            accel_axes=accel_axes,
        )


class SensorError(Exception):
    """A sensor problem with the bus, address and register it concerns, for a message a person can act on."""

    def __init__(self, message: str, *, bus: str = "", address: int | None = None,
                 register: int | None = None) -> None:
        where = []
        if bus:
            where.append(f"bus {bus}")
        if address is not None:
            where.append(f"address 0x{address:02X}")
        if register is not None:
            where.append(f"register 0x{register:02X}")
        super().__init__(f"{message} ({', '.join(where)})" if where else message)
        self.bus = bus
        self.address = address
        self.register = register


class SensorNotFound(SensorError):
    """No ACK at the address: chip missing, wrong address or bus."""


class SensorIdentityError(SensorError):
    """WHO_AM_I did not read 0x6B."""


class SensorConfigError(SensorError):
    """A configuration register did not read back what was written (or a chip reset was detected)."""


class SensorIOError(SensorError):
    """A transfer failed mid-run (NACK, timeout); the daemon retries with backoff."""


class SensorDriver(abc.ABC):
    """A configured chip behind a `SensorBus`. Blocking calls: the daemon runs them off the event loop."""

    info: SensorInfo

    @abc.abstractmethod
    def open(self) -> SensorInfo:
        """Identity check, soft reset, configure, verify by read-back, start the FIFO; returns the info."""

    @abc.abstractmethod
    def fifo_level(self) -> int:
        """Unread FIFO words (DIFF_FIFO)."""

    @abc.abstractmethod
    def read_batch(self) -> SampleBatch:
        """Read every available FIFO word, decode by tag, drop settling samples, convert to units."""

    @abc.abstractmethod
    def verify_configuration(self) -> None:
        """Read the configuration back; raises SensorConfigError if the chip lost it (reset mid-run)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Put the chip in power-down and release the bus."""
