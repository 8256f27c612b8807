"""The command layer on a running daemon: writes validated like a config file, save/restore, commands."""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Any

import pytest

from gatewayd.commands import (
    COMMANDS,
    Arg,
    CommandError,
    CommandErrorKind,
    CommandSpec,
    register_command,
)
from gatewayd.persist import atomic_write_text
from tests.support.daemon import start, stop


async def test_bad_write_is_refused_like_a_config_file_and_changes_nothing(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    gw = out.gateway
    assert gw is d.commands  # outputs are bound to the command layer before they start
    before = d.config
    with pytest.raises(CommandError) as err:
        await gw.set_config({"estimator.average_samples": 0}, source="modbus")
    assert err.value.kind is CommandErrorKind.INVALID_VALUE
    # the line check-config would print for the same value in a file
    assert len(err.value.problems) == 1
    problem = err.value.problems[0]
    assert problem.startswith("modbus: estimator.average_samples = 0: expected"), problem
    # a key no protocol may write is refused before validation (issue 21: PROTOCOL_WRITABLE_KEYS)
    for key, value in (("sensor.odr_hz", 1666.0), ("estimator.no_such_key", 1),
                       ("outputs.modbus.writes_enabled", True), ("outputs.zenoh.commands", True)):
        with pytest.raises(CommandError) as err:
            await gw.set_config({key: value}, source="sdo")
        assert err.value.kind is CommandErrorKind.UNKNOWN
        assert f"{key}: not writable over a protocol" in str(err.value)
    assert d.config is before and d.commands.overrides == {}
    await stop(d, task)


async def test_good_write_applies_save_survives_restart_restore_drops_it(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    changed = await out.gateway.set_config({"estimator.average_samples": 8}, source="modbus")
    assert changed == ["estimator"] and d.config.estimator.average_samples == 8
    path = await out.gateway.save_parameters(source="modbus")
    assert path == tmp_path / "parameters.toml"
    assert "average_samples = 8" in path.read_text()
    await stop(d, task)

    d, task, out = await start(tmp_path)  # a new daemon on the same file and state dir
    assert d.config.estimator.average_samples == 8 and out.gateway.status().saved_parameters
    await out.gateway.restore_parameters(source="sdo")
    assert d.config.estimator.average_samples == 1 and not path.exists()
    await stop(d, task)


async def test_corrupt_saved_parameters_are_reported_and_ignored(tmp_path: Path,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    atomic_write_text(tmp_path / "parameters.toml", "[estimator]\naverage_samples = 0\n")
    with caplog.at_level(logging.ERROR, logger="gatewayd.daemon"):
        d, task, _ = await start(tmp_path)
    assert d.config.estimator.average_samples == 1  # the config file's value
    assert any("saved parameters ignored" in r.message and "estimator.average_samples = 0" in r.message
               for r in caplog.records)
    await stop(d, task)


async def test_named_commands_check_their_arguments(tmp_path: Path) -> None:
    calls: list[dict[str, Any]] = []

    async def handler(gw: Any, args: Any) -> dict[str, Any]:
        calls.append(dict(args))
        return {"ok": True}

    register_command(CommandSpec("test_echo", "Echo for tests.",
                                 (Arg("angle_deg", float, "An angle.", "deg", -180.0, 180.0),
                                  Arg("axis", str, "Axis.", choices=("x", "y"), default="x")), handler))
    try:
        d, task, out = await start(tmp_path)
        gw = out.gateway
        assert await gw.command("test_echo", {"angle_deg": 5}, source="zenoh") == {"ok": True}
        assert calls == [{"angle_deg": 5.0, "axis": "x"}]  # int accepted for float, default filled in
        for args, why in (({"angle_deg": 500.0}, "expected -180.0 to 180.0 deg"),
                          ({"angle_deg": "5"}, "expected float"),
                          ({"angle_deg": 1.0, "axis": "z"}, "expected one of"),
                          ({}, "missing argument angle_deg"),
                          ({"angle_deg": 1.0, "speed": 2}, "unknown argument(s) speed")):
            with pytest.raises(CommandError) as err:
                await gw.command("test_echo", args, source="zenoh")
            assert why in str(err.value) and err.value.kind is CommandErrorKind.INVALID_VALUE
        with pytest.raises(CommandError) as err:
            await gw.command("no_such_command", {}, source="zenoh")
        assert err.value.kind is CommandErrorKind.UNKNOWN
        assert len(calls) == 1  # refused commands never reached the handler
        await stop(d, task)
    finally:
        COMMANDS.pop("test_echo", None)


async def test_call_threadsafe_from_a_library_thread(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    gw = out.gateway
    # what a canopen SDO callback or a zenoh queryable does from its own thread
    result = await asyncio.to_thread(gw.call_threadsafe, gw.set_config({"estimator.lowpass_hz": 2.0},
                                                                        source="sdo"))
    assert result == ["estimator"] and d.config.estimator.lowpass_hz == 2.0
    await stop(d, task)


def test_every_protocol_key_is_in_the_writable_set() -> None:
    """The one set of protocol-writable keys covers every key the Modbus holding map, the CANopen object
    dictionary and the LSS store write (they would be refused otherwise)."""
    from gatewayd.commands import protocol_writable
    from gatewayd.outputs.canopen.od import OBJECTS
    from gatewayd.outputs.modbus.map import HOLDING_REGISTERS

    keys = {r.key for r in HOLDING_REGISTERS if r.key}
    keys |= {e.key for o in OBJECTS for e in o.entries if getattr(e, "key", None)}
    keys |= {"outputs.canopen.node_id", "outputs.canopen.bitrate"}  # CANopen LSS store (lss.py)
    from gatewayd.outputs.canopen.comm import Comm
    from gatewayd.outputs.canopen.settings import CanOpenSettings

    keys |= set(Comm.from_settings(CanOpenSettings()).as_config(10))  # what 1010h "save" stores
    assert len(keys) > 25
    assert sorted(k for k in keys if not protocol_writable(k)) == []
    for key in ("outputs.modbus.writes_enabled", "outputs.modbus.tcp.host", "outputs.zenoh.commands",
                "outputs.jsonlines.path", "gateway.state_dir", "sensor.bus.factory"):
        assert not protocol_writable(key), key


async def test_planted_parameters_file_applies_only_protocol_keys(tmp_path: Path,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    """A parameters.toml written into the state directory by hand (or an attacker) may only carry
    what a protocol could have saved: the rest is refused with a WARNING naming the key."""
    atomic_write_text(tmp_path / "parameters.toml", "[estimator]\naverage_samples = 4\n"
                      "[outputs.modbus]\nwrites_enabled = true\n[outputs.modbus.tcp]\nhost = \"192.0.2.10\"\n"
                      "[outputs.jsonlines]\npath = \"/tmp/elsewhere.jsonl\"\n")
    with caplog.at_level(logging.WARNING, logger="gatewayd.commands"):
        d, task, _ = await start(tmp_path)
    assert d.config.estimator.average_samples == 4  # a protocol key: applied
    # a documentation address (TEST-NET-1) that nothing binds: the refused key must leave the host alone
    assert d.config.outputs.modbus.writes_enabled is False
    assert d.config.outputs.modbus.tcp.host != "192.0.2.10"
    assert d.config.outputs.jsonlines.path != "/tmp/elsewhere.jsonl"
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    for key in ("outputs.modbus.writes_enabled", "outputs.modbus.tcp.host", "outputs.jsonlines.path"):
        assert any(key in m and "refused" in m for m in warned), (key, warned)
    assert sorted(d.commands.overrides) == ["estimator.average_samples"]
    await stop(d, task)
