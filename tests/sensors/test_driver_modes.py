"""The drivers against the emulator's other readings of the silicon (issue 14), each a way ST's own
sources allow a real chip to behave: DRDY_MASK markers in X only, the accel word before the gyro word in
a tick, INTERNAL_FREQ_FINE at the ends of its signed byte, and a chip that needs BOOT after SW_RESET.
Each test fails with the driver behaviour it replaced (named in the test)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.emulator.bus import EmulatedBus
from gatewayd.emulator.chip import ChipModes, Lsm6dsxChip, PoseSource
from gatewayd.emulator.source import AnalogSample
from gatewayd.sensors import registers as R
from gatewayd.sensors.base import BatchFlag
from gatewayd.sensors.clock import ManualClock
from gatewayd.sensors.iis2iclx import Iis2iclxDriver
from gatewayd.sensors.ism330dhcx import Ism330dhcxDriver
from gatewayd.sensors.settings import SensorSettings

RATE = (1.5, -3.0, 20.0)


def setup(chip: str, modes: ChipModes, freq_fine: int = 0, source: PoseSource | None = None, **kw):
    clock = ManualClock()
    src = source or PoseSource(accel_g=(0.2, -0.3, 0.93), gyro_dps=RATE, accel_noise_g=1e-4,
                               gyro_noise_dps=0.05)
    model = Lsm6dsxChip(chip, src, clock, freq_fine=freq_fine, modes=modes)
    bus = EmulatedBus({0x6A: model})
    cls = Ism330dhcxDriver if chip == R.ISM330DHCX else Iis2iclxDriver
    fs = {"accel_full_scale_g": 4.0, "gyro_full_scale_dps": 500.0} if chip == R.ISM330DHCX else {}
    drv = cls(SensorSettings(chip=chip, **{**fs, **kw}), bus, clock, "emulator")
    return clock, model, drv


def run(clock: ManualClock, drv, seconds: float, step: float = 0.1) -> list:
    out = []
    for _ in range(round(seconds / step)):
        clock.advance(step)
        out.append(drv.read_batch())
    return out


@pytest.mark.parametrize("chip", [R.IIS2ICLX, R.ISM330DHCX])
@pytest.mark.parametrize("marker", ["x", "all"])
def test_settling_markers_beyond_st_count_are_dropped(chip: str, marker: str) -> None:
    # The chip settles 5 samples longer than ST's count and marks them. The old rule (a marker only when
    # EVERY axis is >= 0x7FFD) passed X-only markers as data: 0x7FFD * 0.122 mg = +4.0 g in X.
    clock, _model, drv = setup(chip, ChipModes(marker=marker, settling_extra=5), lpf2_divisor=10)
    drv.open()
    batches = run(clock, drv, 1.0)
    a = np.concatenate([b.accel_g for b in batches])
    assert np.all(np.abs(a[:, 0] - 0.2) < 0.01)  # no marker word (>= +2 g) got through as data
    # ST count 3 + 10, plus the 5 marked samples the chip took longer
    assert sum(b.discarded for b in batches) == 13 + 5 and sum(b.dropped for b in batches) == 0
    assert any(b.flags & BatchFlag.SETTLING for b in batches)
    assert not any(b.flags & BatchFlag.ACCEL_SATURATED for b in batches)  # a marker is no saturation


class Ramp:
    """Accel X and gyro X both ramp with time (0.1 g/s, 50 dps/s): a row pairing words of two different
    ticks shows as gyro_x != 500 * accel_x, off by 50 dps / 52 Hz = 0.96 dps per tick of offset."""

    def sample(self, t: np.ndarray, odr_hz: float) -> AnalogSample:
        n = t.shape[0]
        accel = np.zeros((n, 3))
        gyro = np.zeros((n, 3))
        accel[:, 0], accel[:, 2], gyro[:, 0] = 0.1 * t, 0.9, 50.0 * t
        return AnalogSample(accel_g=accel, gyro_dps=gyro, temperature_c=np.full(n, 25.0))


@pytest.mark.parametrize("order", ["gyro_first", "accel_first"])
def test_gyro_accel_paired_by_tag_cnt_in_either_order(order: str) -> None:
    # The old decoder started a tick at every gyro word: with the accel word first it paired each accel
    # with the NEXT tick's gyro (one tick apart: the ramp below shows it).
    clock, _model, drv = setup(R.ISM330DHCX, ChipModes(word_order=order), source=Ramp())
    drv.open()
    batches = run(clock, drv, 15 * 0.137, step=0.137)  # reads that split ticks at arbitrary words
    t = np.concatenate([b.t for b in batches])
    g = np.concatenate([b.gyro_dps for b in batches])
    a = np.concatenate([b.accel_g for b in batches])
    assert sum(b.dropped for b in batches) == 0  # no lone word: every tick complete
    assert len(t) == pytest.approx(15 * 0.137 * 52 - 3, abs=2)
    assert np.allclose(np.diff(t), 1 / 52, atol=2 * 25e-6)  # no tick lost or doubled at a split
    # quantisation: accel 0.122 mg * 500 = 0.061 dps, gyro 17.5 mdps; a one-tick offset is 0.96 dps
    assert np.all(np.abs(g[:, 0] - 500 * a[:, 0]) < 0.061 + 0.0175 + 0.05)


def test_pairing_survives_a_lost_word() -> None:
    # An overrun can cut a tick in half: the lone word is counted as lost, the ticks after pair again.
    clock, _model, drv = setup(R.ISM330DHCX, ChipModes(word_order="accel_first"))
    drv.open()
    run(clock, drv, 0.5)
    clock.advance(5.0)  # 260 ticks * 2 words + timestamps into a 416-word FIFO: overrun
    b = drv.read_batch()
    assert b.flags & BatchFlag.FIFO_OVERRUN and b.dropped > 0
    after = run(clock, drv, 1.0)
    t = np.concatenate([x.t for x in after])
    assert sum(x.dropped for x in after) == 0 and np.allclose(np.diff(t), 1 / 52, atol=2 * 25e-6)


@pytest.mark.parametrize(("byte", "freq_fine"), [(0x80, -128), (0x7F, 127)])
@pytest.mark.parametrize("chip", [R.IIS2ICLX, R.ISM330DHCX])
def test_freq_fine_extremes_time_every_sample_on_the_chip_grid(chip: str, byte: int, freq_fine: int) -> None:
    # -128 / +127 (0x80 / 0x7F): the ODR is 104 * (1 + 0.0015 FF) = 84.03 / 123.81 Hz. The linearised tick
    # (25000 - 37.5 FF ns) is 3.7 % / 2.3 % off there: every sample time after 1 s would be ~30 ms wrong.
    clock, model, drv = setup(chip, ChipModes(), freq_fine=freq_fine, odr_hz=104.0)
    info = drv.open()
    assert model.peek(0x63) == byte and drv.freq_fine == freq_fine
    assert info.timestamp_tick_s == pytest.approx(25e-6 / (1 + 0.0015 * freq_fine), rel=1e-12)
    t = np.concatenate([b.t for b in run(clock, drv, 3.0)])
    odr = 104.0 * (1 + 0.0015 * freq_fine)
    assert np.allclose(np.diff(t), 1 / odr, atol=2 * info.timestamp_tick_s)
    # every time on the chip's own sample grid (truth from the model), within 2 timestamp ticks
    k = (t - model._t0) * model._xl.f  # t is on the emulator's clock
    assert np.all(np.abs(k - np.rint(k)) / model._xl.f < 2 * info.timestamp_tick_s)
    # the span of 3 s of samples in sensor time, against wall time on the chip's grid: 1 tick
    assert (t[-1] - t[0]) == pytest.approx((len(t) - 1) / odr, abs=2 * info.timestamp_tick_s)


class NoBootDriver(Iis2iclxDriver):
    """The driver as it was: SW_RESET only (BOOT defined in registers.py, never written)."""

    def _reset_and_boot(self) -> None:
        ctrl3 = R.REG["CTRL3_C"]
        self._write(ctrl3, R.CTRL3_IF_INC | R.CTRL3_SW_RESET)
        while self._read(ctrl3) & R.CTRL3_SW_RESET:
            self.clock.sleep(0.001)


def test_chip_that_needs_boot_gets_its_trim_back() -> None:
    source = PoseSource(accel_g=(0.0, 0.0, 1.0), accel_noise_g=1e-4)
    clock, model, drv = setup(R.IIS2ICLX, ChipModes(needs_boot=True), freq_fine=40, source=source,
                              accel_full_scale_g=2.0, odr_hz=52.0)
    info = drv.open()
    assert model.trimmed and drv.freq_fine == 40
    assert info.timestamp_tick_s == pytest.approx(25e-6 / 1.06, rel=1e-12)
    t = np.concatenate([b.t for b in run(clock, drv, 2.0)])
    assert np.allclose(np.diff(t), 1 / (52 * 1.06), atol=2 * info.timestamp_tick_s)
    # writes: SW_RESET, then BOOT (0x84), as K st_lsm6dsx_reset_device
    assert model.writes[:2] == [(0x12, 0x05), (0x12, 0x84)]

    # without BOOT the same chip reads FREQ_FINE 0 (6 % tick error) and keeps its untrimmed gain
    clock2, model2, old = setup(R.IIS2ICLX, ChipModes(needs_boot=True), freq_fine=40,
                                source=PoseSource(accel_g=(0.99, 0.0, 0.14), accel_noise_g=1e-4),
                                accel_full_scale_g=2.0, odr_hz=52.0)
    old.__class__ = NoBootDriver
    info2 = old.open()
    assert not model2.trimmed and old.freq_fine == 0
    assert info2.timestamp_tick_s == pytest.approx(25e-6) != pytest.approx(25e-6 / 1.06)
    a = np.concatenate([b.accel_g for b in run(clock2, old, 1.0)])
    assert a[:, 0].mean() == pytest.approx(0.99 * 1.05, abs=2e-3)  # 5 % gain error, not 0.99 g
    # and the fixed driver on that chip: the gain is right again
    fixed = Iis2iclxDriver(old.settings, old.bus, clock2, "emulator")
    fixed.open()
    a = np.concatenate([b.accel_g for b in run(clock2, fixed, 1.0)])
    assert a[:, 0].mean() == pytest.approx(0.99, abs=2e-3) and math.isclose(fixed.freq_fine, 40)


class PreemptedBus:
    """The emulated bus as a loaded host sees it: now and then a transfer starts late (the clock jumps
    0-30 ms first), as when the reader thread is preempted between the register writes of an open."""

    def __init__(self, inner: EmulatedBus, clock: ManualClock, seed: int) -> None:
        self.inner, self.clock = inner, clock
        self._rng = np.random.default_rng(seed)

    def __getattr__(self, name: str):
        call = getattr(self.inner, name)

        def late(*args, **kw):
            if self._rng.random() < 0.3:
                self.clock.advance(float(self._rng.uniform(0.0, 0.03)))
            return call(*args, **kw)
        return late


@pytest.mark.parametrize("chip", [R.IIS2ICLX, R.ISM330DHCX])
def test_open_on_a_preempted_host_loses_nothing(chip: str) -> None:
    # Seen as a sporadic data fault [fifo_overrun] under load: the gyro ran before the timestamp reset,
    # its timestamp words then ran backwards, read as a 32-bit wrap (22 million samples "lost"), and
    # gyro-only ticks used up the marker window so X-only markers passed as saturated data. 40 opens
    # with random 0-30 ms delays between transfers: no loss, no gap, no overrun, no marker as data.
    bad = []
    for seed in range(40):
        clock = ManualClock()
        model = Lsm6dsxChip(chip, PoseSource(accel_g=(0.2, -0.3, 0.93), gyro_dps=RATE, accel_noise_g=1e-4,
                                             gyro_noise_dps=0.05), clock)
        bus = PreemptedBus(EmulatedBus({0x6A: model}), clock, seed)
        cls = Ism330dhcxDriver if chip == R.ISM330DHCX else Iis2iclxDriver
        fs = {"accel_full_scale_g": 4.0} if chip == R.ISM330DHCX else {}
        drv = cls(SensorSettings(chip=chip, odr_hz=208.0, fifo_watermark=16, **fs), bus, clock, "emulator")
        drv.open()
        rng = np.random.default_rng(seed)
        for _ in range(10):
            clock.advance(float(rng.uniform(0.0, 0.15)))
            b = drv.read_batch()
            lost = b.flags & (BatchFlag.FIFO_OVERRUN | BatchFlag.TIMESTAMP_GAP | BatchFlag.ACCEL_SATURATED)
            if b.dropped or lost or (len(b) and np.abs(b.accel_g[:, 0] - 0.2).max() > 0.01):
                bad.append((seed, b.dropped, b.discarded, repr(b.flags)))
                break
    assert bad == []


def test_timestamp_counter_reset_mid_run_is_no_wrap() -> None:
    # TIMESTAMP2 = 0xAA mid-run (another tool on the bus, or a reset of the counter): the counter runs
    # backwards by less than half its range. Not a wrap and no loss: the timeline runs on.
    clock, model, drv = setup(R.IIS2ICLX, ChipModes(), odr_hz=104.0)
    drv.open()
    first = run(clock, drv, 1.0)
    model.write(0x42, [0xAA])
    after = run(clock, drv, 1.0)
    t = np.concatenate([b.t for b in first + after])
    assert sum(b.dropped for b in after) == 0 and not any(b.flags & BatchFlag.TIMESTAMP_GAP for b in after)
    assert np.allclose(np.diff(t), 1 / 104, atol=2 * 25e-6)
