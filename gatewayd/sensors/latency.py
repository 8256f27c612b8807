"""How many samples per FIFO batch: from a latency target, within the I2C and CPU budget.

A sample's age when the reader fetches it is at most one batch (``W / ODR``: the oldest sample of a
batch waited for the ``W - 1`` after it) plus the read itself. So a target ``L`` allows
``W = floor((L - READ_OVERHEAD_S) * ODR)`` samples per batch. Smaller batches mean more wake-ups and
more I2C transactions, each with its fixed cost (addressing, the FIFO status read), so ``W`` has a
floor: the poll rate the sensor task can afford (`MAX_POLL_HZ`) and the share of the 400 kHz bus the
sensor may take (`I2C_BUDGET_FRACTION`). ``[sensor] fifo_watermark`` > 0 fixes ``W`` instead.

The auto target (``max_latency_ms = 0``) is one sample period + `LATENCY_MARGIN_S`; where the budget
does not allow it, the smallest batch the budget allows is used. An explicit target the budget cannot
meet is a configuration error naming the shortest target that fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from gatewayd.sensors import registers as R

LATENCY_MARGIN_S = 0.005  # auto target: one sample period + 5 ms
READ_OVERHEAD_S = 0.002  # status + FIFO read, decode, pipeline, hand-off to outputs (measured ~1 ms)
MAX_POLL_HZ = 500.0  # sensor-task wake-ups per second (the daemon's poll floor is 2 ms)
I2C_BUS_HZ = 400_000  # fast mode: the bus speed the budget assumes
I2C_BUDGET_FRACTION = 0.6  # of the bus bit rate the sensor stream may use (start/stop, other devices)
TS_WORDS_PER_SAMPLE = 1.0 / 8  # one timestamp word every 8 batch events (driver TS_DECIMATION_CODE 2)
FIFO_LIMIT_WORDS = R.FIFO_DEPTH_WORDS // 2  # half the FIFO stays free as margin for a late read
# I2C bits on the wire: each byte 8 bits + ACK; a register read is START, address+W, register,
# repeated START, address+R, data..., STOP
_BITS_PER_BYTE = 9
_READ_OVERHEAD_BYTES = 3  # address+W, register, address+R
_START_STOP_BITS = 3


@dataclass(frozen=True, slots=True)
class BusLoad:
    """What one configuration costs on the I2C bus (per second and per sample)."""

    batch_samples: int
    polls_per_s: float
    transactions_per_s: float  # FIFO_STATUS read + FIFO burst per poll
    bytes_per_sample: float  # on the wire, amortised: FIFO words, timestamp words, status and addressing
    bits_per_s: float
    utilisation: float  # of I2C_BUS_HZ


def words_per_sample(chip: str) -> float:
    """FIFO words one sample takes: accel (+ gyro) + the timestamp share."""
    return (2.0 if chip == R.ISM330DHCX else 1.0) + TS_WORDS_PER_SAMPLE


def bus_load(chip: str, odr_hz: float, batch_samples: int) -> BusLoad:
    """I2C cost of reading ``batch_samples`` per poll at ``odr_hz`` (the driver's read pattern)."""
    polls = odr_hz / batch_samples
    words = math.ceil(batch_samples * words_per_sample(chip))
    status_bits = (_READ_OVERHEAD_BYTES + 2) * _BITS_PER_BYTE + _START_STOP_BITS
    fifo_bits = (_READ_OVERHEAD_BYTES + words * R.FIFO_WORD_BYTES) * _BITS_PER_BYTE + _START_STOP_BITS
    bits = polls * (status_bits + fifo_bits)
    return BusLoad(batch_samples, polls, 2 * polls, bits / _BITS_PER_BYTE / odr_hz, bits, bits / I2C_BUS_HZ)


def budget_floor(chip: str, odr_hz: float) -> int:
    """The smallest batch the CPU (poll rate) and I2C budgets allow."""
    w = max(1, math.ceil(odr_hz / MAX_POLL_HZ))
    limit = max_batch_samples(chip)
    while w < limit and bus_load(chip, odr_hz, w).utilisation > I2C_BUDGET_FRACTION:
        w += 1
    return min(w, limit)


def max_batch_samples(chip: str) -> int:
    """The largest batch that fits in half the FIFO."""
    return int(FIFO_LIMIT_WORDS / words_per_sample(chip))


def target_latency_s(odr_hz: float, max_latency_ms: float) -> float:
    """The latency target: the configured one, or one sample period + LATENCY_MARGIN_S."""
    return max_latency_ms / 1e3 if max_latency_ms > 0 else 1.0 / odr_hz + LATENCY_MARGIN_S


def batch_samples(settings: Any) -> int:
    """Samples per FIFO batch for ``[sensor]`` settings; ValueError naming the key for a target not met.

    ``fifo_watermark`` > 0 is used as given; 0 derives it from ``max_latency_ms``.
    """
    fixed = int(settings.fifo_watermark)
    if fixed > 0:
        return fixed
    chip, odr = str(settings.chip), float(settings.odr_hz)
    target = target_latency_s(odr, float(settings.max_latency_ms))
    by_latency = math.floor((target - READ_OVERHEAD_S) * odr)
    floor = budget_floor(chip, odr)
    if by_latency >= floor:
        return min(by_latency, max_batch_samples(chip))
    if float(settings.max_latency_ms) > 0:
        shortest = (floor / odr + READ_OVERHEAD_S) * 1e3
        raise ValueError(
            f"sensor.fifo_watermark = 0 (derived): a sensor.max_latency_ms of at least {math.ceil(shortest)} "
            f"ms at {odr:g} Hz ({settings.max_latency_ms:g} ms is below what batches of {floor} samples, the "
            f"smallest within the budget of {MAX_POLL_HZ:g} reads/s and {I2C_BUDGET_FRACTION:.0%} of a "
            f"{I2C_BUS_HZ // 1000} kHz I2C bus, allow), or a fixed sensor.fifo_watermark")
    return floor


def expected_age_s(odr_hz: float, samples: int) -> float:
    """Worst age of a sample when read: a whole batch waited, plus the read."""
    return samples / odr_hz + READ_OVERHEAD_S
