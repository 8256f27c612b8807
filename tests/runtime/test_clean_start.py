"""A clean start: no fault, no data fault, no EMCY, on both chips, static and dynamic, 20 starts each.

Issue 14: every start of an emulated ISM330DHCX in dynamic mode logged ``data fault [fifo_overrun]``
about 8 ms after ``sensor open`` and raised EMCY FF01h. The cause: the driver's `SampleBatch.dropped`
also counted the start-up (settling) discards, and the dynamic estimator reads ``dropped > 0`` as lost
samples (FIFO_OVERRUN). The driver now reports discards in `SampleBatch.discarded`.

Each start runs the in-process daemon from a shipped example file (bus switched to the emulator, the
CANopen node on a python-can virtual bus, every other output off) and listens on that bus from the
test for EMCY frames (COB-ID 0x80 + node). Half of the starts use the emulator's other chip modes
(accel word first, all-axis markers, a chip that needs BOOT) so the clean start does not hang on one
reading of the silicon.
"""

from __future__ import annotations

import asyncio
import logging
import tomllib
from pathlib import Path
from typing import Any

import can
import pytest

from gatewayd.config.load import parse_config
from gatewayd.emulator import make_emulated_bus
from gatewayd.emulator.chip import ChipModes
from gatewayd.runtime.daemon import Daemon
from gatewayd.runtime.systemd import Notifier
from tests.helpers import REPO_ROOT

ROOT = REPO_ROOT
STARTS = 20
RUN_AFTER_READY_S = 0.3  # wall seconds of running after the first batch: covers the first ~15 batches
OUTPUTS = ("jsonlines", "zenoh", "modbus", "canopen", "j1939", "web")
OTHER_MODES = ChipModes(marker="all", word_order="accel_first", needs_boot=True)


def example(name: str, tmp_path: Path, channel: str, **sensor: Any) -> Any:
    """A shipped example with the emulator bus, its CANopen node on a virtual bus, other outputs off."""
    data = tomllib.loads((ROOT / "config" / "examples" / name).read_text())
    data.setdefault("gateway", {})["state_dir"] = str(tmp_path)
    data["gateway"]["log_level"] = "info"
    data["sensor"].update(sensor)
    # generous: a loaded 2-core machine may starve the reader for a few hundred ms; a stale episode
    # from that is not the start-up fault this test is about (the examples say 0.25-0.5 s)
    data["sensor"]["read_timeout_s"] = 3.0
    data["sensor"]["bus"] = {"kind": "emulator"}
    outputs = data.setdefault("outputs", {})
    for name in OUTPUTS:  # every output off (none binds a port), the CANopen node on the virtual bus
        outputs[name] = {**outputs.get(name, {}), "enabled": False}
    outputs["canopen"].update(enabled=True, interface="virtual", channel=channel)
    data.pop("calibration", None)
    return parse_config(data, name)


class ModeBus:
    """``open_bus`` for the daemon: the emulated chip of the config, in the given chip modes."""

    def __init__(self, modes: ChipModes | None) -> None:
        self.modes = modes

    def __call__(self, settings: Any, clock: Any) -> Any:
        bus = make_emulated_bus(settings, clock)
        if self.modes is not None:
            for chip in bus.chips.values():
                chip.modes = self.modes
        return bus


async def one_start(cfg: Any, modes: ChipModes | None, listener: can.BusABC) -> dict[str, Any]:
    d = Daemon(cfg, None, notifier=Notifier(env={}), open_bus=ModeBus(modes))
    task = asyncio.create_task(d.run(install_signals=False))
    try:
        await asyncio.wait_for(d.ready.wait(), 10.0)
        await asyncio.sleep(RUN_AFTER_READY_S)
    finally:
        d.request_stop()
        code = await asyncio.wait_for(task, 10.0)
    emcy = []
    while (msg := listener.recv(0.0)) is not None:
        if msg.arbitration_id == 0x80 + cfg.outputs.canopen.node_id and msg.dlc:
            emcy.append(bytes(msg.data))
    return {"code": code, "faults": d.stats.faults, "by_kind": dict(d.stats.faults_by_kind),
            "data_faults": dict(d.data_faults), "samples": d.stats.samples, "emcy": emcy,
            "recoveries": d.stats.recoveries}


CASES = [
    ("iis2iclx static", "emulator-fixed.toml", {"chip": "iis2iclx"}),
    ("ism330dhcx static", "emulator-fixed.toml", {"chip": "ism330dhcx"}),
    ("ism330dhcx dynamic (vehicle)", "vehicle-dynamic.toml", {}),
    ("ism330dhcx dynamic (rollover)", "profile-rollover.toml", {}),
]


@pytest.mark.parametrize(("what", "name", "sensor"), CASES, ids=[c[0] for c in CASES])
async def test_twenty_clean_starts(what: str, name: str, sensor: dict[str, Any], tmp_path: Path,
                                   caplog: pytest.LogCaptureFixture) -> None:
    channel = f"clean-start-{name}-{sensor.get('chip', '')}"
    cfg = example(name, tmp_path, channel, **sensor)
    assert cfg.sensor.chip == sensor.get("chip", "ism330dhcx")
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    caplog.set_level(logging.INFO)
    try:
        results = []
        for i in range(STARTS):
            caplog.clear()
            r = await one_start(cfg, OTHER_MODES if i % 2 else None, listener)
            r["errors"] = [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.ERROR]
            r["opens"] = sum("sensor open:" in rec.getMessage() for rec in caplog.records)
            results.append(r)
    finally:
        listener.shutdown()
    for i, r in enumerate(results):
        label = f"{what}, start {i + 1} ({'other chip modes' if i % 2 else 'default modes'})"
        # Bounds: not one fault, data fault, error log line or EMCY frame in any start; the daemon ran
        # (samples went through) and opened the sensor once.
        assert r["code"] == 0 and r["opens"] == 1, (label, r)
        assert r["samples"] > 0, (label, r)
        assert r["faults"] == 0 and not r["by_kind"] and not r["data_faults"], (label, r)
        assert r["errors"] == [], (label, r)
        assert r["emcy"] == [], (label, r)
