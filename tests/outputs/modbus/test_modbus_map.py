"""The Modbus register map: fixed core addresses, encodings (scaling, sentinels, word order), write
decoding, status bits, the generated doc and `gatewayd modbus-map` (no network)."""

from __future__ import annotations

import csv
import io
import json
import math
import struct
from pathlib import Path

import pytest

from gatewayd.cli import main as cli_main
from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs.modbus import docs
from gatewayd.outputs.modbus import map as M
from gatewayd.outputs.snapshot import GatewayStatus
from tests.helpers import REPO_ROOT

ROOT = REPO_ROOT


def result(**kw: object) -> TiltResult:
    base: dict[str, object] = dict(
        t=12.3456, pitch_deg=10.0, roll_deg=-20.0, inclination_deg=22.0, theta_deg=10.0, psi_deg=-19.0,
        phi_deg=21.0, tilt_asin_deg=10.0, tilt_acos_deg=80.0, tilt_atan_deg=170.0, up=(0.17, -0.32, 0.93),
        temperature_c=25.5, error_deg=0.012, valid=True, flags=ResultFlag.NONE, sample_count=70000,
        slope_long_deg=12.345, slope_lat_deg=-0.015)
    base.update(kw)
    return TiltResult(**base)  # type: ignore[arg-type]


def status(**kw: object) -> GatewayStatus:
    base: dict[str, object] = dict(gateway_id="gw", sensor_id="s", chip="iis2iclx", firmware_version="1.2.3",
                                   uptime_s=3600.4, samples=5, faults=2, fault=None, ready=True,
                                   last_result=None)
    base.update(kw)
    return GatewayStatus(**base)  # type: ignore[arg-type]


def test_the_fixed_core_never_moves() -> None:
    # PLC code hard-codes these: a change here breaks installed machines, so they are pinned literally.
    core = {(r.address, r.name, r.type) for r in M.INPUT_REGISTERS if r.core}
    assert core == {(0, "status", "bits"), (1, "pitch", "int16"), (2, "roll", "int16"),
                    (3, "sample_counter", "uint32"), (100, "pitch_f32", "float32"),
                    (102, "roll_f32", "float32")}
    assert [(b, n) for b, n, _ in M.STATUS_BITS[:7]] == [
        (0, "valid"), (1, "sensor_fault"), (2, "calibration_in_progress"), (3, "calibration_invalid"),
        (4, "dynamic_mode"), (5, "alarm_active"), (6, "stale")]
    assert M.BY_NAME[(M.INPUT, "pitch")].resolution == 0.01
    # additive: input 148-282 the profiles block, holding 56-39999 reserved, 40000-40121 SunSpec 1 + 601
    assert M.INPUT_SIZE == 283 and M.HOLDING_SIZE == 40122
    assert M.BY_NAME[(M.INPUT, "pitch")].plc == 30002 and M.BY_NAME[(M.HOLDING, "unlock")].plc == 40001


def test_core_encoding_from_one_result() -> None:
    f = M.Frame(result(), status(), None)
    regs = M.encode_inputs(f)
    assert regs[0] == 0b1  # valid only
    assert regs[1] == 1234  # 12.345 / 0.01 is 1234.4999... in binary floating point -> 1234
    assert regs[2] == (-2) & 0xFFFF  # -0.015 / 0.01 = -1.5 -> -2 (round half to even)
    assert (regs[3] << 16 | regs[4]) == 70000
    assert struct.pack(">HH", *regs[100:102]) == struct.pack(">f", 12.345)  # high word first
    assert struct.pack(">HH", *regs[102:104]) == struct.pack(">f", -0.015)
    assert regs[6] == 2550 and regs[7] == 12  # 25.5 degC at 0.01; 0.012 deg at 0.001
    assert regs[11] == 2 and (regs[13], regs[14], regs[15]) == (1, 2, 3)
    assert (regs[16] << 16 | regs[17]) == 3600
    assert (regs[30], regs[31]) == (0x0102, 0x0304)
    assert regs[26] == 17000  # tilt_atan 170 deg fits int16 at 0.01
    i32 = regs[40] << 16 | regs[41]
    assert i32 == 12345  # 0.001 deg
    assert (regs[146] << 16 | regs[147]) == 12345  # 12.3456 s -> ms, truncated


def test_word_order_little_swaps_every_32_bit_value_and_nothing_else() -> None:
    f = M.Frame(result(), status(), None)
    big, little = M.encode_inputs(f, "big"), M.encode_inputs(f, "little")
    for reg in M.INPUT_REGISTERS:
        a = reg.address
        if reg.width == 2:
            assert little[a:a + 2] == big[a:a + 2][::-1], reg.name
        else:
            assert little[a] == big[a], reg.name
    assert (little[30], little[31]) == (0x0304, 0x0102)


def test_missing_values_read_as_sentinels_and_out_of_range_saturates() -> None:
    nan = math.nan
    f = M.Frame(result(slope_long_deg=nan, slope_lat_deg=400.0, temperature_c=nan, error_deg=nan,
                       valid=False, flags=ResultFlag.SENSOR_FAULT), status(), None)
    regs = M.encode_inputs(f)
    # an invalid result: every angle is the sentinel (issue 16 item 7), whatever its value
    assert regs[1] == 0x8000 and regs[2] == 0x8000
    valid = M.encode_inputs(M.Frame(result(slope_long_deg=nan, slope_lat_deg=400.0), status(), None))
    assert valid[1] == 0x8000 and valid[2] == 32767  # NaN sentinel; 400 deg saturates short of it
    assert regs[6] == 0x8000 and regs[7] == 0xFFFF
    assert (regs[40], regs[41]) == (0x8000, 0)
    assert math.isnan(struct.unpack(">f", struct.pack(">HH", *regs[100:102]))[0])
    assert regs[0] & 0b11 == 0b10  # not valid, sensor fault
    nothing = M.encode_inputs(M.Frame(None, None, None))
    assert nothing[0] == 0 and nothing[1] == 0x8000 and nothing[3:5] == [0xFFFF, 0xFFFF]


def test_sample_counter_wraps_at_2_32() -> None:
    regs = M.encode_inputs(M.Frame(result(sample_count=2**32 + 5), None, None))
    assert regs[3:5] == [0, 5]


@pytest.mark.parametrize(("flags", "cal", "stale", "bits"), [
    (ResultFlag.CALIBRATING, {}, False, {0, 2}),
    (ResultFlag.NONE, {"state": "collecting"}, False, {0, 2}),
    (ResultFlag.CALIBRATION_INVALID, {"state": "invalid"}, False, {3}),
    (ResultFlag.STALE | ResultFlag.SENSOR_FAULT, {}, False, {1, 6}),
    (ResultFlag.NONE, {}, True, {6}),  # stale by age: valid drops too
    (ResultFlag.SETTLING | ResultFlag.SATURATED, {}, False, {7, 8}),
    (ResultFlag.DYNAMIC | ResultFlag.EXTERNAL_ACCEL, {}, False, {0, 4, 9}),
])
def test_status_bits(flags: ResultFlag, cal: dict[str, str], stale: bool, bits: set[int]) -> None:
    from gatewayd.estimators.result import INVALIDATING

    r = result(flags=flags, valid=not (flags & INVALIDATING),
               mode="dynamic" if flags & ResultFlag.DYNAMIC else "static")
    word = M.status_word(M.Frame(r, status(calibration=cal), None, stale=stale))
    assert {b for b in range(16) if word >> b & 1} == bits


def test_storage_fault_bit_from_the_pushed_status() -> None:
    """Issue 21: a failed save is its own status bit (11); the angles stay valid (bit 0)."""
    word = M.status_word(M.Frame(result(), status(counters={"storage_fault": "[Errno 28] No space"}), None))
    assert {b for b in range(16) if word >> b & 1} == {0, 11}
    assert M.status_word(M.Frame(result(), status(counters={"storage_fault": None}), None)) == 1


def test_calibration_codes() -> None:
    regs = M.encode_inputs(M.Frame(result(), status(calibration={"state": "calibrated", "quality": "GOOD"}),
                                   None))
    assert (regs[8], regs[9]) == (1, 3)
    regs = M.encode_inputs(M.Frame(result(), status(calibration={"state": "something new"}), None))
    assert (regs[8], regs[9]) == (15, 0)


def test_write_decoding() -> None:
    hr = {r.name: r for r in M.HOLDING_REGISTERS}
    assert M.decode_write(hr["long_offset"], [(-1250) & 0xFFFF]) == -12.5
    assert M.decode_write(hr["lowpass"], [250]) == 2.5
    assert M.decode_write(hr["rtu_baud"], [96]) == 9600
    assert M.decode_write(hr["mode"], [1]) == "dynamic"
    assert M.decode_write(hr["word_order"], [0]) == "big"
    assert M.decode_write(hr["long_invert"], [1]) is True
    for name, word in (("mode", 2), ("long_invert", 2), ("long_offset", 0x8000), ("rtu_parity", 3)):
        with pytest.raises(M.DecodeError, match=f"holding register {hr[name].address}"):
            M.decode_write(hr[name], [word])
    # 40-49: alarm limits and profile inputs (gatewayd/outputs/modbus/profile_block.py), all writable
    assert all(M.HOLDING_AT[a].writable for a in range(40, 50))


def test_holding_reads_show_the_config() -> None:
    from gatewayd.config.load import apply_overrides
    from gatewayd.config.schema import Config

    cfg = apply_overrides(Config(), {"estimator.average_samples": 26, "slope.lateral.offset_deg": -1.5,
                                     "outputs.modbus.rtu.baudrate": 115200}, "<test>")
    regs = M.encode_holdings(M.Frame(None, None, cfg))
    assert regs[11] == 26 and regs[31] == (-150) & 0xFFFF and regs[52] == 1152 and regs[55] == 0
    # alarm limits at their defaults (warn 5 deg, trip 10 deg; rollover margin 40 % / 20 %), deployed, no stow
    assert regs[40:50] == [500, 1000, 500, 1000, 400, 200, 0, 0, 500, 1000]


def test_generated_doc_is_current() -> None:
    current = (ROOT / "docs" / "modbus.md").read_text(encoding="utf-8")
    assert current == docs.render_markdown(), f"docs/modbus.md is stale: run `{docs.MARKDOWN_COMMAND}`"


def test_cli_formats(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli_main(["modbus-map", "--format", "json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["unlock_key"] == M.UNLOCK_KEY and len(doc["registers"]) == len(docs.rows())
    assert cli_main(["modbus-map", "--format", "csv"]) == 0
    table = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    first = table[0]
    assert (first["table"], first["address"], first["plc"], first["name"]) == \
        ("input", "0", "30001", "status")
    assert {r["config_key"] for r in table if r["name"] == "average_samples"} == {"estimator.average_samples"}
    out = tmp_path / "m.md"
    assert cli_main(["modbus-map", "--output", str(out)]) == 0
    assert cli_main(["modbus-map", "--output", str(out), "--check"]) == 0
    out.write_text("old", encoding="utf-8")
    assert cli_main(["modbus-map", "--output", str(out), "--check"]) == 1
    assert "is not current" in capsys.readouterr().err


def test_shared_tables_are_the_ones_the_map_shows() -> None:
    """Flags, quality, enum and command codes come from their one table (nothing typed twice)."""
    from gatewayd.calibration.quality import CalibrationQuality
    from gatewayd.codes import ENUM_CODES, MODBUS_COMMANDS

    flags = M.BY_NAME[(M.INPUT, "result_flags")].doc
    for f in ResultFlag:
        if f:
            assert f"{f.name} 0x{int(f):X}" in flags  # every flag, with its mask
    assert M.BY_NAME[(M.INPUT, "calibration_quality")].codes == tuple(q.name for q in CalibrationQuality)
    for name, key in (("mode", "estimator.mode"), ("slope_source", "slope.source"),
                      ("leveling_state", "profiles.leveling.state")):
        assert M.BY_NAME[(M.HOLDING, name)].codes == ENUM_CODES[key], name
    assert M.COMMANDS is MODBUS_COMMANDS and sorted(M.COMMANDS) == list(range(1, 11))
    quality = M.BY_NAME[(M.INPUT, "calibration_quality")]
    for q in CalibrationQuality:
        frame = M.Frame(None, GatewayStatus("g", "s", "iis2iclx", "0", 0.0, 0, 0, None, True, None,
                                            calibration={"quality": q.name.lower()}), None)
        assert M.encode_value(quality, quality.get(frame)) == [int(q)]  # case-insensitive name -> code
