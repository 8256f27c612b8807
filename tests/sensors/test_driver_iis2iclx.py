"""The real IIS2ICLX driver against the register-level emulator (ManualClock: runs faster than real time)."""

from __future__ import annotations

import errno
import math

import numpy as np
import pytest

from gatewayd.config.schema import SensorSettings
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.bus import EmulatedBus
from gatewayd.emulator.chip import Lsm6dsxChip, PoseSource
from gatewayd.sensors.base import (
    BatchFlag,
    SensorConfigError,
    SensorIdentityError,
    SensorIOError,
    SensorNotFound,
)
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.iis2iclx import Iis2iclxDriver

SIGMA = 1e-4  # g white noise per sample, ~AN5551's 95 ug RMS at ODR 50 Hz
LSB = 0.061e-3  # g at 2 g full scale


def setup(source: PoseSource | None = None, freq_fine: int = 0, **kw):
    settings = SensorSettings(chip="iis2iclx", emulator=_emu(freq_fine), **kw)
    clock = ManualClock()
    src = source or PoseSource.from_angles(10.0, -20.0, accel_noise_g=SIGMA)
    bus = make_emulated_bus(settings, clock, src)
    return clock, bus, bus.chips[0x6A], Iis2iclxDriver(settings, bus, clock, "emulator")


def _emu(freq_fine: int):
    from gatewayd.config.schema import EmulatorSettings

    return EmulatorSettings(freq_fine=freq_fine)


def run(clock: ManualClock, drv: Iis2iclxDriver, seconds: float, step: float = 0.25) -> list:
    out = []
    for _ in range(round(seconds / step)):
        clock.advance(step)
        out.append(drv.read_batch())
    return out


def test_open_writes_the_reference_bytes_and_no_reserved_register() -> None:
    clock, _, chip, drv = setup()
    info = drv.open()
    # hand-computed from sensors.md for 52 Hz, 2 g, LPF2 off, derived watermark 1 sample (2 words),
    # temp 1.6 Hz;
    # SW_RESET (0x05) then BOOT (0x84 = BOOT | IF_INC) as the kernel's st_lsm6dsx_reset_device
    assert chip.writes == [(0x12, 0x05), (0x12, 0x84), (0x18, 0xE2), (0x12, 0x44), (0x13, 0x08), (0x19, 0x20),
                           (0x07, 0x02), (0x08, 0x00), (0x09, 0x03), (0x0A, 0x96), (0x17, 0x00),
                           (0x42, 0xAA), (0x10, 0x3C)]  # timestamp reset while nothing samples yet
    assert info.accel_axes == 2 and not info.has_gyro and info.accel_sensitivity_g_per_lsb == LSB
    run(clock, drv, 1.0)
    drv.verify_configuration()
    drv.close()
    assert chip.reserved_writes == [] and chip.readonly_writes == []
    assert chip.peek(0x10) == 0x00  # power-down


def test_batches_decode_to_the_pose_and_z_is_nan() -> None:
    clock, _, _, drv = setup()
    drv.open()
    batches = run(clock, drv, 4.0)
    a = np.concatenate([b.accel_g for b in batches])
    truth = np.array([np.sin(np.radians(10)), np.sin(np.radians(-20)) * np.cos(np.radians(10))])
    n = a.shape[0]
    assert n == pytest.approx(4.0 * 52 - 3, abs=2)  # all samples but ST's 3 start-up discards
    # mean error: 5 sigma of the mean (noise dithers the quantiser, bias << 0.1 LSB)
    assert np.all(np.abs(a[:, :2].mean(0) - truth) < 5 * SIGMA / np.sqrt(n) + 0.1 * LSB)
    # every sample: 6 sigma of white noise plus one LSB of quantisation
    assert np.all(np.abs(a[:, :2] - truth) < 6 * SIGMA + LSB)
    assert np.all(np.isnan(a[:, 2]))
    assert batches[-1].temperature_c == 25.0
    assert all(b.flags & ~BatchFlag.SETTLING == 0 for b in batches)


def test_settling_samples_dropped_by_count_and_marker() -> None:
    clock, _, chip, drv = setup(PoseSource(accel_g=(0.2, 0.1, 0.97)), lpf2_divisor=20)
    drv.open()
    first = run(clock, drv, 1.0, step=1.0)[0]
    # ST IIO: base 3 + LPF2 ODR/20 table value 19 = 22 discarded, none of them a loss
    assert first.flags & BatchFlag.SETTLING and first.discarded == 22 and first.dropped == 0
    assert np.all(np.abs(first.accel_g[:, 0]) < 0.25)  # no 0x7FFD marker (=2 g) got through
    # the first kept sample is grid sample 22 after the start
    k0 = math.floor((chip.timestamp_reset_at - chip._t0) * chip._xl.f) + 1
    t_true = chip.sample_instant(k0 + 22)  # sample times are on the driver clock (the emulator's time)
    assert first.t[0] == pytest.approx(t_true, abs=2 * 25e-6)  # two timestamp ticks
    # residual of the first-order step from 0 after 23 samples: 0.2 g * exp(-2 pi 23/20) = 0.15 mg
    assert first.accel_g[0, 0] == pytest.approx(0.2, abs=0.2 * np.exp(-2 * np.pi * 23 / 20) + LSB)


def test_overrun_reported_with_dropped_from_the_timestamp_gap() -> None:
    clock, _, chip, drv = setup()
    drv.open()
    got = sum(len(b) + b.dropped + b.discarded for b in run(clock, drv, 1.0))
    clock.advance(15.0)  # 780 samples into a 416-word FIFO
    b = drv.read_batch()
    assert b.flags & BatchFlag.FIFO_OVERRUN and b.flags & BatchFlag.TIMESTAMP_GAP
    total = chip.samples_generated - (math.floor((chip.timestamp_reset_at - chip._t0) * chip._xl.f) + 1)
    assert got + len(b) + b.dropped == total  # every generated sample is read or counted as dropped
    assert b.dropped > 300  # ~780 generated, ~370 fit in 416 words at 1.125 words/sample
    nxt = run(clock, drv, 0.5)[0]
    assert not nxt.flags & BatchFlag.FIFO_OVERRUN and nxt.dropped == 0


def test_timestamps_use_the_freq_fine_trim() -> None:
    clock, _, chip, drv = setup(freq_fine=-20)
    info = drv.open()
    assert info.timestamp_tick_s == pytest.approx(25e-6 / 0.97, rel=1e-12)  # exact: 25.7732 us
    batches = run(clock, drv, 3.0)
    t = np.concatenate([b.t for b in batches])
    # actual ODR 52 * (1 - 0.03) = 50.44 Hz; times within 2 ticks of the chip's own grid
    assert np.allclose(np.diff(t), 1 / 50.44, atol=2 * 25.78e-6)
    k = (t - chip._t0) * chip._xl.f  # t is on the emulator's clock
    assert np.all(np.abs(k - np.rint(k)) * (1 / 50.44) < 2 * 25.78e-6)


def test_timestamps_unwrap_across_the_32_bit_wrap() -> None:
    clock, _, chip, drv = setup()
    drv.open()
    chip.preset_timestamp(2**32 - round(1.0 / 25e-6))  # wraps 1 s from now
    batches = run(clock, drv, 3.0)
    t = np.concatenate([b.t for b in batches])
    assert t[0] > 2**32 * 25e-6 - 1.0 and t[-1] > 2**32 * 25e-6 + 1.5
    assert np.allclose(np.diff(t), 1 / 52, atol=2 * 25e-6)
    assert not any(b.flags & BatchFlag.TIMESTAMP_GAP for b in batches)


def test_saturation_flagged_not_mistaken_for_settling() -> None:
    clock, _, _, drv = setup(PoseSource(accel_g=(0.7, 0.0, 0.7)), accel_full_scale_g=0.5)
    drv.open()
    batches = run(clock, drv, 1.0)
    a = np.concatenate([b.accel_g for b in batches])
    # saturated samples kept, only settling dropped: the +rail (>= 0x7FFD in X) looks like a DRDY_MASK
    # marker, honoured for the marker window (3 + max(3, 3 // 2) = 6 samples), then kept as saturated
    assert a.shape[0] == pytest.approx(52 - 6, abs=2)
    assert np.all(a[:, 0] == pytest.approx(32767 * 0.015e-3))  # +rail at 0.5 g full scale
    assert all(b.flags & BatchFlag.ACCEL_SATURATED for b in batches if len(b))


def test_missing_chip_and_wrong_identity() -> None:
    settings = SensorSettings(chip="iis2iclx", address=0x6B)
    clock = ManualClock()
    bus = EmulatedBus(name="emulator")
    bus.attach(0x6A, Lsm6dsxChip("iis2iclx", PoseSource(), clock))
    with pytest.raises(SensorNotFound, match=r"bus emulator, address 0x6B, register 0x0F"):
        Iis2iclxDriver(settings, bus, clock, "emulator").open()
    bus.chips[0x6A].faults.who_am_i = 0x6C
    with pytest.raises(SensorIdentityError, match=r"0x6C.*address 0x6A, register 0x0F"):
        Iis2iclxDriver(SensorSettings(chip="iis2iclx"), bus, clock, "emulator").open()


class DroppingBus(EmulatedBus):
    """A bus whose writes to one register are lost (e.g. a flaky level shifter): not a chip mock."""

    lost_register = 0x17

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        if register != self.lost_register:
            super().write_byte_data(i2c_addr, register, value)


def test_configuration_not_reading_back_names_the_register() -> None:
    clock = ManualClock()
    bus = DroppingBus(name="emulator")
    bus.attach(0x6A, Lsm6dsxChip("iis2iclx", PoseSource(), clock))
    drv = Iis2iclxDriver(SensorSettings(chip="iis2iclx", lpf2_divisor=10), bus, clock, "emulator")
    with pytest.raises(SensorConfigError, match=r"CTRL8_XL reads back 0x00, wrote 0x20.*register 0x17"):
        drv.open()


def test_reset_mid_run_detected_and_io_faults() -> None:
    clock, _, chip, drv = setup()
    drv.open()
    run(clock, drv, 0.5)
    chip.faults.brownout()
    clock.advance(0.1)
    with pytest.raises(SensorConfigError, match=r"reads back 0x00.*register 0x07"):
        drv.verify_configuration()
    drv.open()  # the daemon reconfigures
    chip.faults.nack(1)
    with pytest.raises(SensorIOError, match="EREMOTEIO") as e:
        drv.read_batch()
    assert isinstance(e.value.__cause__, OSError) and e.value.__cause__.errno == errno.EREMOTEIO
    chip.faults.timeout(1)
    with pytest.raises(SensorIOError, match="ETIMEDOUT"):
        drv.read_batch()
    assert len(run(clock, drv, 0.5)[0]) > 0


def test_stuck_output_flagged() -> None:
    clock, _, chip, drv = setup()
    drv.open()
    assert not any(b.flags & BatchFlag.STUCK for b in run(clock, drv, 1.0))  # noise: never 32 equal words
    chip.faults.stuck = True
    assert run(clock, drv, 1.0)[-1].flags & BatchFlag.STUCK


class BlockOnlyBus:
    """An adapter without I2C_RDWR (only SMBus block transfers), wrapping the emulated one."""

    def __init__(self, inner: EmulatedBus) -> None:
        self.inner = inner
        for m in ("read_byte_data", "write_byte_data", "read_i2c_block_data", "write_i2c_block_data",
                  "close"):
            setattr(self, m, getattr(inner, m))


def test_block_read_fallback_gives_the_same_samples() -> None:
    clock, bus, _, _ = setup(PoseSource(accel_g=(0.1, 0.2, 0.97)))
    drv = Iis2iclxDriver(SensorSettings(chip="iis2iclx"), BlockOnlyBus(bus), clock, "emulator")
    drv.open()
    a = np.concatenate([b.accel_g for b in run(clock, drv, 2.0)])
    assert a.shape[0] == pytest.approx(2 * 52 - 3, abs=2)
    assert np.all(a[:, 0] == round(0.1 / LSB) * LSB) and np.all(a[:, 1] == round(0.2 / LSB) * LSB)
