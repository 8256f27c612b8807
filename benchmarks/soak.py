"""Soak: the daemon at maximum ODR with every output active and random faults, for a while.

One command: ``python benchmarks/soak.py [--seconds 600]`` (tests/runtime/test_soak.py runs 60 s of it).
An in-process daemon runs an emulated IIS2ICLX at 833 Hz (its maximum ODR) in real time with JSON
lines (every sample, to a file), Modbus TCP (a client polls every 10 ms), zenoh (a subscriber),
CANopen and J1939 on one python-can virtual bus (a listener counts frames). Every 2-5 s a random
fault is injected for 0.1-0.5 s (NACKs, timeouts, cable cut, shock past full scale, temperature out
of range, stuck output, brown-out). Every second: RSS, asyncio task count, thread count.

Checks (the same in the test): memory and task counts flat (RSS of the last third within
``RSS_SLACK_MB`` of the first third's, no kind of task more numerous in the last third than in the
first at the median sample (`tasks_grown`), the thread floor not higher), and no
sample lost outside injected faults: in the JSON lines (every sample) the sample counter only
jumps next to an invalid result, and the chip reports no FIFO loss (dropped_samples == 0).
Results: benchmarks/results/soak.json and a table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import socket
import statistics
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RSS_SLACK_MB = 8.0  # allocator and zenoh buffers wander by a few MB; a leak of 1 kB per sample is 50 MB/min


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def task_names(tasks: set[asyncio.Task[Any]]) -> list[str]:
    """What runs, sorted: each task as its coroutine's qualified name (a leak shows as a name that
    appears during the run and never goes away; unnamed tasks' "Task-<n>" names would hide that)."""
    return sorted(getattr(t.get_coro(), "__qualname__", t.get_name()) for t in tasks)


def tasks_grown(first: list[dict[str, Any]], last: list[dict[str, Any]]) -> dict[str, list[float]]:
    """Tasks (by coroutine name) more numerous in the last third than in the first, each third taken
    at its median sample: {name: [first-third median, last-third median]}; empty when nothing leaked.

    Why per name and medians, not the total floors (minimum per third): two legitimate tasks made the
    floors differ without a leak (16 vs 15). The Modbus client's connection task starts once the
    daemon's loop accepts the connection, after the first sample, so the first third's floor lacked
    it; zenoh's status loop waits in a new `asyncio.wait_for` task each round, so a sample now and
    then falls between two of them and a third without such a sample has a floor one higher. A leak
    still shows: a task that stays (a retry never finished) or keeps being added is in more than half
    of the last third's samples, and more of its kind than in the first third's; a short-lived task (a
    reload, a recovery in flight) caught in a few samples is not."""
    def counts(sample: dict[str, Any]) -> dict[str, int]:
        out: dict[str, int] = {}
        for name in sample["task_names"]:
            out[name] = out.get(name, 0) + 1
        return out

    first_c, last_c = [counts(s) for s in first], [counts(s) for s in last]
    grown = {}
    for n in sorted({n for c in first_c + last_c for n in c}):
        before = statistics.median(c.get(n, 0) for c in first_c)
        after = statistics.median(c.get(n, 0) for c in last_c)
        if after > before:
            grown[n] = [before, after]
    return grown


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def config_text(tmp: Path, channel: str, mport: int, zport: int) -> str:
    return f"""
[gateway]
id = "soak"
state_dir = "{tmp}"
log_level = "warning"
[sensor]
chip = "iis2iclx"
odr_hz = 833
fifo_watermark = 16
temperature_batch_hz = 52
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "fixed"
pitch_deg = 3.0
roll_deg = 7.0
errors = "ideal"
[daemon]
recovery_backoff_s = 0.02
recovery_backoff_max_s = 0.2
[outputs.jsonlines]
path = "{tmp / 'soak.jsonl'}"
rate_hz = 0
[outputs.modbus.tcp]
port = {mport}
[outputs.zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{zport}"]
[outputs.canopen]
enabled = true
channel = "{channel}"
node_id = 9
[outputs.j1939]
channel = "{channel}"
"""


FAULTS: list[tuple[str, Any, Any]] = [
    ("nack", lambda f: f.nack(3), lambda f: None),
    ("timeout", lambda f: f.timeout(2), lambda f: None),
    ("cable_cut", lambda f: f.disconnect(), lambda f: f.reconnect()),
    ("shock", lambda f: f.shock((0.0, 3.0, 0.0)), lambda f: f.shock(None)),
    ("temperature", lambda f: f.temperature(-55.0), lambda f: f.temperature(None)),
    ("stuck", lambda f: setattr(f, "stuck", True), lambda f: setattr(f, "stuck", False)),
    ("brownout", lambda f: f.brownout(), lambda f: None),
]


class Clients:
    """A Modbus poller, a zenoh subscriber and a CAN listener: load on every output, and counts."""

    def __init__(self, mport: int, zport: int, channel: str) -> None:
        import can

        sys.path.insert(0, str(REPO))
        from tests.zenoh_procs import open_session

        self.stop = threading.Event()
        self.modbus_ok = self.modbus_err = self.zenoh = self.can = 0
        self._zs = open_session("peer", connect=(f"tcp/127.0.0.1:{zport}",))
        self._sub = self._zs.declare_subscriber("gatewayd/soak/*/tilt", self._on_zenoh)
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._threads = [threading.Thread(target=self._modbus, args=(mport,), daemon=True),
                         threading.Thread(target=self._can, daemon=True)]
        for t in self._threads:
            t.start()

    def _on_zenoh(self, sample: Any) -> None:
        self.zenoh += 1

    def _modbus(self, port: int) -> None:
        from pymodbus.client import ModbusTcpClient

        c = ModbusTcpClient("127.0.0.1", port=port, timeout=1, retries=0)
        while not self.stop.is_set():
            try:
                if not c.connected:
                    c.connect()
                rr = c.read_input_registers(0, count=30, device_id=1)
                if rr.isError():
                    self.modbus_err += 1
                else:
                    self.modbus_ok += 1
            except Exception:
                self.modbus_err += 1
                time.sleep(0.1)
            time.sleep(0.01)
        c.close()

    def _can(self) -> None:
        while not self.stop.is_set():
            if self._bus.recv(0.1) is not None:
                self.can += 1

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=3)
        self._bus.shutdown()
        self._sub.undeclare()
        self._zs.close()


def check_samples(path: Path) -> dict[str, Any]:
    """Sample-counter jumps in the every-sample JSON lines, and whether each is next to an invalid result."""
    prev: dict[str, Any] | None = None
    lines = jumps = unexplained = invalid = 0
    examples = []
    with path.open() as f:
        for line in f:
            d = json.loads(line)
            lines += 1
            invalid += not d["valid"]
            if prev is not None and d["sample_count"] != prev["sample_count"] + 1:
                jumps += 1
                if prev["valid"] and d["valid"]:
                    unexplained += 1
                    if len(examples) < 5:
                        examples.append((prev["sample_count"], d["sample_count"]))
            prev = d
    return {"lines": lines, "invalid_lines": invalid, "counter_jumps": jumps,
            "unexplained_jumps": unexplained, "examples": examples}


async def soak(seconds: float, seed: int = 1, tmp: Path | None = None) -> dict[str, Any]:
    from gatewayd.config.load import loads_config
    from gatewayd.runtime.daemon import Daemon
    from gatewayd.runtime.systemd import Notifier

    own_tmp = None
    if tmp is None:
        own_tmp = tempfile.TemporaryDirectory(prefix="gatewayd-soak-")
        tmp = Path(own_tmp.name)
    rng = random.Random(seed)
    channel = f"soak-{uuid.uuid4().hex[:8]}"
    mport, zport = free_port(), free_port()
    cfg = loads_config(config_text(tmp, channel, mport, zport), "<soak>")
    holder: dict[str, Any] = {}

    def open_bus(settings: Any, clock: Any) -> Any:
        from gatewayd.emulator import make_emulated_bus

        if "bus" not in holder:
            holder["bus"] = make_emulated_bus(settings, clock)
        return holder["bus"]

    d = Daemon(cfg, None, notifier=Notifier(env={}), open_bus=open_bus)
    task = asyncio.create_task(d.run(install_signals=False))
    await asyncio.wait_for(d.ready.wait(), 10.0)
    clients = await asyncio.to_thread(Clients, mport, zport, channel)
    faults = holder["bus"].faults(cfg.sensor.address)
    series: list[dict[str, float]] = []
    injected: dict[str, int] = {}
    t0 = time.monotonic()
    next_fault = t0 + rng.uniform(2, 5)
    next_sample = t0
    try:
        while (now := time.monotonic()) - t0 < seconds:
            if now >= next_sample:
                tasks = asyncio.all_tasks()
                series.append({"t": now - t0, "rss_mb": rss_mb(), "tasks": len(tasks),
                               "threads": threading.active_count(), "samples": d.stats.samples,
                               "task_names": task_names(tasks)})
                next_sample += 1.0
            if now >= next_fault and now - t0 < seconds - 2.0:  # the last 2 s stay clean
                name, inject, clear = rng.choice(FAULTS)
                injected[name] = injected.get(name, 0) + 1
                inject(faults)
                await asyncio.sleep(rng.uniform(0.1, 0.5))
                clear(faults)
                next_fault = time.monotonic() + rng.uniform(2, 5)
            await asyncio.sleep(0.05)
        elapsed = time.monotonic() - t0
        stats = d.stats
        counters = d.status_snapshot().counters
        healthy_at_end = d.fault is None and not d.data_faults
    finally:
        await asyncio.to_thread(clients.close)
        d.request_stop()
        rc = await asyncio.wait_for(task, 10.0)
    samples = check_samples(tmp / "soak.jsonl")
    third = max(1, len(series) // 3)
    first, last = series[:third], series[-third:]
    result = {
        "seconds": elapsed, "odr_hz": 833, "exit_code": rc, "healthy_at_end": healthy_at_end,
        "samples": stats.samples, "samples_per_s": stats.samples / elapsed,
        "dropped_samples": stats.dropped_samples, "faults_injected": injected,
        "faults_by_kind": {k: v for k, v in counters["faults_by_kind"].items() if v},
        "recoveries": stats.recoveries, "output_errors": counters["output_errors"],
        "loop_latency_ms": counters["loop_latency_ms"],
        "rss_mb_first_third": max(s["rss_mb"] for s in first),
        "rss_mb_last_third": max(s["rss_mb"] for s in last),
        "tasks_start": series[0]["tasks"], "tasks_end": series[-1]["tasks"],
        "tasks_max": max(s["tasks"] for s in series),
        "threads_start": series[0]["threads"], "threads_end": series[-1]["threads"],
        # a leak raises the floor; a short-lived task (a reload, a recovery) caught in one sample does not
        "tasks_floor_first_third": min(s["tasks"] for s in first),
        "tasks_floor_last_third": min(s["tasks"] for s in last),
        "tasks_grown": tasks_grown(first, last),
        "threads_floor_first_third": min(s["threads"] for s in first),
        "threads_floor_last_third": min(s["threads"] for s in last),
        "clients": {"modbus_ok": clients.modbus_ok, "modbus_err": clients.modbus_err,
                    "zenoh_samples": clients.zenoh, "can_frames": clients.can},
        "jsonlines": samples, "series": series,
    }
    if own_tmp is not None:
        own_tmp.cleanup()
    return result


def table(r: dict[str, Any]) -> str:
    rows = [
        ("duration", f"{r['seconds']:.1f} s at {r['odr_hz']} Hz"),
        ("samples", f"{r['samples']} ({r['samples_per_s']:.1f}/s), chip-side loss {r['dropped_samples']}"),
        ("faults injected", json.dumps(r["faults_injected"])),
        ("faults counted", json.dumps(r["faults_by_kind"])),
        ("recoveries", str(r["recoveries"])),
        ("RSS", f"{r['rss_mb_first_third']:.1f} MB (first third) -> {r['rss_mb_last_third']:.1f} MB (last)"),
        ("asyncio tasks", f"{r['tasks_start']} -> {r['tasks_end']} (max {r['tasks_max']}), "
                          f"grown: {json.dumps(r['tasks_grown']) if r['tasks_grown'] else 'none'}"),
        ("threads", f"{r['threads_start']} -> {r['threads_end']}"),
        ("loop latency", "last {last:.2f} / mean {mean:.2f} / max {max:.2f} ms".format(
            **r["loop_latency_ms"])),
        ("JSON lines", "{lines} lines, {invalid_lines} invalid, {counter_jumps} counter jumps, "
                       "{unexplained_jumps} outside faults".format(**r["jsonlines"])),
        ("clients", json.dumps(r["clients"])),
        ("output errors", json.dumps(r["output_errors"])),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    r = asyncio.run(soak(args.seconds, args.seed))
    out = REPO / "benchmarks" / "results" / "soak.json"
    out.write_text(json.dumps(r, indent=1) + "\n")
    print(table(r))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
