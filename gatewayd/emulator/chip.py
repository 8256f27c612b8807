"""Register-level model of the IIS2ICLX and ISM330DHCX, faithful enough that the real driver cannot tell.

The model owns the user register bank (reset values, reserved and read-only addresses from
`gatewayd.sensors.registers`), the FUNC_CFG_ACCESS pages, SW_RESET/BOOT, the digital chain
(LPF2, quantisation at the selected full scale, saturation), the OUT registers with BDU, the
timestamp counter and the FIFO. Sampling is driven by a `Clock` and done lazily: on every bus
access every sample due since the last access is generated at the trimmed ODR, vectorised in
chunks, from an `AnalogSource` (the physics). Nothing here knows about the driver.

Modelling choices where the reference is silent (sensors.md "Not confirmed"):

* Sample instants lie on a grid ``t0 + k / ODR_actual`` from power-on, ``ODR_actual = nominal *
  (1 + 0.0015 * FREQ_FINE)``; accelerometer and gyro at the same ODR share their instants.
* LPF2 is a first-order digital low-pass, cut-off ODR/divisor, ``y += a (x - y)`` with
  ``a = 1 - exp(-2 pi fc / ODR)``, started from 0 when the accelerometer powers up. ST's settling
  table (LPF2_SETTLING_SAMPLES) is ~4.7 time constants of exactly this filter (a step settled to 1 %).
  After an ODR/filter change START_DISCARD_SAMPLES + that count samples are settling (ST IIO's
  discard count). With DRDY_MASK=1 they are marked as the kernel detects them (first int16 >= 0x7FFD)
  and do not update OUT: `ChipModes.marker` "x" (default) writes 0x7FFD into X only and leaves Y/Z as
  measured, "all" writes 0x7FFE on every axis. The gyro settles in START_DISCARD_SAMPLES samples.
* FIFO: depth 416 words (ST IIO cap for both parts). A word is popped when its last byte (0x7E) is
  read; reading an empty FIFO returns zeros. Per time slot the order is timestamp, gyro, accel,
  temperature (`ChipModes.word_order` "accel_first": timestamp, accel, gyro); TAG_CNT counts time slots
  mod 4 and all words of a slot share it; TAG_PARITY makes the tag byte's parity even.
  Timestamp words follow the fastest batched sensor: one per DEC_TS_BATCH batch events.
  Modes 0 bypass, 1 FIFO (stops when full), 6 continuous (overwrites oldest); 3 behaves as 6 and
  4/7 as bypass because no trigger events are modelled. FIFO_FULL_IA = level >= depth.
  FIFO_OVR_IA holds from an overwrite until a word is read; FIFO_OVR_LATCHED until FIFO_STATUS2 is read.
* STATUS_REG XLDA/GDA/TDA clear when any byte of that sensor's OUT registers is read. With BDU=1 an
  OUT pair is frozen from the read of its low byte until its high byte is read.
* SW_RESET self-clears 50 us after it is written, BOOT after 10 ms; ODR codes a chip does not have
  power the sensor down. Power-on loads the factory trim. `ChipModes.needs_boot`: SW_RESET loses the
  trim until a BOOT completes (INTERNAL_FREQ_FINE reads 0, the accelerometer gain is off by
  UNTRIMMED_GAIN_ERROR), the behaviour the kernel's "reload trimming parameter" step guards against.
* Timestamp tick: exactly 25 us / (1 + 0.0015 * FREQ_FINE), the oscillator of the ODR trim.
* HP filter paths, sensor hub, compression and interrupts are not modelled.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from gatewayd.emulator.faults import ChipFaults
from gatewayd.emulator.source import AnalogSample, AnalogSource
from gatewayd.sensors import registers as R
from gatewayd.sensors.clock import Clock

SW_RESET_DURATION_S = 50e-6
BOOT_DURATION_S = 0.010
SETTLING_MARKER = 0x7FFE  # >= DRDY_MASK_INVALID_MIN, written on every axis of a settling sample ("all")
SETTLING_MARKER_X = R.DRDY_MASK_INVALID_MIN  # 0x7FFD in X only ("x"): not the int16 rail, ~+2 g at 2 g
UNTRIMMED_GAIN_ERROR = 0.05  # accelerometer gain without its factory trim (needs_boot mode)
CHUNK_SAMPLES = 4096  # samples per stream generated per vectorised step
FIFO_FIFO_MODES = (R.FifoMode.FIFO,)
FIFO_CONTINUOUS_MODES = (R.FifoMode.CONTINUOUS, R.FifoMode.CONTINUOUS_TO_FIFO)

_PRIO_TS, _PRIO_DATA1, _PRIO_DATA2, _PRIO_T, _PRIO_CFG = 0, 1, 2, 3, 4
MARKER_MODES = ("x", "all")
WORD_ORDERS = ("gyro_first", "accel_first")


@dataclass
class ChipModes:
    """Ways a chip may behave where ST's sources do not pin the silicon down; the driver must cope with each.

    Mutable at run time like `ChipFaults`, but these are not faults: each is a plausible real chip.
    """

    marker: str = "x"  # DRDY_MASK settling marker: "x" = 0x7FFD in X only, "all" = 0x7FFE on every axis
    word_order: str = "gyro_first"  # order of a tick's words: "gyro_first" or "accel_first"
    needs_boot: bool = False  # SW_RESET drops the factory trim until BOOT reloads it
    settling_extra: int = 0  # the filters settle (and are marked) this many samples longer than ST's count

    def __post_init__(self) -> None:
        if self.marker not in MARKER_MODES:
            raise ValueError(f"marker {self.marker!r}: expected one of {MARKER_MODES}")
        if self.word_order not in WORD_ORDERS:
            raise ValueError(f"word_order {self.word_order!r}: expected one of {WORD_ORDERS}")
_PARITY = np.array([bin(i).count("1") & 1 for i in range(256)], dtype=np.uint8)
# tag byte by tag and TAG_CNT: TAG_SENSOR << 3 | TAG_CNT << 1 | TAG_PARITY (even parity overall)
_TAG_BYTE = {int(tag): np.array([(tag << 3 | c << 1) | _PARITY[tag << 3 | c << 1] for c in range(4)],
                                dtype=np.uint8) for tag in R.FifoTag}


class PoseSource:
    """A deterministic signal: constant specific force / rate / temperature plus seeded white noise.

    Not a chip mock: the chip model still filters, quantises and batches it. Used as the fallback
    source and by tests until (or besides) the physics model.
    """

    def __init__(self, accel_g: Sequence[float] = (0.0, 0.0, 1.0),
                 gyro_dps: Sequence[float] = (0.0, 0.0, 0.0),
                 temperature_c: float = 25.0, accel_noise_g: float = 0.0, gyro_noise_dps: float = 0.0,
                 seed: int = 1) -> None:
        self.accel_g = np.asarray(accel_g, dtype=float)
        self.gyro_dps = np.asarray(gyro_dps, dtype=float)
        self.temperature_c = float(temperature_c)
        self.accel_noise_g = accel_noise_g
        self.gyro_noise_dps = gyro_noise_dps
        self._rng = np.random.default_rng(seed)
        self.calls = 0

    @classmethod
    def from_angles(cls, pitch_deg: float, roll_deg: float, **kw: float) -> PoseSource:
        """Gravity reaction for a pose (AN5551 convention: ax = -sin(pitch)... as +1 g up at rest)."""
        p, r = math.radians(pitch_deg), math.radians(roll_deg)
        up = (math.sin(p), math.sin(r) * math.cos(p), math.cos(r) * math.cos(p))
        return cls(accel_g=up, **kw)

    def sample(self, t: np.ndarray, odr_hz: float) -> AnalogSample:
        self.calls += 1
        n = t.shape[0]
        accel = np.broadcast_to(self.accel_g, (n, 3)).copy()
        gyro = np.broadcast_to(self.gyro_dps, (n, 3)).copy()
        if self.accel_noise_g:
            accel += self._rng.standard_normal((n, 3)) * self.accel_noise_g
        if self.gyro_noise_dps:
            gyro += self._rng.standard_normal((n, 3)) * self.gyro_noise_dps
        return AnalogSample(accel_g=accel, gyro_dps=gyro, temperature_c=np.full(n, self.temperature_c))


def lowpass1(x: np.ndarray, y_prev: np.ndarray, beta: float) -> np.ndarray:
    """First-order IIR ``y[n] = beta*y[n-1] + (1-beta)*x[n]`` without a per-sample loop.

    Closed form per block: ``y[k] = beta^k (beta*y_prev + a * cumsum(beta^-j x[j]))``, blocks short
    enough that ``beta^-L`` stays below e^10 so the cumulative sum keeps ~1e-12 relative precision.
    """
    n = x.shape[0]
    alpha = 1.0 - beta
    block = max(1, int(10.0 / -math.log(beta))) if beta > 0 else n
    out = np.empty_like(x)
    prev = y_prev
    for s in range(0, n, block):
        blk = x[s:s + block]
        m = blk.shape[0]
        k = np.arange(m, dtype=float)
        inv = beta ** -k if beta > 0 else np.ones(m)
        acc = np.cumsum(alpha * blk * inv[:, None], axis=0) + beta * prev
        y = acc * (beta ** k)[:, None] if beta > 0 else alpha * blk
        out[s:s + m] = y
        prev = y[-1]
    return out


@dataclass
class _Stream:
    """One sampled sensor (accelerometer or gyro) on its ODR grid."""

    code: int = 0
    nominal_hz: float = 0.0
    f: float = 0.0  # trimmed ODR
    k_next: int = 0
    settle_left: int = 0
    lpf: np.ndarray | None = None
    last_raw: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.int16))

    @property
    def active(self) -> bool:
        return self.f > 0


class Lsm6dsxChip:
    """An IIS2ICLX or ISM330DHCX behind its I2C interface: `read`/`write` are register transfers."""

    def __init__(self, chip: str, source: AnalogSource, clock: Clock, *, freq_fine: int = 0,
                 faults: ChipFaults | None = None, modes: ChipModes | None = None) -> None:
        if chip not in R.CHIPS:
            raise ValueError(f"unknown chip {chip!r} (known: {', '.join(R.CHIPS)})")
        if not -128 <= freq_fine <= 127:
            raise ValueError(f"freq_fine {freq_fine} is outside the signed byte range -128..127")
        self.chip = chip
        self.source = source
        self.clock = clock
        self.freq_fine = freq_fine
        self.faults = faults or ChipFaults()
        self.modes = modes or ChipModes()
        self.has_gyro = chip == R.ISM330DHCX
        self.accel_axes = 3 if self.has_gyro else 2
        implemented = R.registers_of(chip)
        self._implemented = frozenset(r.address for r in implemented)
        self._readonly = frozenset(r.address for r in implemented if r.access == "r")
        self._defaults = bytearray(256)
        for r in implemented:
            self._defaults[r.address] = r.reset
        self._defaults[R.REG["INTERNAL_FREQ_FINE"]] = freq_fine & 0xFF
        self._trim = 1.0 + R.ODR_TRIM_PER_LSB * freq_fine
        self.tick_s = R.timestamp_tick_s(freq_fine)
        self._t0 = self._read_now = clock.now()
        # what tests inspect
        self.writes: list[tuple[int, int]] = []  # user-bank writes (address, value), in order
        self.reserved_writes: list[tuple[int, int]] = []
        self.readonly_writes: list[tuple[int, int]] = []
        self.page_writes: list[tuple[int, int, int]] = []  # (page, address, value)
        self.fifo_lost_words = 0
        self.timestamp_reset_at = math.nan  # clock time of the last 0xAA write (tests compare times)
        self._power_on_reset(clock.now())

    # ------------------------------------------------------------------ state
    def _power_on_reset(self, now: float) -> None:
        self._regs = bytearray(self._defaults)
        self._pages = {0x40: bytearray(256), 0x80: bytearray(256)}
        self._xl = _Stream()
        self._g = _Stream()
        self._t_code = 0
        self._t_f = 0.0
        self._t_k = 0
        self._out = np.zeros(7, dtype=np.int16)  # temp, gx, gy, gz, ax, ay, az
        self._latched: dict[int, int] = {}
        self._status = 0
        self._ts_base = 0
        self._ts_base_t = now
        self._ts_running = False
        self._fifo = np.zeros((R.FIFO_DEPTH_WORDS, R.FIFO_WORD_BYTES), dtype=np.uint8)
        self._fifo_head = 0
        self._fifo_count = 0
        self._ovr_ia = False
        self._ovr_latched = False
        self._slot = 0
        self._last_source_t = -math.inf
        self._sw_reset_until: float | None = None
        self._boot_until: float | None = None
        self._trimmed = True  # power-on loads the factory trim
        self._next_due = math.inf

    def preset_timestamp(self, value: int) -> None:
        """Set the timestamp counter (as if the chip had run that long), e.g. just below the 32-bit wrap."""
        now = self.clock.now()
        self._advance(now)
        self._ts_base = value & 0xFFFFFFFF
        self._ts_base_t = now

    def timestamp_now(self) -> int:
        return self._ts_value(self.clock.now())

    def _ts_value(self, t: float) -> int:
        if not self._ts_running:
            return self._ts_base
        return (self._ts_base + math.floor((t - self._ts_base_t) / self.tick_s)) & 0xFFFFFFFF

    def _ts_values(self, t: np.ndarray) -> np.ndarray:
        ticks = np.floor((t - self._ts_base_t) / self.tick_s).astype(np.int64)
        return (self._ts_base + ticks) & 0xFFFFFFFF

    def peek(self, register: int) -> int:
        """The stored user-bank byte, without bus side effects (tests)."""
        return self._regs[register]

    def sample_instant(self, k: int, stream: str = "xl") -> float:
        """Clock time of grid sample ``k`` of a stream (tests: ground truth for the driver's times)."""
        s = self._xl if stream == "xl" else self._g
        return self._t0 + k / s.f

    @property
    def samples_generated(self) -> int:
        """Accelerometer grid index of the next sample (tests: ground truth for lost-sample counts)."""
        self._advance(self.clock.now())
        return self._xl.k_next

    @property
    def fifo_level(self) -> int:
        """Unread FIFO words now (generates what is due, like a bus access)."""
        self._advance(self.clock.now())
        return self._fifo_count

    # ------------------------------------------------------------------ bus side
    def read(self, register: int, length: int) -> bytes:
        """One read transfer: register address then ``length`` bytes (IF_INC auto-increment)."""
        now = self._read_now = self.clock.now()  # one instant per transfer: TIMESTAMP0..3 read together
        self._begin(now)
        if self._regs[0x01] & 0xC0:
            return self._read_page(register, length)
        if_inc = bool(self._regs[R.REG["CTRL3_C"]] & R.CTRL3_IF_INC)
        if register == R.REG["FIFO_DATA_OUT_TAG"] and if_inc and length >= R.FIFO_WORD_BYTES:
            return self._read_fifo_burst(length)
        out = bytearray(length)
        addr = register
        for i in range(length):
            out[i] = self._read_user(addr)
            if if_inc:
                addr = 0x78 if addr == 0x7E else (addr + 1) & 0xFF
        return bytes(out)

    def write(self, register: int, data: Sequence[int] | bytes) -> None:
        """One write transfer: register address then the data bytes (IF_INC auto-increment)."""
        now = self.clock.now()
        self._begin(now)
        addr = register
        for value in data:
            if_inc = bool(self._regs[R.REG["CTRL3_C"]] & R.CTRL3_IF_INC)
            page = self._regs[0x01] & 0xC0
            if page and addr != 0x01:
                self._pages[0x80 if page & 0x80 else 0x40][addr] = value & 0xFF
                self.page_writes.append((page, addr, value & 0xFF))
            else:
                self._write_user(addr, value & 0xFF, now)
            if if_inc:
                addr = (addr + 1) & 0xFF

    def _begin(self, now: float) -> None:
        if self.faults.reset_pending:
            self.faults.reset_pending = False
            self._advance(now)
            self._power_on_reset(now)
        self._advance(now)

    def _read_page(self, register: int, length: int) -> bytes:
        page = self._regs[0x01] & 0xC0
        bank = self._pages[0x80 if page & 0x80 else 0x40]
        if_inc = bool(self._regs[R.REG["CTRL3_C"]] & R.CTRL3_IF_INC)
        out = bytearray(length)
        addr = register
        for i in range(length):
            out[i] = self._regs[0x01] if addr == 0x01 else bank[addr]
            if if_inc:
                addr = (addr + 1) & 0xFF
        return bytes(out)

    def _read_user(self, addr: int) -> int:
        if addr not in self._implemented:
            return 0x00
        if addr == 0x0F:
            who = self.faults.who_am_i
            return R.WHO_AM_I_VALUE if who is None else who & 0xFF
        if addr == 0x1E:
            return self._status
        if 0x20 <= addr <= 0x2D:
            return self._read_out(addr)
        if addr == 0x3A:
            return self._fifo_count & 0xFF
        if addr == 0x3B:
            return self._read_fifo_status2()
        if 0x40 <= addr <= 0x43:
            return (self._ts_value(self._read_now) >> (8 * (addr - 0x40))) & 0xFF
        if 0x78 <= addr <= 0x7E:
            if self._fifo_count == 0:
                return 0x00
            value = int(self._fifo[self._fifo_head, addr - 0x78])
            if addr == 0x7E:
                self._pop(1)
            return value
        return self._regs[addr]

    def _read_out(self, addr: int) -> int:
        base = addr & ~1
        idx = (base - 0x20) // 2
        self._status &= ~(R.STATUS_TDA if idx == 0 else R.STATUS_GDA if idx <= 3 else R.STATUS_XLDA)
        value = int(self._out[idx]) & 0xFFFF
        bdu = self._regs[R.REG["CTRL3_C"]] & R.CTRL3_BDU
        if addr == base:  # low byte
            if bdu:
                self._latched[base] = value
            return value & 0xFF
        value = self._latched.pop(base, value)
        return value >> 8

    def _read_fifo_status2(self) -> int:
        wtm = self._regs[0x07] | ((self._regs[0x08] & R.FIFO_CTRL2_WTM8) << 8)
        v = (self._fifo_count >> 8) & R.FIFO_STATUS2_DIFF_HI_MASK
        if wtm and self._fifo_count >= wtm:
            v |= R.FIFO_STATUS2_WTM_IA
        if self._ovr_ia:
            v |= R.FIFO_STATUS2_OVR_IA
        if self._fifo_count >= R.FIFO_DEPTH_WORDS:
            v |= R.FIFO_STATUS2_FULL_IA
        if self._ovr_latched:
            v |= R.FIFO_STATUS2_OVR_LATCHED
        self._ovr_latched = False
        return v

    def _read_fifo_burst(self, length: int) -> bytes:
        full, rem = divmod(length, R.FIFO_WORD_BYTES)
        k = min(full, self._fifo_count)
        words = self._pop(k)
        out = words.tobytes() + bytes(R.FIFO_WORD_BYTES * (full - k))
        if rem:
            head = self._fifo[self._fifo_head, :rem].tobytes() if self._fifo_count else bytes(rem)
            out += head
        return out

    def _pop(self, k: int) -> np.ndarray:
        if k <= 0:
            return np.zeros((0, R.FIFO_WORD_BYTES), dtype=np.uint8)
        idx = (self._fifo_head + np.arange(k)) % R.FIFO_DEPTH_WORDS
        words = self._fifo[idx]
        self._fifo_head = (self._fifo_head + k) % R.FIFO_DEPTH_WORDS
        self._fifo_count -= k
        self._ovr_ia = False
        return words

    def _write_user(self, addr: int, value: int, now: float) -> None:
        self.writes.append((addr, value))
        if addr not in self._implemented:
            self.reserved_writes.append((addr, value))
            return
        if addr == R.REG["TIMESTAMP2"]:
            if value == R.TIMESTAMP_RESET_VALUE:
                self._ts_base = 0
                self._ts_base_t = self.timestamp_reset_at = now
            return
        if addr in self._readonly:
            self.readonly_writes.append((addr, value))
            return
        if addr == 0x01:
            value &= 0xC0
        old = self._regs[addr]
        self._regs[addr] = value
        if addr == R.REG["CTRL3_C"]:
            if value & R.CTRL3_SW_RESET:
                self._power_on_reset(now)
                self._regs[addr] = self._defaults[addr] | R.CTRL3_SW_RESET
                if self.modes.needs_boot:
                    self._trimmed = False
                    self._regs[R.REG["INTERNAL_FREQ_FINE"]] = 0
                self._sw_reset_until = now + SW_RESET_DURATION_S
                self._update_next_due()
                return
            if value & R.CTRL3_BOOT:
                self._boot_until = now + BOOT_DURATION_S
        elif addr in (0x10, 0x17):
            self._configure_xl(now, old if addr == 0x10 else None, old if addr == 0x17 else None)
        elif addr == 0x11 and self.has_gyro:
            self._configure_g(now)
        elif addr == R.REG["CTRL10_C"]:
            run = bool(value & R.CTRL10_TIMESTAMP_EN)
            if run != self._ts_running:
                self._ts_base = self._ts_value(now)
                self._ts_base_t = now
                self._ts_running = run
        elif addr == R.REG["FIFO_CTRL4"]:
            self._configure_temp(now)
            if self._fifo_mode() == 0:
                self._fifo_head = self._fifo_count = 0
                self._ovr_ia = self._ovr_latched = False
        elif addr == R.REG["FIFO_CTRL3"] and old != value:
            self._config_change_word(now)
        self._update_next_due()

    def _load_trim(self) -> None:
        """BOOT done: the factory trim (INTERNAL_FREQ_FINE, gains) is back."""
        self._trimmed = True
        self._regs[R.REG["INTERNAL_FREQ_FINE"]] = self._defaults[R.REG["INTERNAL_FREQ_FINE"]]

    @property
    def trimmed(self) -> bool:
        """Whether the factory trim is loaded (False after SW_RESET in needs_boot mode, until BOOT)."""
        return self._trimmed

    # ------------------------------------------------------------------ configuration
    def _odr_for(self, code: int) -> float:
        if code == 0 or (code > R.ODR_MAX_CODE[self.chip] and code != 11):
            return 0.0
        if code == 11 and not self.has_gyro:
            return 0.0
        return R.ODR_CODE_HZ[code]

    def _restart(self, s: _Stream, code: int, now: float, settle: int) -> None:
        nominal = self._odr_for(code)
        was_active = s.active
        s.code, s.nominal_hz = code, nominal
        s.f = nominal * self._trim
        if not nominal:
            s.lpf = None
            return
        s.k_next = math.floor((now - self._t0) * s.f) + 1
        s.settle_left = settle
        if not was_active:
            s.lpf = None

    def _xl_settling(self) -> int:
        c1 = self._regs[0x10]
        div = self._lpf2_divisor() if c1 & R.CTRL1_LPF2_XL_EN else 0
        return R.startup_discard_samples(div) + self.modes.settling_extra

    def _lpf2_divisor(self) -> int:
        return R.LPF2_DIVISORS[self._regs[0x17] >> R.CTRL8_HPCF_SHIFT]

    def _configure_xl(self, now: float, old_c1: int | None, old_c8: int | None) -> None:
        c1 = self._regs[0x10]
        code = c1 >> 4
        if code != self._xl.code:
            self._restart(self._xl, code, now, self._xl_settling())
            self._config_change_word(now)
        else:
            lpf_changed = (old_c1 is not None and (old_c1 ^ c1) & R.CTRL1_LPF2_XL_EN) or (
                old_c8 is not None and (old_c8 ^ self._regs[0x17]) >> R.CTRL8_HPCF_SHIFT)
            if lpf_changed and self._xl.active:
                self._xl.settle_left = self._xl_settling()

    def _configure_g(self, now: float) -> None:
        code = self._regs[0x11] >> 4
        if code != self._g.code:
            self._restart(self._g, code, now, R.START_DISCARD_SAMPLES + self.modes.settling_extra)
            self._config_change_word(now)

    def _configure_temp(self, now: float) -> None:
        code = (self._regs[0x0A] >> R.FIFO_CTRL4_T_BATCH_SHIFT) & 0x3
        if code != self._t_code:
            self._t_code = code
            hz = R.TEMP_BATCH_CODE_HZ[code]
            self._t_f = hz * self._trim
            if hz:
                self._t_k = math.floor((now - self._t0) * self._t_f) + 1

    def _fifo_mode(self) -> int:
        mode = self._regs[0x0A] & 0x07
        if mode in FIFO_CONTINUOUS_MODES:
            return R.FifoMode.CONTINUOUS
        if mode in FIFO_FIFO_MODES:
            return R.FifoMode.FIFO
        return 0

    def _config_change_word(self, now: float) -> None:
        if not (self._regs[0x08] & R.FIFO_CTRL2_ODRCHG_EN) or not self._fifo_mode():
            return
        word = np.zeros((1, R.FIFO_WORD_BYTES), dtype=np.uint8)
        word[0, 0] = self._tag_bytes(np.array([R.FifoTag.CONFIG_CHANGE]), np.array([self._slot]))[0]
        self._push(word)

    def _update_next_due(self) -> None:
        due = math.inf
        for s in (self._xl, self._g):
            if s.active:
                due = min(due, self._t0 + s.k_next / s.f)
        for until in (self._sw_reset_until, self._boot_until):
            if until is not None:
                due = min(due, until)
        self._next_due = due

    # ------------------------------------------------------------------ sampling
    def _advance(self, now: float) -> None:
        """Generate every sample due up to ``now`` (the fast path costs one comparison)."""
        if now < self._next_due:
            return
        if self._sw_reset_until is not None and now >= self._sw_reset_until:
            self._regs[0x12] &= ~R.CTRL3_SW_RESET & 0xFF
            self._sw_reset_until = None
        if self._boot_until is not None and now >= self._boot_until:
            self._regs[0x12] &= ~R.CTRL3_BOOT & 0xFF
            self._boot_until = None
            self._load_trim()
        while True:
            spans = []
            t_lim = now
            for s in (self._xl, self._g):
                if s.active:
                    k_last = math.floor((now - self._t0) * s.f)
                    if k_last >= s.k_next:
                        spans.append(s)
                        if k_last - s.k_next + 1 > CHUNK_SAMPLES:
                            t_lim = min(t_lim, self._t0 + (s.k_next + CHUNK_SAMPLES - 1) / s.f)
            if not spans:
                break
            self._generate(spans, t_lim)
        self._update_next_due()

    def _generate(self, spans: list[_Stream], t_lim: float) -> None:
        fifo_on = self._fifo_mode() != 0
        ks: dict[int, np.ndarray] = {}
        times: list[np.ndarray] = []
        for s in spans:
            k_last = max(math.floor((t_lim - self._t0) * s.f), s.k_next)
            k = np.arange(s.k_next, k_last + 1, dtype=np.int64)
            ks[id(s)] = k
            times.append(self._t0 + k / s.f)
            s.k_next = k_last + 1
        kt = np.zeros(0, dtype=np.int64)
        if self._t_f:  # the temperature grid advances even while the FIFO is off
            kt_last = math.floor((t_lim - self._t0) * self._t_f)
            if kt_last >= self._t_k:
                kt = np.arange(self._t_k, kt_last + 1, dtype=np.int64)
                self._t_k = kt_last + 1
        tt = self._t0 + kt / self._t_f if kt.size else np.zeros(0)
        if not fifo_on:
            kt = kt[:0]
        if not kt.size and all(x.shape == times[0].shape and x[0] == times[0][0] for x in times):
            # common case: one stream, or gyro and accel on the same grid; no merge needed
            uniq = times[0]
            inverse = np.tile(np.arange(uniq.shape[0]), len(times))
        else:
            uniq, inverse = np.unique(np.concatenate([*times, tt]), return_inverse=True)
        # Every grid instant lies after the previous access, so the physics only ever moves forward.
        assert uniq[0] > self._last_source_t, "chip model asked the source for the past"
        self._last_source_t = float(uniq[-1])
        noise_odr = (self._xl if self._xl.active else self._g).f
        analog = self.source.sample(uniq, noise_odr)
        if self.faults.analog_active:  # injected shock / temperature: before the digital side, like physics
            accel, temp = self.faults.apply_analog(analog.accel_g, analog.temperature_c)
            analog = dataclasses.replace(analog, accel_g=accel, temperature_c=temp)

        parts: list[tuple[np.ndarray, int, int, np.ndarray]] = []  # times, prio, tag, uint16 data (m, 3)
        pos = 0
        ts_source: tuple[np.ndarray, np.ndarray, int] | None = None
        bdr_reg = self._regs[0x09]
        for s, t in zip(spans, times, strict=True):
            m = t.shape[0]
            idx = inverse[pos:pos + m]
            pos += m
            is_xl = s is self._xl
            raw, _settling = self._digitise(s, analog, idx, is_xl)
            if not fifo_on:
                continue
            bdr_code = (bdr_reg & 0x0F) if is_xl else (bdr_reg >> 4)
            if not bdr_code:
                continue
            bdr_hz = R.GYRO_BDR_11_HZ if (bdr_code == 11 and not is_xl) else R.BDR_CODE_HZ.get(bdr_code, 0.0)
            if not bdr_hz:
                continue
            dec = max(1, round(s.nominal_hz / bdr_hz))
            k = ks[id(s)]
            sel = slice((-int(k[0])) % dec, None, dec)  # k is contiguous: batched ticks are a strided view
            t_sel = t[sel]
            if not t_sel.shape[0]:
                continue
            parts.append((t_sel, self._data_prio(is_xl),
                          R.FifoTag.ACCEL if is_xl else R.FifoTag.GYRO, raw[sel].view(np.uint16)))
            rate = s.nominal_hz / dec
            if ts_source is None or rate > ts_source[2]:
                ts_source = (t_sel, int(k[sel][0]) // dec, rate)
        if kt.size:
            temp_raw = self._temp_raw(analog.temperature_c)
            self._out[0] = temp_raw[-1]
        else:
            self._out[0] = self._temp_raw(analog.temperature_c[-1:])[0]
        self._status |= R.STATUS_TDA
        if not fifo_on:
            return
        dec_ts = R.TS_DECIMATION[self._regs[0x0A] >> R.FIFO_CTRL4_TS_DEC_SHIFT]
        if ts_source is not None and dec_ts and self._ts_running:
            t_b, b0, _ = ts_source
            t_ts = t_b[(-b0) % dec_ts::dec_ts]
            if t_ts.shape[0]:
                tsv = self._ts_values(t_ts)
                data = np.zeros((tsv.shape[0], 3), dtype=np.uint16)
                data[:, 0] = tsv & 0xFFFF
                data[:, 1] = tsv >> 16
                parts.append((t_ts, _PRIO_TS, R.FifoTag.TIMESTAMP, data))
        if not kt.size and parts and self._push_same_grid(parts):
            return
        if kt.size:
            ti = inverse[pos:pos + kt.shape[0]]
            data = np.zeros((kt.shape[0], 3), dtype=np.uint16)
            data[:, 0] = temp_raw[ti].view(np.uint16)
            parts.append((tt, _PRIO_T, R.FifoTag.TEMPERATURE, data))
        if not parts:
            return
        self._push_parts(parts)

    def _digitise(self, s: _Stream, analog: AnalogSample, idx: np.ndarray,
                  is_xl: bool) -> tuple[np.ndarray, np.ndarray]:
        """LPF2 (accel), quantise, saturate, settling markers, stuck fault, OUT registers."""
        m = idx.shape[0]
        if is_xl:
            x = analog.accel_g[idx]
            c1 = self._regs[0x10]
            if c1 & R.CTRL1_LPF2_XL_EN:
                beta = math.exp(-2.0 * math.pi / self._lpf2_divisor())
                prev = s.lpf if s.lpf is not None else np.zeros(3)
                x = lowpass1(x, prev, beta)
            s.lpf = x[-1].copy()
            sens = R.ACCEL_FS[self.chip][(c1 >> 2) & 0x3][1] * 1e-3
            if not self._trimmed:
                sens /= 1.0 + UNTRIMMED_GAIN_ERROR
        else:
            x = analog.gyro_dps[idx]
            sens = self._gyro_sensitivity() * 1e-3
        raw = np.rint(x / sens)
        np.clip(raw, -32768, 32767, out=raw)
        raw = raw.astype(np.int16)
        if is_xl and self.accel_axes == 2:
            raw[:, 2] = 0
        n_settle = min(s.settle_left, m)
        s.settle_left -= n_settle
        settling = np.zeros(m, dtype=bool)
        settling[:n_settle] = True
        masked = bool(self._regs[0x13] & R.CTRL4_DRDY_MASK)
        if self.faults.stuck:
            raw[:] = s.last_raw
        elif masked and n_settle:
            if self.modes.marker == "x":
                raw[:n_settle, 0] = SETTLING_MARKER_X
            else:
                raw[:n_settle] = SETTLING_MARKER
        s.last_raw = raw[-1].copy()
        if not (masked and n_settle == m):
            if is_xl:
                self._out[4:7] = raw[-1]
                self._status |= R.STATUS_XLDA
            else:
                self._out[1:4] = raw[-1]
                self._status |= R.STATUS_GDA
        return raw, settling

    def _data_prio(self, is_xl: bool) -> int:
        """Position of a sensor's word within its time slot (after the timestamp word)."""
        first_is_xl = self.modes.word_order == "accel_first"
        return _PRIO_DATA1 if is_xl == first_is_xl else _PRIO_DATA2

    def _gyro_sensitivity(self) -> float:
        # CTRL2_G[3:0]: b0 FS_4000 and b1 FS_125 override FS_G (b3:2), as on the chip
        nib = self._regs[0x11] & 0x0F
        if nib & 0x1:
            nib = 0x1
        elif nib & 0x2:
            nib = 0x2
        else:
            nib &= 0xC
        return R.GYRO_FS_BY_NIBBLE[nib][1]

    @staticmethod
    def _temp_raw(temp_c: np.ndarray) -> np.ndarray:
        raw = np.rint((temp_c - R.TEMP_OFFSET_C) * R.TEMP_LSB_PER_C)
        return np.clip(raw, -32768, 32767).astype(np.int16)

    def _tag_bytes(self, tags: np.ndarray, slots: np.ndarray) -> np.ndarray:
        b = ((tags.astype(np.uint8) << 3) | ((slots % 4).astype(np.uint8) << 1)).astype(np.uint8)
        return b | _PARITY[b]

    def _push_same_grid(self, parts: list[tuple[np.ndarray, int, int, np.ndarray]]) -> bool:
        """Fast path: gyro/accel words on one time grid, timestamps on a subset; no sort needed."""
        data_parts = {p[1]: p for p in parts if p[1] in (_PRIO_DATA1, _PRIO_DATA2)}
        if not data_parts:
            return False
        t = next(iter(data_parts.values()))[0]
        n = t.shape[0]
        for p in data_parts.values():
            if p[0].shape[0] != n or p[0][0] != t[0] or p[0][-1] != t[-1]:
                return False
        ts_part = next((p for p in parts if p[1] == _PRIO_TS), None)
        ts_mask = np.zeros(n, dtype=bool)
        if ts_part is not None:
            ts_pos = np.searchsorted(t, ts_part[0])
            ts_mask[ts_pos] = True
        w = len(data_parts) + ts_mask.astype(np.int64)
        start = np.cumsum(w) - w
        words = np.empty((int(start[-1] + w[-1]), R.FIFO_WORD_BYTES), dtype=np.uint8)
        cnt = (self._slot + np.arange(n)) & 3
        self._slot += n
        p = start
        if ts_part is not None:
            pos = start[ts_mask]
            words[pos, 0] = _TAG_BYTE[R.FifoTag.TIMESTAMP][cnt[ts_mask]]
            words[pos, 1:] = ts_part[3].astype("<u2").view(np.uint8).reshape(-1, 6)
            p = start + ts_mask
        for prio in sorted(data_parts):
            part = data_parts[prio]
            words[p, 0] = _TAG_BYTE[int(part[2])][cnt]
            words[p, 1:] = part[3].astype("<u2").view(np.uint8).reshape(-1, 6)
            p = p + 1
        self._push(words)
        return True

    def _push_parts(self, parts: list[tuple[np.ndarray, int, int, np.ndarray]]) -> None:
        if len(parts) == 1:
            t, data = parts[0][0], parts[0][3]
            tags = np.full(t.shape[0], parts[0][2], dtype=np.uint8)
        else:
            sizes = [p[0].shape[0] for p in parts]
            t = np.concatenate([p[0] for p in parts])
            prio = np.repeat(np.array([p[1] for p in parts], dtype=np.int8), sizes)
            tags = np.repeat(np.array([p[2] for p in parts], dtype=np.uint8), sizes)
            data = np.concatenate([p[3] for p in parts])
            order = np.lexsort((prio, t))
            t, tags, data = t[order], tags[order], data[order]
        new_slot = np.empty(t.shape[0], dtype=np.int64)
        new_slot[0] = 1
        new_slot[1:] = np.diff(t) != 0
        slots = self._slot + np.cumsum(new_slot) - 1
        self._slot = int(slots[-1]) + 1
        words = np.empty((t.shape[0], R.FIFO_WORD_BYTES), dtype=np.uint8)
        words[:, 0] = self._tag_bytes(tags, slots)
        words[:, 1:] = data.astype("<u2").view(np.uint8).reshape(-1, 6)
        self._push(words)

    def _push(self, words: np.ndarray) -> None:
        depth = R.FIFO_DEPTH_WORDS
        mode = self._fifo_mode()
        if mode == R.FifoMode.FIFO:
            room = depth - self._fifo_count
            words = words[:room]
        m = words.shape[0]
        if m == 0:
            return
        overflow = self._fifo_count + m - depth
        if overflow > 0:
            self.fifo_lost_words += overflow
            self._ovr_ia = self._ovr_latched = True
            if m >= depth:
                words = words[m - depth:]
                m = depth
                self._fifo_head = 0
                self._fifo_count = 0
            else:
                self._fifo_head = (self._fifo_head + overflow) % depth
                self._fifo_count -= overflow
        idx = (self._fifo_head + self._fifo_count + np.arange(m)) % depth
        self._fifo[idx] = words
        self._fifo_count += m
