"""The register-level chip model and the emulated bus, exercised by raw register transfers."""

from __future__ import annotations

import errno

import numpy as np
import pytest
from smbus2 import i2c_msg

from gatewayd.emulator.bus import EmulatedBus
from gatewayd.emulator.chip import ChipModes, Lsm6dsxChip, PoseSource, lowpass1
from gatewayd.sensors import registers as R
from gatewayd.sensors.clock import ManualClock

A = 0x6A


def make(chip: str = "iis2iclx", source: PoseSource | None = None, freq_fine: int = 0,
         modes: ChipModes | None = None):
    clock = ManualClock()
    model = Lsm6dsxChip(chip, source or PoseSource(), clock, freq_fine=freq_fine, modes=modes)
    return clock, model, EmulatedBus({A: model})


def words(raw: bytes) -> tuple[np.ndarray, np.ndarray]:
    w = np.frombuffer(bytes(raw), dtype=np.uint8).reshape(-1, 7)
    return w[:, 0] >> 3, np.ascontiguousarray(w[:, 1:]).view("<i2")


def start_fifo(bus: EmulatedBus, ctrl1: int = 0x3C, fifo4: int = 0x46, bdr: int = 0x03) -> None:
    """Continuous FIFO, accel batched at ``bdr``, timestamp every batch (DEC_TS=1), then start the ODR."""
    bus.write_byte_data(A, 0x19, 0x20)
    bus.write_byte_data(A, 0x09, bdr)
    bus.write_byte_data(A, 0x0A, fifo4)
    bus.write_byte_data(A, 0x10, ctrl1)


def test_reset_values_reserved_and_read_only() -> None:
    _, chip, bus = make()
    assert bus.read_byte_data(A, 0x0F) == 0x6B
    assert bus.read_byte_data(A, 0x12) == 0x04  # IF_INC set at reset (inferred default)
    assert bus.read_byte_data(A, 0x18) == 0xE0
    bus.write_byte_data(A, 0x11, 0x55)  # CTRL2_G is reserved on the IIS2ICLX
    assert bus.read_byte_data(A, 0x11) == 0x00
    assert chip.reserved_writes == [(0x11, 0x55)]
    bus.write_byte_data(A, 0x0F, 0x00)  # WHO_AM_I is read-only
    assert bus.read_byte_data(A, 0x0F) == 0x6B and chip.readonly_writes == [(0x0F, 0x00)]


def test_func_cfg_access_banks_do_not_touch_user_registers() -> None:
    _, chip, bus = make()
    bus.write_byte_data(A, 0x10, 0x3C)
    bus.write_byte_data(A, 0x01, 0x80)  # embedded-functions page
    bus.write_byte_data(A, 0x10, 0x99)
    assert bus.read_byte_data(A, 0x10) == 0x99
    bus.write_byte_data(A, 0x01, 0x00)
    assert bus.read_byte_data(A, 0x10) == 0x3C
    assert chip.page_writes == [(0x80, 0x10, 0x99)]


def test_if_inc_off_repeats_the_register_and_sw_reset_self_clears() -> None:
    clock, _, bus = make()
    bus.write_i2c_block_data(A, 0x07, [1, 0, 3])  # IF_INC on: FIFO_CTRL1..3
    assert bus.read_i2c_block_data(A, 0x07, 3) == [1, 0, 3]
    bus.write_byte_data(A, 0x12, 0x00)  # IF_INC off
    assert bus.read_i2c_block_data(A, 0x07, 3) == [1, 1, 1]
    bus.write_byte_data(A, 0x12, 0x01)  # SW_RESET
    assert bus.read_byte_data(A, 0x12) & 0x01  # still resetting
    clock.advance(1e-3)
    assert bus.read_byte_data(A, 0x12) == 0x04 and bus.read_byte_data(A, 0x07) == 0


def test_freq_fine_register_trims_odr_and_tick() -> None:
    clock, chip, bus = make(freq_fine=-20)
    assert bus.read_byte_data(A, 0x63) == 0xEC
    start_fifo(bus)
    bus.write_byte_data(A, 0x42, 0xAA)
    clock.advance(2.0)
    # actual ODR = 52 * (1 - 0.0015*20) = 50.44 Hz -> 100 or 101 samples in 2 s; 2 words each
    n = chip.fifo_level // 2
    assert n in (100, 101)
    # timestamp counter after 2 s at 25 us / (1 - 0.03) = 25.773 us/tick (exact, the ODR's oscillator)
    assert abs(chip.timestamp_now() - 2.0 * 0.97 / 25e-6) <= 1


def test_fifo_burst_wraps_and_status_burst() -> None:
    clock, chip, bus = make(source=PoseSource(accel_g=(0.5, -0.25, 0.8)))
    start_fifo(bus)
    clock.advance(0.5)  # 26 samples at 52 Hz -> 52 words (timestamp + accel)
    st = bus.read_i2c_block_data(A, 0x3A, 2)
    level = st[0] | (st[1] & 3) << 8
    assert level == chip.fifo_level == 52
    wr, rd = i2c_msg.write(A, [0x78]), i2c_msg.read(A, 7 * level)
    bus.i2c_rdwr(wr, rd)
    tags, vals = words(bytes(rd))
    assert list(tags[:4]) == [4, 2, 4, 2]
    acc = vals[tags == 2]
    # 0.5 g / 0.061 mg = 8196.7 -> 8197; -0.25 g -> -4098; no noise, LPF2 off
    assert np.all(acc[:, 0] == 8197) and np.all(acc[:, 1] == -4098) and np.all(acc[:, 2] == 0)
    ts = np.ascontiguousarray(np.frombuffer(bytes(rd), np.uint8).reshape(-1, 7)[tags == 4, 1:5]).view("<u4")
    assert np.all(np.diff(ts[:, 0]) == pytest.approx(769.23, abs=1))  # 1/52 s in 25 us ticks
    assert chip.fifo_level == 0
    # 32-byte SMBus limit and a 28-byte block read = 4 words
    with pytest.raises(ValueError):
        bus.read_i2c_block_data(A, 0x78, 33)


def test_continuous_overrun_and_fifo_mode_stop() -> None:
    clock, chip, bus = make()
    start_fifo(bus)
    clock.advance(10.0)  # 520 samples -> 1040 words into 416
    assert chip.fifo_level == R.FIFO_DEPTH_WORDS
    st2 = bus.read_i2c_block_data(A, 0x3A, 2)[1]
    assert st2 & R.FIFO_STATUS2_OVR_IA and st2 & R.FIFO_STATUS2_OVR_LATCHED and st2 & R.FIFO_STATUS2_FULL_IA
    assert bus.read_byte_data(A, 0x3B) & R.FIFO_STATUS2_OVR_LATCHED == 0  # latched flag cleared by the read
    # FIFO mode: stops when full, keeps the oldest
    bus.write_byte_data(A, 0x0A, 0x40)  # bypass clears
    assert chip.fifo_level == 0
    bus.write_byte_data(A, 0x0A, 0x41)
    clock.advance(10.0)
    assert chip.fifo_level == R.FIFO_DEPTH_WORDS
    first = bus.read_i2c_block_data(A, 0x78, 7)
    assert first[0] >> 3 == 4  # oldest word kept: a timestamp word


def test_lpf2_settling_markers_and_step_response() -> None:
    clock, chip, bus = make(source=PoseSource(accel_g=(0.3, 0.0, 1.0)))
    bus.write_byte_data(A, 0x13, 0x08)  # DRDY_MASK
    bus.write_byte_data(A, 0x17, 0x20)  # HPCF 1 -> ODR/10
    start_fifo(bus, ctrl1=0x3E)
    clock.advance(1.0)
    tags, vals = words(_drain(bus, chip))
    acc = vals[tags == 2]
    # ST IIO's count for ODR/10: base 3 + 10 settling samples; the default marker is 0x7FFD in X only
    # (what the kernel looks at), Y keeps its measured value (0 g here)
    assert np.all(acc[:13, 0] == 0x7FFD) and np.all(acc[:13, 1] == 0) and acc[13, 0] < 0x7FFD
    # sample 14 (index 13) of a first-order filter from 0: 0.3 g * (1 - beta^14), beta = exp(-2 pi/10)
    beta = np.exp(-2 * np.pi / 10)
    assert acc[13, 0] == round(0.3 * (1 - beta ** 14) / 0.061e-3)
    x = np.ones((50, 1))
    y = lowpass1(x, np.zeros(1), beta)
    assert np.allclose(y[:, 0], 1 - beta ** np.arange(1, 51), rtol=1e-12)


def test_saturation_rails_and_out_registers_with_bdu() -> None:
    clock, chip, bus = make("ism330dhcx", PoseSource(accel_g=(2.5, -2.5, 1.0), gyro_dps=(10.0, 0, 0)))
    bus.write_byte_data(A, 0x12, 0x44)  # BDU + IF_INC
    bus.write_byte_data(A, 0x11, 0x34)  # gyro 52 Hz 500 dps
    bus.write_byte_data(A, 0x10, 0x30)  # accel 52 Hz 2 g
    clock.advance(0.1)
    assert bus.read_byte_data(A, 0x1E) & 0x03 == 0x03
    out = np.frombuffer(bytes(bus.read_i2c_block_data(A, 0x20, 14)), "<i2")
    assert list(out[4:]) == [32767, -32768, round(1.0 / 0.061e-3)]  # 2.5 g beyond 2 g: int16 rails
    assert out[1] == round(10.0 / 17.5e-3)
    assert bus.read_byte_data(A, 0x1E) & 0x03 == 0  # XLDA/GDA cleared by the read
    # BDU: low byte read latches the pair until the high byte is read
    lo = bus.read_byte_data(A, 0x28)
    chip.source.accel_g = np.array([0.0, 0.0, 1.0])
    clock.advance(0.1)
    hi = bus.read_byte_data(A, 0x29)
    assert (hi << 8 | lo) == 32767


def test_timestamp_reset_and_wrap() -> None:
    clock, chip, bus = make()
    bus.write_byte_data(A, 0x19, 0x20)
    clock.advance(0.01)
    assert bus.read_i2c_block_data(A, 0x40, 4) == list((400).to_bytes(4, "little"))
    chip.preset_timestamp(0xFFFFFFFF - 9)
    clock.advance(20 * 25e-6)
    assert int.from_bytes(bytes(bus.read_i2c_block_data(A, 0x40, 4)), "little") == 10
    bus.write_byte_data(A, 0x42, 0xAA)
    assert bus.read_i2c_block_data(A, 0x40, 4) == [0, 0, 0, 0]


def test_bus_faults_and_missing_address() -> None:
    _, chip, bus = make()
    with pytest.raises(OSError) as e:
        bus.read_byte_data(0x6B, 0x0F)
    assert e.value.errno == errno.EREMOTEIO
    chip.faults.nack(1)
    with pytest.raises(OSError) as e:
        bus.read_byte_data(A, 0x0F)
    assert e.value.errno == errno.EREMOTEIO
    assert bus.read_byte_data(A, 0x0F) == 0x6B
    chip.faults.timeout(1)
    with pytest.raises(OSError) as e:
        bus.write_byte_data(A, 0x10, 0)
    assert e.value.errno == errno.ETIMEDOUT
    chip.faults.disconnect()
    for _ in range(3):
        with pytest.raises(OSError):
            bus.read_byte_data(A, 0x0F)
    chip.faults.reconnect()
    chip.faults.who_am_i = 0x6C
    assert bus.read_byte_data(A, 0x0F) == 0x6C
    assert bus.busy_s > 0


def test_brownout_and_stuck_output() -> None:
    clock, chip, bus = make(source=PoseSource(accel_noise_g=1e-3))
    start_fifo(bus)
    clock.advance(0.2)
    chip.faults.stuck = True
    bus.read_byte_data(A, 0x3A)
    level_before = chip.fifo_level
    clock.advance(0.5)
    tags, vals = words(_drain(bus, chip))
    acc = vals[tags == 2][level_before // 2:]
    assert acc.shape[0] >= 20 and np.all(acc == acc[0])  # stuck: the last word repeats
    chip.faults.brownout()
    assert bus.read_byte_data(A, 0x10) == 0x00 and chip.fifo_level == 0


def _drain(bus: EmulatedBus, chip: Lsm6dsxChip) -> bytes:
    wr, rd = i2c_msg.write(A, [0x78]), i2c_msg.read(A, 7 * chip.fifo_level)
    bus.i2c_rdwr(wr, rd)
    return bytes(rd)


def test_marker_mode_all_marks_every_axis() -> None:
    clock, chip, bus = make(source=PoseSource(accel_g=(0.3, 0.1, 1.0)), modes=ChipModes(marker="all"))
    bus.write_byte_data(A, 0x13, 0x08)  # DRDY_MASK
    start_fifo(bus)  # LPF2 off: base 3 samples
    clock.advance(0.5)
    tags, vals = words(_drain(bus, chip))
    acc = vals[tags == 2]
    assert np.all(acc[:3, :2] == 0x7FFE) and np.all(acc[3:, 0] < 0x7FFD)


@pytest.mark.parametrize(("order", "first_tag"), [("gyro_first", 1), ("accel_first", 2)])
def test_word_order_modes_share_tag_cnt_per_tick(order: str, first_tag: int) -> None:
    clock, chip, bus = make("ism330dhcx", PoseSource(gyro_dps=(1.0, 0, 0)), modes=ChipModes(word_order=order))
    bus.write_byte_data(A, 0x19, 0x20)
    bus.write_byte_data(A, 0x09, 0x33)  # BDR 52 Hz gyro and accel
    bus.write_byte_data(A, 0x0A, 0x46)  # continuous, timestamp every batch
    bus.write_byte_data(A, 0x11, 0x30)
    bus.write_byte_data(A, 0x10, 0x30)
    clock.advance(0.5)
    raw = np.frombuffer(bytes(_drain(bus, chip)), dtype=np.uint8).reshape(-1, 7)
    tag, cnt = raw[:, 0] >> 3, (raw[:, 0] >> 1) & 3
    data = np.flatnonzero((tag == 1) | (tag == 2))
    assert tag[data[0]] == first_tag and tag[data[1]] == 3 - first_tag
    pairs = data.reshape(-1, 2)  # every tick: two words with one TAG_CNT, the next tick's count + 1
    assert np.all(cnt[pairs[:, 0]] == cnt[pairs[:, 1]])
    assert np.all(np.diff(cnt[pairs[:, 0]].astype(int)) % 4 == 1)
    ts = np.flatnonzero(tag == 4)  # a timestamp word is in the slot of the tick after it
    assert np.all(cnt[ts] == cnt[ts + 1])


def test_needs_boot_mode_loses_the_trim_until_boot() -> None:
    clock, chip, bus = make(freq_fine=40, modes=ChipModes(needs_boot=True))
    assert bus.read_byte_data(A, 0x63) == 40 and chip.trimmed  # power-on loads the trim
    bus.write_byte_data(A, 0x12, 0x05)  # SW_RESET
    clock.advance(0.001)
    assert bus.read_byte_data(A, 0x63) == 0 and not chip.trimmed
    bus.write_byte_data(A, 0x12, 0x84)  # BOOT: back 10 ms later
    clock.advance(0.005)
    assert bus.read_byte_data(A, 0x12) & 0x80 and bus.read_byte_data(A, 0x63) == 0
    clock.advance(0.006)
    assert bus.read_byte_data(A, 0x12) & 0x80 == 0 and bus.read_byte_data(A, 0x63) == 40 and chip.trimmed


def test_chip_modes_validated() -> None:
    with pytest.raises(ValueError, match="marker 'y'"):
        ChipModes(marker="y")
    with pytest.raises(ValueError, match="word_order"):
        ChipModes(word_order="random")
