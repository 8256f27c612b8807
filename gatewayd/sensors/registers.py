"""Register maps of the IIS2ICLX and ISM330DHCX: the one table the drivers and the emulators share.

Sources are the keys of ../shared/reference/sensors.md (P1 = iis2iclx-pid, P2 = ism330dhcx-pid,
I1/I2 = ST IIO drivers, K = Linux st_lsm6dsx). Because driver and emulator both read this table, the
tests also pin the byte values from the reference sheet literally (tests/sensors/test_registers.py): a wrong
entry here must not pass by agreeing with itself.

Reset values other than WHO_AM_I are not in the reference (its "Not confirmed" list, item 3); the ones
below are the LSM6DSx-family datasheet values (CTRL3_C = 0x04 with IF_INC set, CTRL9_XL = 0xE0,
PIN_CTRL = 0x3F), marked ``inferred`` in the table. CTRL9_XL 0xE0 sets b7:5: DEN_X, DEN_Y and, on the
ISM330DHCX, DEN_Z; on the IIS2ICLX b5 is the top bit of the 3-bit DEN_EN field (P1 iis2iclx_ctrl9_xl_t:
den_x b7, den_y b6, den_en b5:3), there is no DEN_Z.

docs/sensors.md lists every fact checked against ST's own sources, with the file and symbol.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

# Chip names as used in config (`sensor.chip`).
IIS2ICLX = "iis2iclx"
ISM330DHCX = "ism330dhcx"
CHIPS = (IIS2ICLX, ISM330DHCX)

I2C_ADDRESSES = (0x6A, 0x6B)  # SA0 = 0 / SA0 = 1 (P1, P2)
WHO_AM_I_VALUE = 0x6B  # both chips answer 0x6B (P1, P2): the chip kind comes from config


@dataclass(frozen=True, slots=True)
class Register:
    """One user-bank register: address, reset value, access and which chips implement it."""

    name: str
    address: int
    reset: int = 0x00
    access: str = "rw"  # "r" read-only, "rw" read-write
    chips: tuple[str, ...] = CHIPS
    source: str = "P1, P2"


# User bank (FUNC_CFG_ACCESS = 0). Registers absent from a chip's tuple are reserved on that chip.
REGISTERS: tuple[Register, ...] = (
    Register("FUNC_CFG_ACCESS", 0x01),
    Register("PIN_CTRL", 0x02, reset=0x3F, source="P1, P2; reset inferred"),
    Register("FIFO_CTRL1", 0x07),
    Register("FIFO_CTRL2", 0x08),
    Register("FIFO_CTRL3", 0x09),
    Register("FIFO_CTRL4", 0x0A),
    Register("COUNTER_BDR_REG1", 0x0B),
    Register("COUNTER_BDR_REG2", 0x0C),
    Register("INT1_CTRL", 0x0D),
    Register("INT2_CTRL", 0x0E),
    Register("WHO_AM_I", 0x0F, reset=WHO_AM_I_VALUE, access="r"),
    Register("CTRL1_XL", 0x10),
    Register("CTRL2_G", 0x11, chips=(ISM330DHCX,), source="P2"),
    Register("CTRL3_C", 0x12, reset=0x04, source="P1, P2, K; reset inferred (IF_INC=1)"),
    Register("CTRL4_C", 0x13),
    Register("CTRL5_C", 0x14),
    Register("CTRL6_C", 0x15),
    Register("CTRL7", 0x16),  # CTRL7_XL on IIS2ICLX, CTRL7_G on ISM330DHCX
    Register("CTRL8_XL", 0x17),
    Register("CTRL9_XL", 0x18, reset=0xE0,
             source="P1, P2; reset inferred (b7:5 = DEN_X, DEN_Y, DEN_Z on DHCX / DEN_EN b2 on ICLX)"),
    Register("CTRL10_C", 0x19),
    Register("ALL_INT_SRC", 0x1A, access="r"),
    Register("WAKE_UP_SRC", 0x1B, access="r"),
    Register("TAP_SRC", 0x1C, access="r"),
    # 0x1D: DEN_SRC on the IIS2ICLX (P1 IIS2ICLX_DEN_SRC), D6D_SRC on the ISM330DHCX (P2 ISM330DHCX_D6D_SRC)
    Register("DEN_SRC", 0x1D, access="r", chips=(IIS2ICLX,), source="P1"),
    Register("D6D_SRC", 0x1D, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("STATUS_REG", 0x1E, access="r"),
    Register("OUT_TEMP_L", 0x20, access="r"),
    Register("OUT_TEMP_H", 0x21, access="r"),
    Register("OUTX_L_G", 0x22, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTX_H_G", 0x23, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTY_L_G", 0x24, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTY_H_G", 0x25, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTZ_L_G", 0x26, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTZ_H_G", 0x27, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTX_L_A", 0x28, access="r"),
    Register("OUTX_H_A", 0x29, access="r"),
    Register("OUTY_L_A", 0x2A, access="r"),
    Register("OUTY_H_A", 0x2B, access="r"),
    Register("OUTZ_L_A", 0x2C, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("OUTZ_H_A", 0x2D, access="r", chips=(ISM330DHCX,), source="P2"),
    Register("FIFO_STATUS1", 0x3A, access="r"),
    Register("FIFO_STATUS2", 0x3B, access="r"),
    Register("TIMESTAMP0", 0x40, access="r"),
    Register("TIMESTAMP1", 0x41, access="r"),
    Register("TIMESTAMP2", 0x42, access="rw", source="P2, K, I1: write 0xAA resets the counter"),
    Register("TIMESTAMP3", 0x43, access="r"),
    Register("TAP_CFG0", 0x56),
    Register("TAP_CFG1", 0x57),
    Register("TAP_CFG2", 0x58),
    Register("INTERNAL_FREQ_FINE", 0x63, access="r", source="P1, P2, K: factory trim, signed"),
    Register("X_OFS_USR", 0x73),
    Register("Y_OFS_USR", 0x74),
    Register("Z_OFS_USR", 0x75, chips=(ISM330DHCX,), source="P2"),
    Register("FIFO_DATA_OUT_TAG", 0x78, access="r"),
    Register("FIFO_DATA_OUT_X_L", 0x79, access="r"),
    Register("FIFO_DATA_OUT_X_H", 0x7A, access="r"),
    Register("FIFO_DATA_OUT_Y_L", 0x7B, access="r"),
    Register("FIFO_DATA_OUT_Y_H", 0x7C, access="r"),
    Register("FIFO_DATA_OUT_Z_L", 0x7D, access="r"),
    Register("FIFO_DATA_OUT_Z_H", 0x7E, access="r"),
)

REG: dict[str, int] = {r.name: r.address for r in REGISTERS}
# One entry per address; where the two chips name an address differently (0x1D) the first row wins:
# use `register_at` for the chip's own name.
BY_ADDRESS: dict[int, Register] = {}
for _r in REGISTERS:
    BY_ADDRESS.setdefault(_r.address, _r)


def registers_of(chip: str) -> tuple[Register, ...]:
    """The registers a chip implements; every other user-bank address is reserved on it."""
    return tuple(r for r in REGISTERS if chip in r.chips)


def register_at(chip: str, address: int) -> Register | None:
    """The register ``chip`` has at ``address`` (its own name), None where the address is reserved."""
    return next((r for r in REGISTERS if r.address == address and chip in r.chips), None)


# --- bit fields -------------------------------------------------------------------------------
# CTRL3_C (0x12)
CTRL3_BOOT = 0x80
CTRL3_BDU = 0x40
CTRL3_IF_INC = 0x04
CTRL3_SW_RESET = 0x01
# CTRL4_C (0x13)
CTRL4_DRDY_MASK = 0x08
CTRL4_LPF1_SEL_G = 0x02  # ISM330DHCX only
# CTRL9_XL (0x18)
CTRL9_DEVICE_CONF = 0x02
# CTRL10_C (0x19)
CTRL10_TIMESTAMP_EN = 0x20
# CTRL1_XL (0x10)
CTRL1_LPF2_XL_EN = 0x02
# CTRL8_XL (0x17): HPCF_XL in bits 7:5
CTRL8_HPCF_SHIFT = 5
# STATUS_REG (0x1E)
STATUS_XLDA = 0x01
STATUS_GDA = 0x02
STATUS_TDA = 0x04
# FIFO_CTRL2 (0x08)
FIFO_CTRL2_WTM8 = 0x01
FIFO_CTRL2_ODRCHG_EN = 0x10
FIFO_CTRL2_STOP_ON_WTM = 0x80
# FIFO_CTRL4 (0x0A): FIFO_MODE b2:0, ODR_T_BATCH b5:4, DEC_TS_BATCH b7:6
FIFO_CTRL4_T_BATCH_SHIFT = 4
FIFO_CTRL4_TS_DEC_SHIFT = 6
# FIFO_STATUS2 (0x3B)
FIFO_STATUS2_WTM_IA = 0x80
FIFO_STATUS2_OVR_IA = 0x40
FIFO_STATUS2_FULL_IA = 0x20
FIFO_STATUS2_COUNTER_BDR_IA = 0x10
FIFO_STATUS2_OVR_LATCHED = 0x08
FIFO_STATUS2_DIFF_HI_MASK = 0x03
TIMESTAMP_RESET_VALUE = 0xAA  # written to TIMESTAMP2


class FifoMode(IntEnum):
    """FIFO_CTRL4 b2:0 (P1, P2, K)."""

    BYPASS = 0
    FIFO = 1
    CONTINUOUS_TO_FIFO = 3
    BYPASS_TO_CONTINUOUS = 4
    CONTINUOUS = 6
    BYPASS_TO_FIFO = 7


class FifoTag(IntEnum):
    """TAG_SENSOR = FIFO_DATA_OUT_TAG >> 3 (P1, P2, K, I1, I2)."""

    GYRO = 0x01
    ACCEL = 0x02
    TEMPERATURE = 0x03
    TIMESTAMP = 0x04
    CONFIG_CHANGE = 0x05


# FIFO_DATA_OUT_TAG bits (P2 ism330dhcx_fifo_data_out_tag_t: tag_parity b0, tag_cnt b2:1, tag_sensor
# b7:3): TAG_CNT counts sensor time slots, so the gyro and accel words of one ODR tick share it.
FIFO_TAG_SENSOR_SHIFT = 3
FIFO_TAG_CNT_SHIFT = 1
FIFO_TAG_CNT_MASK = 0x03
FIFO_TAG_PARITY = 0x01
FIFO_WORD_BYTES = 7  # TAG + 6 data bytes; a burst from 0x78 wraps 0x7E -> 0x78
FIFO_DEPTH_WORDS = 416  # ST IIO cap for both parts (I1, I2); K allows 512 for DHCX
FIFO_WATERMARK_MAX = 511  # 9 bits
FIFO_DIFF_BITS = 10

# --- encodings --------------------------------------------------------------------------------
# ODR code (CTRL1_XL[7:4], CTRL2_G[7:4]) -> Hz. Code 11 (1.6 Hz) is XL low-power only on DHCX.
ODR_CODE_HZ: dict[int, float] = {
    0: 0.0, 1: 12.5, 2: 26.0, 3: 52.0, 4: 104.0, 5: 208.0, 6: 416.0, 7: 833.0,
    8: 1666.0, 9: 3332.0, 10: 6667.0, 11: 1.6,
}
ODR_MAX_CODE = {IIS2ICLX: 7, ISM330DHCX: 10}  # IIS2ICLX max 833 Hz (I1 MAX_ODR); DHCX 6667 Hz (P2)
# Batch data rate codes (FIFO_CTRL3): same numbering as the ODR codes (6 is labelled 417 Hz);
# gyro BDR 11 = 6.5 Hz, XL BDR 11 = 1.6 Hz (P1, P2).
BDR_CODE_HZ = ODR_CODE_HZ
GYRO_BDR_11_HZ = 6.5


def odr_code(chip: str, hz: float) -> int:
    """The ODR code for a rate in Hz; raises ValueError for a rate the chip does not have."""
    for code, rate in ODR_CODE_HZ.items():
        if code and code != 11 and abs(rate - hz) < 0.6 and code <= ODR_MAX_CODE[chip]:
            return code
    raise ValueError(f"{chip} has no output data rate {hz} Hz (allowed: {supported_odrs(chip)})")


def supported_odrs(chip: str) -> tuple[float, ...]:
    return tuple(ODR_CODE_HZ[c] for c in range(1, ODR_MAX_CODE[chip] + 1))


# Accelerometer full scale: FS code (CTRL1_XL[3:2]) -> (range g, sensitivity mg/LSB).
# Note the IIS2ICLX order is not monotonic: 0.5 g, 3 g, 1 g, 2 g (P1, I1).
ACCEL_FS: dict[str, dict[int, tuple[float, float]]] = {
    IIS2ICLX: {0b00: (0.5, 0.015), 0b01: (3.0, 0.122), 0b10: (1.0, 0.031), 0b11: (2.0, 0.061)},
    ISM330DHCX: {0b00: (2.0, 0.061), 0b01: (16.0, 0.488), 0b10: (4.0, 0.122), 0b11: (8.0, 0.244)},
}


def accel_fs_code(chip: str, full_scale_g: float) -> int:
    for code, (rng, _) in ACCEL_FS[chip].items():
        if rng == full_scale_g:
            return code
    ranges = sorted(r for r, _ in ACCEL_FS[chip].values())
    raise ValueError(f"{chip} has no accelerometer full scale {full_scale_g} g (allowed: {ranges})")


# Gyro full scale (ISM330DHCX CTRL2_G[3:0] nibble): range dps -> (nibble, sensitivity mdps/LSB).
# Sensitivity is not FS/32768 (C3): 8.75 mdps/LSB at 250 dps.
GYRO_FS: dict[float, tuple[int, float]] = {
    125.0: (0x2, 4.375), 250.0: (0x0, 8.75), 500.0: (0x4, 17.5),
    1000.0: (0x8, 35.0), 2000.0: (0xC, 70.0), 4000.0: (0x1, 140.0),
}
GYRO_FS_BY_NIBBLE: dict[int, tuple[float, float]] = {nib: (rng, s) for rng, (nib, s) in GYRO_FS.items()}

# LPF2 / HPCF_XL (CTRL8_XL[7:5]) with LPF2_XL_EN: cut-off = ODR / divisor, and the number of samples
# to discard after enabling or changing ODR (I1 settling table). With LPF2 off, BW = ODR/2.
LPF2_DIVISORS: tuple[int, ...] = (4, 10, 20, 45, 100, 200, 400, 800)
LPF2_SETTLING_SAMPLES: dict[int, int] = {4: 0, 10: 10, 20: 19, 45: 38, 100: 75, 200: 150, 400: 296, 800: 595}
# I1 st_iis2iclx_core.c (commit 0dbc5cae): st_iis2iclx_lpf_discard_table.samples_to_discard = 3 at
# every ODR, and st_iis2iclx_update_decimator discards samples_to_discard + settling_samples[div][odr]
# after an ODR/filter change (settling_samples row 0 = LPF2 off: 0).
START_DISCARD_SAMPLES = 3
# K st_lsm6dsx_buffer.c ST_LSM6DSX_INVALID_SAMPLE / st_lsm6dsx_push_tagged_data, I1/I2
# ST_*_SAMPLE_DISCHARD: a gyro/accel FIFO word whose FIRST int16 (X) is >= 0x7FFD is invalid
# (DRDY_MASK writes 0x7FFD..0x7FFF while the filters settle); the other axes are not looked at.
DRDY_MASK_INVALID_MIN = 0x7FFD


def startup_discard_samples(lpf2_divisor: int) -> int:
    """Samples to drop after the ODR or filter is set (I1): the base 3 plus LPF2's settling count."""
    return START_DISCARD_SAMPLES + (LPF2_SETTLING_SAMPLES[lpf2_divisor] if lpf2_divisor else 0)

# Temperature (both): T = raw / 256 + 25 (P1, P2, I1, I2, Z1, Z2)
TEMP_LSB_PER_C = 256.0
TEMP_OFFSET_C = 25.0
# FIFO_CTRL4 ODR_T_BATCH code -> Hz
TEMP_BATCH_CODE_HZ: dict[int, float] = {0: 0.0, 1: 1.6, 2: 12.5, 3: 52.0}

# Timestamp: 25 us per LSB nominal (P1/P2 *_from_lsb_to_nsec: lsb * 25000). Trimmed:
# TS_Res = 1 / (40000 + 0.0015 * INTERNAL_FREQ_FINE * 40000) s (IIS2ICLX datasheet DS13005 TIMESTAMP
# register note; ST example asm330lhh_read_fifo_*: same formula), i.e. 25 us / (1 + 0.0015 * FREQ_FINE).
# K and I1/I2 use the linearisation 25000 - 37.5 * FREQ_FINE ns (900 ppm off at FREQ_FINE 20).
TIMESTAMP_TICK_S = 25e-6
ODR_TRIM_PER_LSB = 0.0015  # actual ODR = nominal * (1 + 0.0015 * FREQ_FINE): the same oscillator
# FIFO_CTRL4 b7:6 timestamp decimation: 0 none, 1 every batch, 2 every 8th, 3 every 32nd
TS_DECIMATION: dict[int, int] = {0: 0, 1: 1, 2: 8, 3: 32}

# Self-test limits (I1, I2), |delta| in LSB
SELF_TEST_XL_LSB = (737, 13934)
SELF_TEST_G_LSB = (2142, 10000)

# Boot timing (sensors.md section 5, "safe recipe"; K st_lsm6dsx_reset_device: SW_RESET, msleep(50),
# BOOT "reload trimming parameter", msleep(50))
POWER_UP_WAIT_S = 0.035
SW_RESET_POLL_TIMEOUT_S = 0.050
BOOT_WAIT_S = 0.050
BOOT_POLL_TIMEOUT_S = 0.050  # after BOOT_WAIT_S, how long BOOT may still read 1


def timestamp_tick_s(freq_fine: int) -> float:
    """Seconds per timestamp LSB after the INTERNAL_FREQ_FINE trim (freq_fine is the signed byte).

    Exact, not linearised: the counter runs on the oscillator whose ODR is nominal * (1 + 0.0015 FF).
    """
    if not -128 <= freq_fine <= 127:
        raise ValueError(f"INTERNAL_FREQ_FINE {freq_fine} is outside the signed byte range -128..127")
    return TIMESTAMP_TICK_S / (1.0 + ODR_TRIM_PER_LSB * freq_fine)


def signed8(value: int) -> int:
    return value - 256 if value & 0x80 else value
