"""The real ISM330DHCX driver (accel + gyro pairs) against the register-level emulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.config.schema import SensorSettings
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.chip import PoseSource
from gatewayd.sensors.base import BatchFlag, SensorConfigError
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.ism330dhcx import Ism330dhcxDriver

SIGMA_G = 1e-4  # accel white noise per sample, g
SIGMA_DPS = 0.05  # gyro white noise per sample, dps
LSB_G = 0.122e-3  # 4 g
LSB_DPS = 17.5e-3  # 500 dps
RATE = np.array([1.5, -3.0, 20.0])


def setup(source: PoseSource | None = None, **kw):
    kw = {"accel_full_scale_g": 4.0, "gyro_full_scale_dps": 500.0, "odr_hz": 104.0, **kw}
    settings = SensorSettings(chip="ism330dhcx", **kw)
    clock = ManualClock()
    src = source or PoseSource.from_angles(-15.0, 30.0, gyro_dps=RATE, accel_noise_g=SIGMA_G,
                                           gyro_noise_dps=SIGMA_DPS)
    bus = make_emulated_bus(settings, clock, src)
    return clock, bus.chips[0x6A], Ism330dhcxDriver(settings, bus, clock, "emulator")


def run(clock: ManualClock, drv: Ism330dhcxDriver, seconds: float, step: float = 0.2) -> list:
    out = []
    for _ in range(round(seconds / step)):
        clock.advance(step)
        out.append(drv.read_batch())
    return out


def test_open_writes_the_reference_bytes() -> None:
    clock, chip, drv = setup()
    drv.open()
    # 104 Hz (4), 4 g (10), 500 dps (0x4), derived watermark 1 sample * 2.125 -> 3 words, BDR 104 Hz
    assert chip.writes == [(0x12, 0x05), (0x12, 0x84), (0x18, 0xE2), (0x12, 0x44), (0x13, 0x08), (0x19, 0x20),
                           (0x07, 0x03), (0x08, 0x00), (0x09, 0x44), (0x0A, 0x96), (0x17, 0x00),
                           (0x42, 0xAA), (0x10, 0x48), (0x11, 0x44)]
    # the timestamp reset comes before any sensor runs; accel and gyro start in one 2-byte burst
    run(clock, drv, 0.4)
    drv.close()
    assert chip.reserved_writes == [] and chip.readonly_writes == []


def test_pairs_decode_to_pose_and_rate() -> None:
    clock, _, drv = setup()
    info = drv.open()
    assert info.has_gyro and info.accel_axes == 3
    batches = run(clock, drv, 3.0)
    a = np.concatenate([b.accel_g for b in batches])
    g = np.concatenate([b.gyro_dps for b in batches])
    t = np.concatenate([b.t for b in batches])
    p, r = math.radians(-15.0), math.radians(30.0)
    truth = np.array([math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p)])
    n = a.shape[0]
    assert n == g.shape[0] == pytest.approx(3 * 104 - 3, abs=2)  # one row per gyro+accel tick
    # mean within 5 sigma of the mean plus 0.1 LSB (noise dithers the quantiser)
    assert np.all(np.abs(a.mean(0) - truth) < 5 * SIGMA_G / math.sqrt(n) + 0.1 * LSB_G)
    assert np.all(np.abs(g.mean(0) - RATE) < 5 * SIGMA_DPS / math.sqrt(n) + 0.1 * LSB_DPS)
    # per sample: 6 sigma + 1 LSB
    assert np.all(np.abs(a - truth) < 6 * SIGMA_G + LSB_G)
    assert np.all(np.abs(g - RATE) < 6 * SIGMA_DPS + LSB_DPS)
    assert np.allclose(np.diff(t), 1 / 104, atol=2 * 25e-6)
    assert all(b.flags & ~BatchFlag.SETTLING == 0 for b in batches)


def test_settling_overrun_and_gyro_saturation() -> None:
    clock, chip, drv = setup(PoseSource(gyro_dps=(600.0, 0.0, 0.0)), lpf2_divisor=45)
    drv.open()
    first = run(clock, drv, 1.0, step=1.0)[0]
    # base 3 + ODR/45 settling 38 = 41; the gyro X sits on the +rail (>= 0x7FFD) from the start, which
    # reads as a DRDY_MASK marker for the marker window: 41 + max(3, 41 // 2) = 61 ticks, then saturated
    assert first.discarded == 61 and first.dropped == 0 and first.flags & BatchFlag.SETTLING
    assert first.flags & BatchFlag.GYRO_SATURATED and not first.flags & BatchFlag.ACCEL_SATURATED
    assert np.all(first.gyro_dps[:, 0] == pytest.approx(32767 * LSB_DPS))
    got = len(first) + first.discarded
    clock.advance(10.0)
    b = drv.read_batch()
    assert b.flags & BatchFlag.FIFO_OVERRUN and b.flags & BatchFlag.TIMESTAMP_GAP
    start = math.floor((chip.timestamp_reset_at - chip._t0) * chip._xl.f) + 1
    assert got + len(b) + b.dropped == chip.samples_generated - start  # every tick read or counted


def test_split_tick_is_carried_to_the_next_batch() -> None:
    clock, _, drv = setup(PoseSource(accel_g=(0.0, 0.0, 1.0), gyro_dps=(5.0, 0.0, 0.0)))
    drv.open()
    clock.advance(1.0)
    level = drv.fifo_level()
    data = drv._read_fifo_words(level)
    tags = np.frombuffer(data, np.uint8)[::7] >> 3
    cut = int(np.flatnonzero(tags == 1)[-3]) + 1  # end the first read right after a gyro word
    b1, b2 = drv.decode(data[: cut * 7]), drv.decode(data[cut * 7:])
    assert len(b1) + len(b2) + b1.dropped + b2.dropped + b1.discarded + b2.discarded == \
        int(np.count_nonzero(tags == 2))
    t = np.concatenate([b1.t, b2.t])
    assert np.allclose(np.diff(t), 1 / 104, atol=2 * 25e-6)  # no tick lost or duplicated at the split
    gx = np.concatenate([b1.gyro_dps, b2.gyro_dps])[:, 0]
    assert np.all(gx == pytest.approx(round(5 / LSB_DPS) * LSB_DPS))


def test_reset_mid_run_detected() -> None:
    clock, chip, drv = setup()
    drv.open()
    run(clock, drv, 0.4)
    drv.verify_configuration()
    chip.faults.brownout()
    clock.advance(0.05)
    with pytest.raises(SensorConfigError, match=r"FIFO_CTRL1 reads back 0x00, wrote 0x03"):
        drv.verify_configuration()
    drv.open()
    assert len(run(clock, drv, 0.4)[-1]) > 0


@pytest.mark.parametrize("fs_dps", [125.0, 250.0, 500.0, 1000.0, 2000.0, 4000.0])
def test_every_gyro_full_scale_decodes_the_true_rate(fs_dps: float) -> None:
    # Chip encodes and driver decodes with the nibble/sensitivity of the reference sheet (125 dps is
    # nibble 0x2 at 4.375 mdps/LSB, not FS/32768); a mismatch shows as a rate off by a factor of 2.
    clock, _, drv = setup(gyro_full_scale_dps=fs_dps)
    drv.open()
    g = np.concatenate([b.gyro_dps for b in run(clock, drv, 1.0)])
    lsb = {125.0: 4.375, 250.0: 8.75, 500.0: 17.5, 1000.0: 35.0, 2000.0: 70.0, 4000.0: 140.0}[fs_dps] * 1e-3
    assert np.all(np.abs(g.mean(0) - RATE) < 5 * SIGMA_DPS / math.sqrt(len(g)) + 0.5 * lsb)
