"""The shipped examples do what their names say (issue 17).

A production example (every ``config/examples/*.toml`` not named ``emulator-*``) must reach real
hardware and real networks: the sensor on ``/dev/i2c-N``, CAN on a named python-can interface and
channel (never the in-process ``virtual`` bus), and no enabled output that only this machine can reach
(a Modbus, web or zenoh endpoint on 127.0.0.1 / ::1 / localhost). The emulator belongs in
``emulator-*.toml`` only. Every example passes ``gatewayd check-config`` through the real CLI, and the
README's service steps install an example that exists and is a production one.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from gatewayd.config.load import load_config
from gatewayd.config.schema import Config
from gatewayd.outputs.endpoints import is_loopback_host, local_only_findings, zenoh_host
from tests.helpers import REPO_ROOT

ROOT = REPO_ROOT
EXAMPLES = sorted((ROOT / "config" / "examples").glob("*.toml"))
PRODUCTION = [p for p in EXAMPLES if not p.name.startswith("emulator-")]
EMULATOR = [p for p in EXAMPLES if p.name.startswith("emulator-")]
CAN_TABLES = ("canopen", "j1939")


def raw(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def check_config(path: Path, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    """The real CLI; GATEWAYD_CONFIG points at a missing file so /etc on this machine cannot leak in."""
    env = {**os.environ, "GATEWAYD_CONFIG": str(tmp_path / "no-system-config.toml")}
    return subprocess.run([sys.executable, "-m", "gatewayd", "check-config", str(path)], capture_output=True,
                          text=True, timeout=60, cwd=tmp_path, env=env)


def test_the_examples_are_there() -> None:
    # the README and docs/profiles.md link these by name; one emulator file per demo scenario
    names = {p.name for p in EXAMPLES}
    assert names >= {"solar-tracker.toml", "modbus-plc.toml", "vehicle-dynamic.toml", "profile-leveling.toml",
                     "profile-rollover.toml", "profile-solar.toml", "emulator-fixed.toml",
                     "emulator-vehicle.toml"}, names
    assert len(PRODUCTION) >= 6 and len(EMULATOR) >= 2


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_passes_check_config(path: Path, tmp_path: Path) -> None:
    r = check_config(path, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0] == f"{path}: OK"
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("path", PRODUCTION, ids=lambda p: p.name)
def test_production_example_is_on_real_hardware(path: Path) -> None:
    cfg = load_config(path)
    data = raw(path)
    # the sensor on /dev/i2c-1 (a Pi's header bus), at one of the two SA0 addresses
    assert (cfg.sensor.bus.kind, cfg.sensor.bus.number) == ("i2c", 1), cfg.sensor.bus
    assert cfg.sensor.address in (0x6A, 0x6B)
    # no emulator table at all: an emulator scenario in a production file is a trap (issue 17)
    assert "emulator" not in data.get("sensor", {}), f"{path.name}: [sensor.emulator] is for emulator-*.toml"
    # at least one output reaches another machine: a gateway that serves nobody is not production
    out = cfg.outputs
    wire = [out.modbus.enabled, out.canopen.enabled, out.j1939.enabled, out.zenoh.enabled, out.web.enabled]
    assert any(wire), f"{path.name}: no fieldbus or network output enabled"


@pytest.mark.parametrize("path", PRODUCTION, ids=lambda p: p.name)
def test_production_example_has_no_virtual_or_loopback_output(path: Path) -> None:
    assert local_only_findings(load_config(path)) == [], path.name


@pytest.mark.parametrize("path", PRODUCTION, ids=lambda p: p.name)
def test_every_can_table_names_interface_and_channel(path: Path) -> None:
    # A table that names only the channel keeps interface = "virtual" (the default): issue 17 found
    # `opened virtual 'can0'` in the log. Both keys, and a real bus, in every CAN table, on or off.
    outputs = raw(path).get("outputs", {})
    for name in CAN_TABLES:
        table = outputs.get(name)
        assert table is not None, f"{path.name}: [outputs.{name}] missing: the default is enabled on virtual"
        assert {"interface", "channel"} <= table.keys(), f"{path.name}: [outputs.{name}] {sorted(table)}"
        assert (table["interface"], table["channel"]) == ("socketcan", "can0"), f"{path.name}: {name}"


def test_the_checker_catches_the_embedded_default() -> None:
    # The embedded default is loopback / in-process by design: the checker must name each such output.
    assert local_only_findings(Config()) == [
        "outputs.modbus.tcp.host = 127.0.0.1",
        "outputs.web.host = 127.0.0.1",
        "outputs.zenoh.listen = tcp/127.0.0.1:7447",
        "outputs.zenoh: no endpoint off this machine",
        "outputs.canopen.interface = virtual",
        "outputs.j1939.interface = virtual",
    ]
    assert zenoh_host("tls/[::1]:7447") == "[::1]" and is_loopback_host(zenoh_host("tcp/localhost:7447"))
    assert not is_loopback_host(zenoh_host("tcp/0.0.0.0:7447"))


@pytest.mark.parametrize("path", EMULATOR, ids=lambda p: p.name)
def test_emulator_examples_run_on_the_emulator(path: Path) -> None:
    assert load_config(path).sensor.bus.kind == "emulator"


README_INSTALL = re.compile(r"install -m 0644 (config/examples/\S+\.toml) /etc/gatewayd/gatewayd\.toml")


def test_readme_service_steps_install_a_production_example() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    installed = README_INSTALL.findall(readme)
    assert len(installed) == 1, installed  # one service path, one file
    path = ROOT / installed[0]
    assert path.is_file() and path in PRODUCTION, installed[0]
    cfg = load_config(path)
    # a privileged port needs the capability the stock unit does not hold: the steps must add it
    if cfg.outputs.modbus.enabled and cfg.outputs.modbus.tcp.enabled and cfg.outputs.modbus.tcp.port < 1024:
        assert "AmbientCapabilities=CAP_NET_BIND_SERVICE" in readme
    assert "docs/hardware.md" in readme and "docs/troubleshooting.md" in readme
    for doc in ("docs/hardware.md", "docs/troubleshooting.md"):
        assert (ROOT / doc).is_file(), doc


def test_readme_says_what_the_embedded_default_runs() -> None:
    # Issue 17: the README said CANopen/J1939 run in the default while its CANopen section said they
    # are off. The code is the truth: both run, on the in-process `virtual` channel.
    default = Config().outputs
    assert (default.canopen.enabled, default.canopen.interface) == (True, "virtual")
    assert (default.j1939.enabled, default.j1939.interface) == (True, "virtual")
    readme = " ".join((ROOT / "README.md").read_text(encoding="utf-8").split())
    assert "off in the embedded default" not in readme
    assert "Both run in the embedded default, on the python-can `virtual` channel" in readme
    assert (default.modbus.tcp.host, default.modbus.tcp.port) == ("127.0.0.1", 5020)
    assert "Modbus TCP on 127.0.0.1:5020" in readme
