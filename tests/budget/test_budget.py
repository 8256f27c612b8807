"""`gatewayd budget` (AN5551 sections 4 and 6 as a tool): rows against the note's Tables 1 and 2, the
Monte Carlo against the analytic column, calibration, sensor files and bad input."""

from __future__ import annotations

import json
import math

import pytest

from gatewayd.budget import BudgetSettings, compute_budget
from gatewayd.cli import main as cli_main
from gatewayd.emulator.errors import load_sensor_file

SMALL = 200  # Monte Carlo devices: stratified draws make a linear row's RMS exact to ~1 % already


@pytest.fixture(scope="module")
def iis2iclx_json() -> dict:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli_main(["budget", "--sensor", "iis2iclx", "--json", "--samples", str(SMALL)]) == 0
    return json.loads(out.getvalue())


def _rows(d: dict) -> dict[str, dict]:
    return {r["key"]: r for r in d["rows"]}


def test_json_parses_with_one_entry_per_source(iis2iclx_json: dict) -> None:
    rows = _rows(iis2iclx_json)
    assert list(rows) == ["sensitivity", "sensitivity_life", "sensitivity_temperature", "offset",
                          "offset_life", "offset_temperature", "noise", "nonlinearity", "cross_axis", "vre"]
    for r in rows.values():
        assert {"key", "figure", "unit", "tilt_deg", "mc_tilt_deg", "method"} <= set(r)
        assert r["method"] and r["tilt_deg"] > 0
    assert set(iis2iclx_json["combined"]) == {"none", "tumble", "runtime"}


def test_table2_rows_where_the_note_is_self_consistent(iis2iclx_json: dict) -> None:
    rows = _rows(iis2iclx_json)
    # The note rounds these to one decimal: +-0.05 deg. 2 % on one axis (Fig. 14): asin(s/(2-s)) = 0.579
    # for -2 %, asin(s/(2+s)) = 0.567 for +2 %; the budget takes the worse sign.
    assert rows["sensitivity"]["figure"] == pytest.approx(2.0)
    assert abs(rows["sensitivity"]["tilt_deg"] - 0.6) <= 0.05
    # 0.01 %/°C over 80 °C (25 -> 105 °C): 0.8 % on one axis -> 0.23 deg; Table 2 "0.2 deg" (one decimal).
    assert abs(rows["sensitivity_temperature"]["tilt_deg"] - 0.2) <= 0.05
    # Table 2: 0.005 deg at 95 µg RMS (one significant digit). At the default 52 Hz with the 2 g LSB the
    # noise is 98.3 µg (eq. 13 + LSB/sqrt(12)) -> 0.00563 deg: the 3.5 % more noise widens the band to 0.0058.
    assert rows["noise"]["reading_error_mg"] == pytest.approx(0.0983, rel=0.01)
    assert 0.0045 <= rows["noise"]["tilt_deg"] <= 0.0058
    # Offset rows follow the note's own Fig. 9/10 and §6 slope, atan(b) ≈ 0.0573 deg/mg (§6: 1.6 mg ->
    # 0.092 deg), not Table 2's ~0.1 deg/mg (the note contradicts itself; docs/an5551.md).
    assert rows["offset_temperature"]["tilt_deg"] == pytest.approx(0.092, abs=0.0005)
    assert rows["offset"]["tilt_deg"] == pytest.approx(math.degrees(math.atan(8e-3)),
                                                    rel=1e-5)  # JSON: 6 digits
    assert rows["vre"]["reading_error_mg"] == pytest.approx(1.0, rel=1e-5)  # 0.16 mg/g² x (2.5 g)²


def test_table2_life_row_is_single_axis_at_30_degrees() -> None:
    # Table 2's 0.023 deg for 0.07 % is asin at 30 deg (0.0007 tan 30° = 0.0232 deg), unlike the 2-axis
    # rows around it; quoted to 2 significant digits: +-0.0005.
    b = compute_budget("iis2iclx", BudgetSettings(formula="asin", angle_deg=30.0, samples=SMALL))
    assert b.row("sensitivity_life").tilt_deg == pytest.approx(0.023, abs=0.0005)


def test_table1_iis3dhhc_rows() -> None:
    # The note's Table 1 conditions: 50 Hz, hottest 85 °C.
    b = compute_budget("iis3dhhc", BudgetSettings(odr_hz=50.0, temperature_range_c=(25.0, 85.0),
                                                   samples=SMALL))
    # 0.01 %/°C x 60 °C on one axis: +0.6 % gives asin(0.006 / 2.006) = 0.17138 deg, the note's 0.1714 to
    # its 4 digits; the budget takes the worse sign, -0.6 %: asin(0.006 / 1.994) = 0.17241.
    assert b.row("sensitivity_temperature").tilt_deg == pytest.approx(0.1714, abs=0.0011)
    assert b.row("sensitivity_temperature").tilt_deg == pytest.approx(math.degrees(math.asin(0.006 / 1.994)))
    # 65 µg/√Hz at 50 Hz: eq. 13 gives 0.411 mg ("0.4 mg RMS") -> 0.0235 deg ("0.02 deg", 1 digit).
    assert b.row("noise").reading_error_mg == pytest.approx(0.411, rel=0.01)
    assert 0.015 <= b.row("noise").tilt_deg <= 0.025
    # 7 %: 1.95 deg is the +7 % case, asin(0.07 / 2.07) = 1.938; the budget's worse sign (-7 %) gives 2.08.
    assert b.row("sensitivity").tilt_deg == pytest.approx(math.degrees(math.asin(0.07 / 1.93)), rel=1e-3)
    assert b.row("sensitivity_life").tilt_deg is None  # Table 1: NA


@pytest.mark.parametrize("sensor", ["iis2iclx", "ism330dhcx", "iis3dhhc"])
def test_monte_carlo_agrees_with_analytic(sensor: str) -> None:
    b = compute_budget(sensor, BudgetSettings(samples=SMALL))
    for r in b.rows:
        if r.tilt_deg is None:
            continue
        # every atan row is linear in its source: the stratified RMS is within a few %
        # (10 % is the bar)
        assert r.agree, (r.key, r.tilt_deg, r.mc_tilt_deg)
        assert r.mc_tilt_deg == pytest.approx(r.tilt_deg, rel=0.10)
    for cal, e in b.combined.items():
        # independent linear rows: the RMS of their sum is their RSS; the SE at 200 devices is ~5 %
        assert e["rss_mc_deg"] == pytest.approx(e["rss_deg"], rel=0.15), cal
        assert e["worst_case_mc_deg"] == pytest.approx(e["worst_case_deg"], rel=0.10), cal


def test_single_axis_near_90_differences_are_explained() -> None:
    b = compute_budget("iis2iclx", BudgetSettings(formula="asin", samples=SMALL))
    s = b.row("sensitivity")
    # Fig. 13: -2 % on one axis reads 0.98 g at 90 deg: 90 - asin(0.98) = 11.48 deg
    assert s.tilt_deg == pytest.approx(90.0 - math.degrees(math.asin(0.98)), rel=1e-6)
    for r in b.rows:
        assert r.agree or "not proportional" in r.difference, r.key


def test_calibration_removes_rows_and_lowers_the_total() -> None:
    b = compute_budget("iis2iclx", BudgetSettings(samples=SMALL, calibrated="tumble"))
    c = b.combined
    assert set(c["tumble"]["removed"]) == {"sensitivity", "offset", "cross_axis"}
    assert set(c["runtime"]["removed"]) == {"sensitivity", "sensitivity_life", "sensitivity_temperature",
                                            "offset", "offset_life", "offset_temperature"}
    assert c["tumble"]["rss_deg"] < c["none"]["rss_deg"] and c["runtime"]["rss_deg"] < c["none"]["rss_deg"]
    # after tumble the largest left are the offset's drifts (0.143, 0.092) and the 0.23 deg sensitivity drift
    left = [b.row(k).curve for k in c["tumble"]["rows"]]
    assert c["tumble"]["rss_deg"] == pytest.approx(max(math.sqrt(sum(x[i] ** 2 for x in left))
                                                       for i in range(len(left[0]))), rel=1e-4)


def test_fixed_angle_and_full_scale() -> None:
    b = compute_budget("iis2iclx", BudgetSettings(angle_deg=30.0, samples=SMALL))
    # 2 % on X at 30 deg: atan(1.02 tan 30°) - 30° ... both signs, -2 %: 0.50 deg (s sin cos = 0.496 linear)
    assert b.row("sensitivity").tilt_deg == pytest.approx(
        30.0 - math.degrees(math.atan(0.98 * math.tan(math.radians(30.0)))), rel=1e-6)
    small = compute_budget("iis2iclx", BudgetSettings(full_scale_g=0.5, formula="asin", samples=SMALL))
    assert small.conditions.angles_deg[1] == pytest.approx(math.degrees(math.asin(0.5 / 1.05)), abs=0.1)
    assert any("limits the angles" in w for w in small.warnings)
    assert small.conditions.lsb_g == pytest.approx(0.015e-3)  # registers.ACCEL_FS at 0.5 g
    with pytest.raises(ValueError, match="cannot measure at any angle with atan"):
        compute_budget("iis2iclx", BudgetSettings(full_scale_g=0.5))
    with pytest.raises(ValueError, match=r"--full-scale 4 g: IIS2ICLX has 0.5, 1, 2, 3 g"):
        compute_budget("iis2iclx", BudgetSettings(full_scale_g=4.0))


def test_averaging_reduces_the_noise_row() -> None:
    one = compute_budget("iis2iclx", BudgetSettings(samples=SMALL)).row("noise")
    many = compute_budget("iis2iclx", BudgetSettings(samples=SMALL, average=16)).row("noise")
    assert many.tilt_deg == pytest.approx(one.tilt_deg / 4.0, rel=1e-9)  # eq. 10: sigma / sqrt(16)
    assert many.mc_tilt_deg == pytest.approx(many.tilt_deg, rel=0.10)


def test_user_sensor_file(tmp_path) -> None:
    p = tmp_path / "part.toml"
    p.write_text('[part]\nname = "X1"\naxes = 2\nfull_scales_g = [2.0]\n'
                 'operating_temperature_c = [0.0, 50.0]\n'
                 '[accel.bias_mg]\nvalue = 5.0\nunit = "mg"\nsource = "my datasheet"\n', encoding="utf-8")
    b = compute_budget(str(p), BudgetSettings(samples=SMALL))
    assert b.row("offset").tilt_deg == pytest.approx(math.degrees(math.atan(5e-3)), rel=1e-9)
    assert b.row("noise").tilt_deg is None and "not known" in b.row("noise").method
    assert b.conditions.lsb_g == pytest.approx(4.0 / 65536)  # no register table: 16 bits over ±FS


@pytest.mark.parametrize(("text", "match"), [
    ('[part]\nname = "X"\naxes = 2\nfull_scales_g = [2.0]\noperating_temperature_c = [0, 50]\n'
     '[accel.bias_mg]\nvalue = 5.0\nunit = "mg"\n', r"part.toml: accel.bias_mg: missing 'source'"),
    ('[part]\nname = "X"\naxes = 2\nfull_scales_g = [2.0]\noperating_temperature_c = [0, 50]\n'
     '[accel.offset]\nvalue = 5.0\nunit = "mg"\nsource = "s"\n', r"accel.offset: unknown figure"),
    ('[part]\nname = "X"\naxes = 4\nfull_scales_g = [2.0]\noperating_temperature_c = [0, 50]\n',
     r"part.axes: must be 1, 2 or 3, got 4"),
    ('[part]\nname = "X"\naxes = 2\nfull_scales_g = [2.0]\noperating_temperature_c = [50, 0]\n',
     r"part.operating_temperature_c: low must be below high"),
    ("[part\n", r"part.toml: not valid TOML"),
])
def test_bad_sensor_files_name_file_and_key(tmp_path, text: str, match: str) -> None:
    p = tmp_path / "part.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError, match=match):
        load_sensor_file(str(p))


def test_cli_bad_input_exits_2(capsys) -> None:
    assert cli_main(["budget", "--sensor", "nosuchpart"]) == 2
    assert "unknown sensor 'nosuchpart'" in capsys.readouterr().err
    assert cli_main(["budget", "--sensor", "iis2iclx", "--angle", "120"]) == 2
    assert "--angle 120.0: must lie in 0..90" in capsys.readouterr().err
    assert cli_main(["budget", "--sensor", "iis2iclx", "--samples", "60", "--odr", "50"]) == 0
    cap = capsys.readouterr()
    assert "no 50 Hz ODR (nearest 52 Hz)" in cap.err and "zero-g offset" in cap.out


def _budget_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    assert cli_main(["budget", *argv, "--json", "--samples", "60"]) == 0
    return json.loads(capsys.readouterr().out)


def test_cli_takes_a_gateway_config(tmp_path, capsys) -> None:
    """Issue 17: `budget --sensor gatewayd.toml` wanted a sensor parameter file. A file with a [sensor]
    or [gateway] table is read as a gateway config: its chip, ODR and full scale are the budget's."""
    cfg = tmp_path / "gatewayd.toml"
    cfg.write_text('[sensor]\nchip = "ism330dhcx"\nodr_hz = 208.0\naccel_full_scale_g = 4.0\n'
                   'gyro_full_scale_dps = 500.0\n[estimator]\nmode = "dynamic"\n', encoding="utf-8")
    from_config = _budget_json(capsys, "--sensor", str(cfg))
    assert from_config["sensor"]["chip"] == "ism330dhcx", from_config["sensor"]
    assert from_config["conditions"]["odr_hz"] == 208.0
    assert from_config["conditions"]["full_scale_g"] == 4.0
    by_hand = _budget_json(capsys, "--sensor", "ism330dhcx", "--odr", "208", "--full-scale", "4")
    assert from_config["rows"] == by_hand["rows"]  # the same budget as the part with the same settings
    overridden = _budget_json(capsys, "--sensor", str(cfg), "--odr", "52")
    assert overridden["conditions"]["odr_hz"] == 52.0  # an option given still wins
    only_gateway = tmp_path / "gw.toml"  # [gateway] alone: the embedded defaults (iis2iclx, 52 Hz, 2 g)
    only_gateway.write_text('[gateway]\nid = "gw7"\n', encoding="utf-8")
    defaults = _budget_json(capsys, "--sensor", str(only_gateway))
    assert defaults["conditions"]["odr_hz"] == 52.0 and defaults["conditions"]["full_scale_g"] == 2.0


def test_cli_wrong_sensor_file_says_what_it_takes(tmp_path, capsys) -> None:
    bad_config = tmp_path / "bad.toml"
    bad_config.write_text('[sensor]\nchip = "lis3dh"\n', encoding="utf-8")
    assert cli_main(["budget", "--sensor", str(bad_config)]) == 2
    err = capsys.readouterr().err
    assert "sensor.chip" in err and "lis3dh" in err and "read as a gateway config" in err, err
    neither = tmp_path / "neither.toml"
    neither.write_text('[outputs.modbus]\nenabled = false\n', encoding="utf-8")
    assert cli_main(["budget", "--sensor", str(neither)]) == 2
    err = capsys.readouterr().err
    assert "neither.toml: outputs: unknown table" in err and "a gateway config ([sensor] or [gateway]" in err
