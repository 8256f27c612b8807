"""Register facts pinned LITERALLY from ST's own sources (not from registers.py, not from the emulator).

Each expected value is copied by hand from the named ST file and symbol (docs/sensors.md lists them):
P1 = STMicroelectronics/iis2iclx-pid iis2iclx_reg.h/.c, P2 = STMicroelectronics/ism330dhcx-pid
ism330dhcx_reg.h/.c, I1/I2 = STMicroelectronics/st-mems-android-linux-drivers-iio st_iis2iclx /
st_ism330dhcx, K = torvalds/linux drivers/iio/imu/st_lsm6dsx. A wrong shared table fails here even when
driver and emulator agree with each other.
"""

from __future__ import annotations

import pytest

from gatewayd.sensors import registers as R


def test_addresses_from_the_pid_headers() -> None:
    # P1 / P2 #define IIS2ICLX_* / ISM330DHCX_* register addresses
    both = {"FUNC_CFG_ACCESS": 0x01, "PIN_CTRL": 0x02, "FIFO_CTRL1": 0x07, "FIFO_CTRL2": 0x08,
            "FIFO_CTRL3": 0x09, "FIFO_CTRL4": 0x0A, "COUNTER_BDR_REG1": 0x0B, "COUNTER_BDR_REG2": 0x0C,
            "INT1_CTRL": 0x0D, "INT2_CTRL": 0x0E, "WHO_AM_I": 0x0F, "CTRL1_XL": 0x10, "CTRL3_C": 0x12,
            "CTRL4_C": 0x13, "CTRL5_C": 0x14, "CTRL6_C": 0x15, "CTRL8_XL": 0x17, "CTRL9_XL": 0x18,
            "CTRL10_C": 0x19, "ALL_INT_SRC": 0x1A, "WAKE_UP_SRC": 0x1B, "TAP_SRC": 0x1C, "STATUS_REG": 0x1E,
            "OUT_TEMP_L": 0x20, "OUT_TEMP_H": 0x21, "OUTX_L_A": 0x28, "OUTX_H_A": 0x29, "OUTY_L_A": 0x2A,
            "OUTY_H_A": 0x2B, "FIFO_STATUS1": 0x3A, "FIFO_STATUS2": 0x3B, "TIMESTAMP0": 0x40,
            "TIMESTAMP1": 0x41, "TIMESTAMP2": 0x42, "TIMESTAMP3": 0x43, "TAP_CFG0": 0x56, "TAP_CFG1": 0x57,
            "TAP_CFG2": 0x58, "INTERNAL_FREQ_FINE": 0x63, "X_OFS_USR": 0x73, "Y_OFS_USR": 0x74,
            "FIFO_DATA_OUT_TAG": 0x78, "FIFO_DATA_OUT_X_L": 0x79, "FIFO_DATA_OUT_Z_H": 0x7E}
    dhcx_only = {"CTRL2_G": 0x11, "OUTX_L_G": 0x22, "OUTZ_H_G": 0x27, "OUTZ_L_A": 0x2C, "OUTZ_H_A": 0x2D,
                 "Z_OFS_USR": 0x75}
    for chip, table in ((R.IIS2ICLX, both), (R.ISM330DHCX, {**both, **dhcx_only})):
        got = {r.name: r.address for r in R.registers_of(chip)}
        assert {k: got.get(k) for k in table} == table, chip
    assert not {r.name for r in R.registers_of(R.IIS2ICLX)} & set(dhcx_only)


def test_0x1d_is_den_src_on_iclx_and_d6d_src_on_dhcx() -> None:
    # P1: #define IIS2ICLX_DEN_SRC 0x1DU (den_drdy b7 only); P2: #define ISM330DHCX_D6D_SRC 0x1DU
    assert R.register_at(R.IIS2ICLX, 0x1D).name == "DEN_SRC"
    assert R.register_at(R.ISM330DHCX, 0x1D).name == "D6D_SRC"
    assert R.register_at(R.IIS2ICLX, 0x11) is None  # CTRL2_G: reserved on the IIS2ICLX


def test_bit_fields_from_the_pid_bitfield_structs() -> None:
    # P1 iis2iclx_ctrl3_c_t: sw_reset b0, if_inc b2, bdu b6, boot b7
    assert (R.CTRL3_SW_RESET, R.CTRL3_IF_INC, R.CTRL3_BDU, R.CTRL3_BOOT) == (0x01, 0x04, 0x40, 0x80)
    assert R.CTRL4_DRDY_MASK == 0x08  # iis2iclx_ctrl4_c_t: drdy_mask b3
    assert R.CTRL4_LPF1_SEL_G == 0x02  # ism330dhcx_ctrl4_c_t: lpf1_sel_g b1
    assert R.CTRL9_DEVICE_CONF == 0x02  # iis2iclx_ctrl9_xl_t: device_conf b1 (den_lh b2, den_en b5:3)
    assert R.CTRL10_TIMESTAMP_EN == 0x20  # iis2iclx_ctrl10_c_t: timestamp_en b5
    assert R.CTRL1_LPF2_XL_EN == 0x02 and R.CTRL8_HPCF_SHIFT == 5  # ctrl1_xl lpf2_xl_en b1; hpcf_xl b7:5
    # iis2iclx_fifo_ctrl2_t: wtm b0, odrchg_en b4, stop_on_wtm b7
    assert (R.FIFO_CTRL2_WTM8, R.FIFO_CTRL2_ODRCHG_EN, R.FIFO_CTRL2_STOP_ON_WTM) == (0x01, 0x10, 0x80)
    # iis2iclx_fifo_ctrl4_t: fifo_mode b2:0, odr_t_batch b5:4, odr_ts_batch b7:6
    assert (R.FIFO_CTRL4_T_BATCH_SHIFT, R.FIFO_CTRL4_TS_DEC_SHIFT) == (4, 6)
    # fifo_status2: diff_fifo b1:0, over_run_latched b3, counter_bdr_ia b4, full b5, ovr b6, wtm b7
    assert (R.FIFO_STATUS2_DIFF_HI_MASK, R.FIFO_STATUS2_OVR_LATCHED, R.FIFO_STATUS2_COUNTER_BDR_IA,
            R.FIFO_STATUS2_FULL_IA, R.FIFO_STATUS2_OVR_IA, R.FIFO_STATUS2_WTM_IA) == \
        (0x03, 0x08, 0x10, 0x20, 0x40, 0x80)
    # status_reg: xlda b0, gda b1 (DHCX), tda b2
    assert (R.STATUS_XLDA, R.STATUS_GDA, R.STATUS_TDA) == (0x01, 0x02, 0x04)
    # P2 ism330dhcx_fifo_data_out_tag_t: tag_parity b0, tag_cnt b2:1, tag_sensor b7:3
    assert (R.FIFO_TAG_PARITY, R.FIFO_TAG_CNT_SHIFT, R.FIFO_TAG_CNT_MASK, R.FIFO_TAG_SENSOR_SHIFT) == \
        (0x01, 1, 0x03, 3)
    assert R.TIMESTAMP_RESET_VALUE == 0xAA  # I1 ST_IIS2ICLX_TIMESTAMP_RESET_VALUE, P2 timestamp_rst


def test_ctrl9_reset_bits_are_named_per_chip() -> None:
    # P1 iis2iclx_ctrl9_xl_t: den_x b7, den_y b6, den_en b5:3 -> 0xE0 sets DEN_EN's top bit, no DEN_Z
    reg = next(r for r in R.REGISTERS if r.name == "CTRL9_XL")
    assert reg.reset == 0xE0 and "DEN_Z on DHCX" in reg.source and "DEN_EN" in reg.source


def test_sensitivities_from_the_pid_conversion_functions() -> None:
    # P1 iis2iclx_from_fs500mg/1g/2g/3g_to_mg: 0.015, 0.031, 0.061, 0.122 mg/LSB; enum fs_xl 0=500mg,
    # 1=3g, 2=1g, 3=2g
    assert R.ACCEL_FS[R.IIS2ICLX] == {0: (0.5, 0.015), 1: (3.0, 0.122), 2: (1.0, 0.031), 3: (2.0, 0.061)}
    # P2 ism330dhcx_from_fs2g/4g/8g/16g_to_mg: 0.061, 0.122, 0.244, 0.488; enum 0=2g, 1=16g, 2=4g, 3=8g
    assert R.ACCEL_FS[R.ISM330DHCX] == {0: (2.0, 0.061), 1: (16.0, 0.488), 2: (4.0, 0.122), 3: (8.0, 0.244)}
    # P2 ism330dhcx_from_fs125..4000dps_to_mdps: 4.375, 8.75, 17.50, 35.0, 70.0, 140.0 mdps/LSB
    assert {fs: sens for fs, (_, sens) in R.GYRO_FS.items()} == {
        125.0: 4.375, 250.0: 8.75, 500.0: 17.5, 1000.0: 35.0, 2000.0: 70.0, 4000.0: 140.0}
    # P2 ism330dhcx_fs_g_t: 125dps = 2, 250dps = 0, 500dps = 4, 1000dps = 8, 2000dps = 12, 4000dps = 1
    assert {fs: nib for fs, (nib, _) in R.GYRO_FS.items()} == {
        125.0: 2, 250.0: 0, 500.0: 4, 1000.0: 8, 2000.0: 12, 4000.0: 1}
    # P1 iis2iclx_odr_xl_t 0..7 = off, 12Hz5 ... 833Hz; P2 ism330dhcx_odr_g_t adds 1667/3333/6667 = 8/9/10
    assert [R.odr_code(R.ISM330DHCX, hz) for hz in (12.5, 26, 52, 104, 208, 416, 833, 1666, 3332, 6667)] == \
        list(range(1, 11))
    assert R.ODR_MAX_CODE == {R.IIS2ICLX: 7, R.ISM330DHCX: 10}
    # P1 iis2iclx_from_lsb_to_celsius: lsb / 256 + 25; from_lsb_to_nsec: lsb * 25000
    assert (R.TEMP_LSB_PER_C, R.TEMP_OFFSET_C, R.TIMESTAMP_TICK_S) == (256.0, 25.0, 25e-6)


def test_startup_discard_is_st_iio_base_3_plus_lpf2_settling() -> None:
    # I1 st_iis2iclx_core.c @0dbc5cae: samples_to_discard = {3, 3, 3, 3, 3, 3, 3, 3};
    # settling_samples rows for ODR/2 (LPF2 off), /4, /10, /20, /45, /100, /200, /400, /800:
    # 0, 0, 10, 19, 38, 75, 150, 296, 595; discard = samples_to_discard + settling_samples
    expected = {0: 3, 4: 3, 10: 13, 20: 22, 45: 41, 100: 78, 200: 153, 400: 299, 800: 598}
    assert {div: R.startup_discard_samples(div) for div in expected} == expected


def test_drdy_mask_invalid_threshold() -> None:
    # K st_lsm6dsx_buffer.c: #define ST_LSM6DSX_INVALID_SAMPLE 0x7ffd, tested on the FIRST le16 of the
    # word; I1/I2: #define ST_*_SAMPLE_DISCHARD 0x7ffd
    assert R.DRDY_MASK_INVALID_MIN == 0x7FFD


@pytest.mark.parametrize(("byte", "freq_fine", "tick_us"), [
    # TS_Res = 1 / (40000 + 0.0015 * FREQ_FINE * 40000) s (IIS2ICLX DS13005 TIMESTAMP register note),
    # computed by hand: 25 / 0.808, 25 / 1.1905, 25, 25 / 1.03, 25 / 0.97
    (0x80, -128, 30.940594), (0x7F, 127, 20.999580), (0x00, 0, 25.0), (0x14, 20, 24.271845),
    (0xEC, -20, 25.773196),
])
def test_freq_fine_signed_byte_and_exact_tick(byte: int, freq_fine: int, tick_us: float) -> None:
    assert R.signed8(byte) == freq_fine
    assert R.timestamp_tick_s(freq_fine) * 1e6 == pytest.approx(tick_us, rel=1e-7)
    # the linearised 25000 - 37.5 FF ns (K, I1) is off by 0.09 % at 20 and 3.7 % at -128
    assert abs((25.0 - 0.0375 * freq_fine) / tick_us - 1) == pytest.approx(
        (0.0015 * freq_fine) ** 2, rel=1e-3, abs=1e-9)


def test_freq_fine_outside_a_signed_byte_rejected() -> None:
    with pytest.raises(ValueError, match=r"-128\.\.127"):
        R.timestamp_tick_s(128)
