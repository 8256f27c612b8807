"""JSON-lines output: the line format, files, stdout, and failures that must not escape publish()."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import pytest

from gatewayd.config.schema import JsonLinesSettings
from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs import REGISTRY, GatewayStatus, Snapshot, build_outputs, output_class
from gatewayd.outputs.jsonlines import JsonLinesOutput, encode_line
from tests.helpers import REPO_ROOT


def result(count: int = 7, pitch: float = 1.25, flags: ResultFlag = ResultFlag.NONE) -> TiltResult:
    return TiltResult(
        t=12.5, pitch_deg=pitch, roll_deg=-3.5, inclination_deg=3.7, theta_deg=1.25, psi_deg=-3.5,
        phi_deg=3.7, tilt_asin_deg=1.25, tilt_acos_deg=math.nan, tilt_atan_deg=math.inf,
        up=(0.02, -0.06, math.nan), temperature_c=25.0, error_deg=0.01, valid=not flags,
        flags=flags, sample_count=count,
    )


def snap(r: TiltResult) -> Snapshot:
    """The daemon's push around one result (the status is not part of the line)."""
    status = GatewayStatus(gateway_id="gw1", sensor_id="s1", chip="iis2iclx", firmware_version="0",
                           uptime_s=1.0, samples=r.sample_count, faults=0, fault=None, ready=True,
                           last_result=r)
    return Snapshot(r, status)


def test_line_is_compact_json_with_nan_as_null() -> None:
    line = encode_line(result(flags=ResultFlag.SENSOR_FAULT | ResultFlag.STALE))
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    obj = json.loads(line)
    assert obj["pitch_deg"] == 1.25
    assert obj["tilt_acos_deg"] is None and obj["tilt_atan_deg"] is None  # NaN and inf -> null
    assert obj["up"] == [0.02, -0.06, None]
    assert obj["flags"] == int(ResultFlag.SENSOR_FAULT | ResultFlag.STALE) == 0x11
    assert obj["flag_names"] == ["SENSOR_FAULT", "STALE"]
    assert obj["valid"] is False and obj["sample_count"] == 7
    assert b" " not in line  # compact separators: one line per result stays short


async def test_file_is_appended_one_line_per_result(tmp_path: Path) -> None:
    path = tmp_path / "tilt.jsonl"
    path.write_text('{"existing": true}\n')
    out = JsonLinesOutput(JsonLinesSettings(path=str(path)))
    await out.start()
    for i in range(3):
        await out.publish(snap(result(count=i, pitch=float(i))))
        # flushed per line: the file holds the line as soon as publish returns
        assert path.read_text().count("\n") == 2 + i
    await out.stop()
    lines = path.read_text().splitlines()
    assert json.loads(lines[0]) == {"existing": True}
    assert [json.loads(x)["sample_count"] for x in lines[1:]] == [0, 1, 2]
    assert out.health().ok and out.health().errors == 0


async def test_stdout(capfd: pytest.CaptureFixture[str]) -> None:
    out = JsonLinesOutput(JsonLinesSettings(path="-"))
    await out.start()
    await out.publish(snap(result(count=42)))
    await out.stop()
    captured = capfd.readouterr().out.splitlines()
    assert [json.loads(x)["sample_count"] for x in captured] == [42]


async def test_start_names_the_file_it_cannot_open(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-dir" / "tilt.jsonl"
    out = JsonLinesOutput(JsonLinesSettings(path=str(missing)))
    with pytest.raises(OSError) as err:
        await out.start()
    assert str(missing) in str(err.value)


async def test_full_disk_is_health_not_exception() -> None:
    out = JsonLinesOutput(JsonLinesSettings(path="/dev/full"))  # every write fails with ENOSPC
    await out.start()
    await out.publish(snap(result()))
    await out.publish(snap(result()))
    await out.stop()
    h = out.health()
    assert not h.ok and h.errors == 2
    assert "No space left" in h.last_error and "/dev/full" in h.last_error


@contextlib.contextmanager
def fifo(tmp_path: Path):
    """A named pipe with a non-blocking reader open (so the writer's open() does not wait)."""
    path = tmp_path / "pipe"
    os.mkfifo(path)
    rfd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        yield path, rfd
    finally:
        with contextlib.suppress(OSError):
            os.close(rfd)


async def test_broken_pipe_is_health_not_exception(tmp_path: Path) -> None:
    with fifo(tmp_path) as (path, rfd):
        out = JsonLinesOutput(JsonLinesSettings(path=str(path)))
        await out.start()
        await out.publish(snap(result(count=1)))
        assert json.loads(os.read(rfd, 65536))["sample_count"] == 1
        os.close(rfd)  # the reader goes away (e.g. `gatewayd run | head -1` after one line)
        await out.publish(snap(result(count=2)))
        await out.stop()
    h = out.health()
    assert not h.ok and h.errors == 1 and "Broken pipe" in h.last_error


async def test_stalled_reader_does_not_block_the_event_loop(tmp_path: Path) -> None:
    with fifo(tmp_path) as (path, rfd):
        out = JsonLinesOutput(JsonLinesSettings(path=str(path)))
        await out.start()
        line_len = len(encode_line(result()))
        # Fill the pipe until a line no longer fits: from then on a plain write() would block.
        wfd = out._fd
        assert wfd is not None
        os.set_blocking(wfd, False)
        with contextlib.suppress(BlockingIOError):
            while True:
                os.write(wfd, b"x" * line_len)
        os.set_blocking(wfd, True)

        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                await asyncio.sleep(0.005)
                ticks += 1

        tick_task = asyncio.create_task(ticker())
        publish = asyncio.create_task(out.publish(snap(result(count=99))))
        await asyncio.sleep(0.2)
        assert not publish.done()  # the write is waiting for the reader ...
        assert ticks >= 10  # ... and the loop kept running (0.2 s / 5 ms = 40 ticks if idle; 10 is slack)
        drained = b""
        t0 = time.monotonic()
        while not publish.done() and time.monotonic() - t0 < 5.0:
            with contextlib.suppress(BlockingIOError):
                drained += os.read(rfd, 1 << 20)
            await asyncio.sleep(0.01)
        await publish
        tick_task.cancel()
        with contextlib.suppress(BlockingIOError):
            drained += os.read(rfd, 1 << 20)
        await out.stop()
    last = drained.rstrip(b"\n").rsplit(b"\n", 1)[-1]
    assert last.endswith(b"}")
    assert json.loads(last[last.index(b"{"):])["sample_count"] == 99  # written whole, after the filler
    assert out.health().ok


def test_registry_builds_enabled_outputs_with_their_rate() -> None:
    from gatewayd.config.schema import OutputsSettings

    assert output_class("jsonlines") is JsonLinesOutput
    assert set(REGISTRY) <= {f for f in OutputsSettings.__dataclass_fields__}  # every entry names a table
    defaults = OutputsSettings()
    others_off = {n: dataclasses.replace(getattr(defaults, n), enabled=False)
                  for n in REGISTRY if n != "jsonlines"}
    built = build_outputs(OutputsSettings(jsonlines=JsonLinesSettings(rate_hz=25.0), **others_off))
    assert [(n, type(o), r) for n, o, r in built] == [("jsonlines", JsonLinesOutput, 25.0)]
    assert build_outputs(OutputsSettings(jsonlines=JsonLinesSettings(enabled=False), **others_off)) == []
    # with the defaults every registered output is enabled, in registry order
    assert [n for n, _, _ in build_outputs(defaults)] == list(REGISTRY)


def test_line_carries_wall_time_beside_sensor_time() -> None:
    # Issue 17: sensor time t (the sensor's clock) and the UTC wall clock when the line was written,
    # ISO 8601 with microseconds and Z (docs/flags.md and the module docstring say so)
    line = json.loads(encode_line(result(), wall_time=1748858400.123456))
    assert list(line)[:2] == ["t", "wall_time"]
    assert line["t"] == 12.5 and line["wall_time"] == "2025-06-02T10:00:00.123456Z"
    before = time.time()
    stamp = json.loads(encode_line(result()))["wall_time"]
    from datetime import datetime

    written = datetime.strptime(stamp, "%Y-%m-%dT%H:%M:%S.%f%z").timestamp()
    assert before - 1e-6 <= written <= time.time() + 1e-6  # now, in UTC (the Z is +00:00)


def test_flags_doc_is_current_and_lists_every_invalidating_flag() -> None:
    from gatewayd.estimators.result import INVALIDATING, flag_items
    from gatewayd.outputs.flags_doc import COMMAND, render_markdown

    root = REPO_ROOT
    text = (root / "docs" / "flags.md").read_text(encoding="utf-8")
    assert text == render_markdown(), f"docs/flags.md is stale: run `{COMMAND}`"
    rows = [r for r in text.splitlines() if r.startswith("| ") and "0x" in r]
    assert len(rows) == len(flag_items())
    yes = {r.split("`")[1] for r in rows if r.endswith("**yes** |")}
    assert yes == {f.name for f in flag_items() if f & INVALIDATING}
    assert "docs/flags.md" in (root / "README.md").read_text(encoding="utf-8")
