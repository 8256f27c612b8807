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
from gatewayd.config.load import loads_config
from gatewayd.persist import atomic_write_text
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.test_daemon import Collect, config_text


async def start(tmp_path: Path, **kw: Any) -> tuple[Daemon, asyncio.Task[int], Collect]:
    out = Collect()
    cfg = loads_config(config_text(tmp_path, **kw), "<test>")
    d = Daemon(cfg, None, notifier=Notifier(env={}), outputs=[("collect", out, 0.0)])
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 5.0)
    return d, task, out


async def stop(d: Daemon, task: asyncio.Task[int]) -> None:
    d.request_stop()
    assert await asyncio.wait_for(task, 5.0) == 0


async def test_bad_write_is_refused_like_a_config_file_and_changes_nothing(tmp_path: Path) -> None:
    d, task, out = await start(tmp_path)
    gw = out.gateway
    assert gw is d.commands  # outputs are bound to the command layer before they start
    before = d.config
    with pytest.raises(CommandError) as err:
        await gw.set_config({"sensor.odr_hz": 1666.0}, source="modbus")
    assert err.value.kind is CommandErrorKind.INVALID_VALUE
    # the exact line check-config would print for the same value in a file
    assert err.value.problems == ("modbus: sensor.odr_hz = 1666.0: expected one of 12.5, 26, 52, 104, 208, "
                                  "416, 833 for chip iis2iclx",)
    with pytest.raises(CommandError) as err:
        await gw.set_config({"estimator.no_such_key": 1}, source="sdo")
    assert "unknown key" in str(err.value)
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
