"""The real `gatewayd` command, run as a subprocess (`python -m gatewayd`): exit codes and what it prints."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from gatewayd.config.doc import render_default_toml, render_markdown
from gatewayd.config.load import load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "config/examples/solar-tracker.toml"


def gatewayd(*args: str | Path, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """Run the CLI; GATEWAYD_CONFIG points at a missing file so /etc on this machine cannot leak in."""
    env = {**os.environ, "GATEWAYD_CONFIG": str(tmp_path / "no-system-config.toml")}
    return subprocess.run([sys.executable, "-m", "gatewayd", *map(str, args)], capture_output=True,
                          text=True, timeout=60, cwd=tmp_path, env=env)


@pytest.fixture
def bad_config(tmp_path: Path) -> Path:
    path = tmp_path / "gatewayd.toml"
    path.write_text('[sensor]\nchip = "iis2iclx"\nodr_hz = 1666.0\nodr = 5\n', encoding="utf-8")
    return path


def test_check_config_bad_file_prints_every_problem_and_exits_2(bad_config: Path, tmp_path: Path) -> None:
    r = gatewayd("check-config", bad_config, tmp_path=tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [
        f"{bad_config}: sensor.odr = 5: unknown key; did you mean sensor.odr_hz?",
        f"{bad_config}: sensor.odr_hz = 1666.0: expected one of 12.5, 26, 52, 104, 208, 416, 833 "
        "for chip iis2iclx",
        "2 problems found",
    ]
    assert r.stdout == ""


def test_check_config_syntax_error_and_missing_file(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[sensor\n")
    r = gatewayd("check-config", broken, tmp_path=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith(f"{broken}: line 1, column 8: invalid TOML: ")
    r = gatewayd("check-config", tmp_path / "nope.toml", tmp_path=tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines()[0] == f"{tmp_path / 'nope.toml'}: cannot read config file: no such file"


def test_check_config_good_file_prints_summary_and_exits_0(tmp_path: Path) -> None:
    r = gatewayd("check-config", EXAMPLE, tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == f"{EXAMPLE}: OK"
    assert "  sensor:    row07-tilt: iis2iclx on /dev/i2c-1 at 0x6A" in lines
    assert "             26 Hz, ±1 g" in lines
    assert "  estimator: static, average 26" in lines
    outputs = [x for x in lines if x.startswith("  outputs:   ")]
    assert outputs and outputs[0].startswith("  outputs:   jsonlines (stdout)"), lines  # enabled, in order


def test_check_config_print_is_the_effective_config(tmp_path: Path) -> None:
    r = gatewayd("check-config", EXAMPLE, "--print", tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    assert parse_config(tomllib.loads(r.stdout), "printed") == load_config(EXAMPLE)
    assert "lpf2_divisor = 10\n" in r.stdout and "average_samples = 26\n" in r.stdout


def test_config_doc_prints_the_markdown(tmp_path: Path) -> None:
    r = gatewayd("config-doc", tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout == render_markdown()
    assert r.stdout.startswith("# gatewayd configuration reference\n")


def test_config_doc_output_and_check(tmp_path: Path) -> None:
    out = tmp_path / "config.md"
    r = gatewayd("config-doc", "--output", out, tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    assert out.read_text(encoding="utf-8") == render_markdown()
    assert gatewayd("config-doc", "--output", out, "--check", tmp_path=tmp_path).returncode == 0
    out.write_text("stale\n")
    r = gatewayd("config-doc", "--output", out, "--check", tmp_path=tmp_path)
    assert r.returncode == 1 and "gatewayd config-doc --output docs/config.md" in r.stderr
    toml_out = tmp_path / "gatewayd.toml"
    assert gatewayd("config-doc", "--toml", "-o", toml_out, tmp_path=tmp_path).returncode == 0
    assert toml_out.read_text(encoding="utf-8") == render_default_toml()


def test_unknown_command_and_no_command_exit_2(tmp_path: Path) -> None:
    r = gatewayd("frobnicate", tmp_path=tmp_path)
    assert r.returncode == 2
    assert r.stderr.startswith("usage: gatewayd")
    assert "invalid choice: 'frobnicate'" in r.stderr
    r = gatewayd(tmp_path=tmp_path)
    assert r.returncode == 2 and "check-config" in r.stderr


def test_run_with_bad_config_exits_2_before_starting(bad_config: Path, tmp_path: Path) -> None:
    r = gatewayd("run", "--config", bad_config, tmp_path=tmp_path)
    assert r.returncode == 2
    # Only the problems: the daemon's first log line ("gatewayd starting: ...") never comes.
    assert r.stderr.splitlines() == [
        f"{bad_config}: sensor.odr = 5: unknown key; did you mean sensor.odr_hz?",
        f"{bad_config}: sensor.odr_hz = 1666.0: expected one of 12.5, 26, 52, 104, 208, 416, 833 "
        "for chip iis2iclx",
        "2 problems found",
    ]
    r = gatewayd("run", "--config", tmp_path / "typo.toml", tmp_path=tmp_path)
    assert r.returncode == 2 and "cannot read config file: no such file" in r.stderr
    r = gatewayd("run", "--log-level", "verbose", tmp_path=tmp_path)
    assert r.returncode == 2 and "invalid choice: 'verbose'" in r.stderr


def test_replay_bad_input_exits_2(tmp_path: Path) -> None:
    out = tmp_path / "out.csv"
    r = gatewayd("replay", tmp_path / "missing.csv", "-o", out, tmp_path=tmp_path)
    missing = tmp_path / "missing.csv"
    assert (r.returncode, r.stderr.strip()) == (2, f"gatewayd replay: {missing}: no such file")
    rec = tmp_path / "in.csv"
    rec.write_text("t,ax,ay\n0,0,0\n")
    r = gatewayd("replay", rec, "-o", tmp_path / "no-dir" / "out.csv", tmp_path=tmp_path)
    assert r.returncode == 2 and f"directory {tmp_path / 'no-dir'} does not exist" in r.stderr
    r = gatewayd("replay", rec, "-o", rec, tmp_path=tmp_path)
    assert r.returncode == 2 and "would overwrite the input" in r.stderr
    # dynamic tilt needs gyro readings: a CSV without gx, gy, gz is refused for what it lacks (the chip
    # follows the columns: with them the default config replays as the ISM330DHCX, test_replay.py)
    r = gatewayd("replay", rec, "-o", out, "--mode", "dynamic", tmp_path=tmp_path)
    assert r.returncode == 2
    assert r.stderr.splitlines()[0] == ("gatewayd replay: dynamic mode needs the gyro readings, and the CSV "
                                        "has no gx, gy, gz columns (use --mode static)")
    r = gatewayd("replay", rec, tmp_path=tmp_path)  # -o is required
    assert r.returncode == 2 and "-o/--output" in r.stderr


ENDPOINTS_TOML = """\
[outputs.modbus.tcp]
host = "192.0.2.10"
port = 502
[outputs.modbus.rtu]
enabled = true
port = "/dev/ttyUSB0"
[outputs.canopen]
interface = "socketcan"
channel = "can0"
[outputs.j1939]
interface = "virtual"
[outputs.zenoh]
listen = ["tcp/192.0.2.10:7447"]
connect = ["tcp/192.168.1.10:7447"]
[outputs.web]
host = "127.0.0.1"
"""


def test_check_config_lists_every_endpoint_and_warns_for_local_only(tmp_path: Path) -> None:
    # Issue 17: what a PLC or master must connect to, and a warning (exit still 0) for each output only
    # this machine can reach: loopback hosts and the in-process `virtual` CAN bus.
    path = tmp_path / "endpoints.toml"
    path.write_text(ENDPOINTS_TOML, encoding="utf-8")
    r = gatewayd("check-config", path, tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    first = lines.index("  endpoints: modbus tcp 192.0.2.10:502 unit 1, rtu /dev/ttyUSB0 19200 8E1 unit 1")
    assert lines[first + 1:first + 6] == [
        "             canopen socketcan can0 node 10 250 kbit/s",
        "             j1939 virtual gatewayd address 128 (in-process bus)",
        "             web http://127.0.0.1:8080/",
        "             zenoh peer listen tcp/192.0.2.10:7447, connect tcp/192.168.1.10:7447",
        "             jsonlines stdout",
    ]
    warned = [x.split(": warning: ", 1)[1].split(":")[0] for x in r.stderr.splitlines()]
    assert warned == ["outputs.web.host = 127.0.0.1", "outputs.j1939.interface = virtual"], r.stderr
    assert all(x.startswith(f"{path}: warning: ") for x in r.stderr.splitlines())
    # a production example has no warning at all
    r = gatewayd("check-config", EXAMPLE, tmp_path=tmp_path)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    host = load_config(EXAMPLE).outputs.modbus.tcp.host  # the example serves the plant network
    assert f"  endpoints: modbus tcp {host}:502 unit 1" in r.stdout.splitlines()


def test_eds_and_dbc_are_package_data_and_current() -> None:
    # Issue 17: installed from a wheel there is no docs/; the EDS and DBC ship inside the package and
    # are generated from the one object dictionary / message table like the docs/ copies.
    from fnmatch import fnmatch

    from gatewayd.outputs.canopen.eds import generate_eds
    from gatewayd.outputs.j1939.messages import dbc_text
    from gatewayd.outputs.packaged import DBC_PATH, EDS_PATH, REGENERATE

    assert EDS_PATH.read_text(encoding="utf-8") == generate_eds(), f"stale: run `{REGENERATE}`"
    assert DBC_PATH.read_text(encoding="utf-8") == dbc_text(), f"stale: run `{REGENERATE}`"
    globs = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    package = ROOT / "gatewayd"
    for path in (EDS_PATH, DBC_PATH):
        rel = path.relative_to(package).as_posix()
        assert any(fnmatch(rel, g) for g in globs["gatewayd"]), (rel, globs)


def test_canopen_docs_and_j1939_dbc_work_outside_the_repo(tmp_path: Path) -> None:
    from gatewayd.outputs.canopen.eds import generate_eds, generate_markdown
    from gatewayd.outputs.j1939.messages import dbc_text

    # cwd is tmp_path: no docs/ here (the old default wrote docs/gatewayd.eds: FileNotFoundError)
    r = gatewayd("canopen-docs", tmp_path=tmp_path)
    assert r.returncode == 0 and r.stdout == generate_eds(), r.stderr
    out = tmp_path / "out"
    out.mkdir()
    r = gatewayd("canopen-docs", "--output", out, tmp_path=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (out / "gatewayd.eds").read_text(encoding="utf-8") == generate_eds()
    assert (out / "canopen.md").read_text(encoding="utf-8") == generate_markdown()
    assert gatewayd("canopen-docs", "--check", "--output", out, tmp_path=tmp_path).returncode == 0
    (out / "canopen.md").write_text("old\n", encoding="utf-8")
    r = gatewayd("canopen-docs", "--check", "--output", out, tmp_path=tmp_path)
    assert r.returncode == 1 and f"{out / 'canopen.md'} is not current" in r.stderr
    r = gatewayd("canopen-docs", "--output", tmp_path / "missing", tmp_path=tmp_path)
    assert (r.returncode, r.stderr.strip()) == (2, f"gatewayd canopen-docs: --output {tmp_path / 'missing'}: "
                                                   "no such directory")
    dbc = tmp_path / "anywhere.dbc"
    r = gatewayd("j1939-dbc", "--output", dbc, tmp_path=tmp_path)
    assert r.returncode == 0 and dbc.read_text(encoding="utf-8") == dbc_text(), r.stderr
