"""Throughput of FIFO decode + static tilt, and the daemon's CPU share at 833 Hz in real time.

    python benchmarks/pipeline.py [--seconds 20] [--quick]

Writes benchmarks/results/pipeline.json and prints a table.

1. **Decode + tilt throughput.** An emulated IIS2ICLX at 833 Hz on a `ManualClock`: the clock jumps
   by one burst (300 samples, 0.36 s, below the 416-word FIFO), the real driver reads and decodes
   the burst (`read_batch`), the real `Pipeline` computes static tilt. Wall time is measured with
   ``perf_counter``; the emulator's own time inside the bus (`EmulatedBus.busy_s`: generating the
   samples, serving the FIFO bytes) is subtracted, since on hardware that is the chip's and the
   kernel's job. Target >= 200,000 samples/s.
2. **Daemon CPU share.** The real `Daemon` in this process, IIS2ICLX at 833 Hz on the emulator at
   speed 1 (real time), watermark 16, JSON lines to /dev/null, for ``--seconds``. Share =
   (process CPU time - emulator busy time) / wall time, in % of one core. Target < 5 %. Run once
   with the default output rate (10 Hz) and once writing every sample (833 lines/s).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "pipeline.json"
THROUGHPUT_TARGET = 200_000.0  # samples/s
CPU_TARGET_PCT = 5.0  # % of one core
ODR_HZ = 833.0


def sensor_settings(speed: float = 1.0, watermark: int = 16) -> Any:
    from gatewayd.config.schema import EmulatorSettings, SensorSettings

    return SensorSettings(chip="iis2iclx", odr_hz=ODR_HZ, accel_full_scale_g=2.0, fifo_watermark=watermark,
                          emulator=EmulatorSettings(scenario="fixed", pitch_deg=10.0, roll_deg=-20.0,
                                                    errors="ideal", speed=speed))


def bench_throughput(bursts: int, burst_samples: int = 300) -> dict[str, Any]:
    from gatewayd.config.schema import Config
    from gatewayd.emulator import make_emulated_bus
    from gatewayd.pipeline import Pipeline
    from gatewayd.sensors.clock import ManualClock
    from gatewayd.sensors.open import make_driver

    settings = sensor_settings()
    config = dataclasses.replace(Config(), sensor=settings)
    clock = ManualClock()
    bus = make_emulated_bus(settings, clock)
    driver = make_driver(settings, bus, clock)
    info = driver.open()
    pipeline = Pipeline(config, info)
    # settle (LPF, estimator start-up) outside the measurement
    for _ in range(3):
        clock.advance(burst_samples / ODR_HZ)
        pipeline.update(driver.read_batch())

    samples = 0
    valid = 0
    busy0 = bus.busy_s
    decode_s = tilt_s = 0.0
    for _ in range(bursts):
        clock.advance(burst_samples / ODR_HZ)
        t0 = time.perf_counter()
        batch = driver.read_batch()
        t1 = time.perf_counter()
        tb = pipeline.update(batch)
        t2 = time.perf_counter()
        decode_s += t1 - t0
        tilt_s += t2 - t1
        samples += len(batch)
        valid += int(tb.valid.sum())
    emulator_s = bus.busy_s - busy0
    driver_s = decode_s - emulator_s
    total_s = driver_s + tilt_s
    return {
        "samples": samples,
        "valid_fraction": valid / samples,
        "burst_samples": burst_samples,
        "emulator_s": emulator_s,
        "driver_decode_s": driver_s,
        "pipeline_s": tilt_s,
        "samples_per_s": samples / total_s,
        "decode_samples_per_s": samples / driver_s,
        "pipeline_samples_per_s": samples / tilt_s,
        "with_emulator_samples_per_s": samples / (total_s + emulator_s),
        "target_samples_per_s": THROUGHPUT_TARGET,
        "meets_target": samples / total_s >= THROUGHPUT_TARGET,
    }


class _KeepBus:
    """open_bus hook that remembers the emulated bus, to read its busy_s."""

    def __init__(self) -> None:
        self.buses: list[Any] = []

    def __call__(self, settings: Any, clock: Any) -> Any:
        from gatewayd.emulator import make_emulated_bus

        bus = make_emulated_bus(settings, clock)
        self.buses.append(bus)
        return bus

    @property
    def busy_s(self) -> float:
        return sum(b.busy_s for b in self.buses)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _outputs(which: str, rate_hz: float) -> Any:
    """``jsonlines``: JSON lines alone (the foundation's target); ``all``: every output of the embedded
    default (Modbus TCP, zenoh, CANopen, J1939 on a virtual channel) on free loopback ports."""
    from gatewayd.config.load import apply_overrides
    from gatewayd.config.schema import Config, JsonLinesSettings
    from gatewayd.outputs import REGISTRY

    jsonlines = JsonLinesSettings(path=os.devnull, rate_hz=rate_hz)
    outputs = dataclasses.replace(Config().outputs, jsonlines=jsonlines)
    if which == "jsonlines":
        return dataclasses.replace(outputs, **{n: dataclasses.replace(getattr(outputs, n), enabled=False)
                                               for n in REGISTRY if n != "jsonlines"})
    cfg = apply_overrides(dataclasses.replace(Config(), outputs=outputs), {
        "outputs.modbus.tcp.port": _free_port(),
        "outputs.zenoh.listen": [f"tcp/127.0.0.1:{_free_port()}"],
        "outputs.canopen.channel": f"bench-{os.getpid()}", "outputs.j1939.channel": f"bench-{os.getpid()}",
    }, source="benchmark")
    return cfg.outputs


async def _run_daemon(seconds: float, rate_hz: float, watermark: int, which: str = "jsonlines"
                      ) -> dict[str, Any]:
    from gatewayd.config.schema import Config
    from gatewayd.daemon import Daemon
    from gatewayd.systemd import Notifier

    config = dataclasses.replace(
        Config(), sensor=sensor_settings(speed=1.0, watermark=watermark), outputs=_outputs(which, rate_hz))
    keep = _KeepBus()
    daemon = Daemon(config, None, notifier=Notifier(env={}), open_bus=keep)
    task = asyncio.create_task(daemon.run(install_signals=False))
    await asyncio.wait_for(daemon.ready.wait(), 10.0)
    await asyncio.sleep(1.0)  # start-up (imports, first batches) is not the steady state
    cpu0, wall0, busy0, n0 = time.process_time(), time.perf_counter(), keep.busy_s, daemon.stats.samples
    pub0 = sum(r.output.health().published for r in daemon.runners)
    await asyncio.sleep(seconds)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    busy, samples = keep.busy_s - busy0, daemon.stats.samples - n0
    published = sum(r.output.health().published for r in daemon.runners) - pub0
    batches = daemon.stats.batches
    daemon.request_stop()
    rc = await asyncio.wait_for(task, 10.0)
    daemon_cpu = cpu - busy
    return {
        "outputs": [r.name for r in daemon.runners],
        "rate_hz": rate_hz,
        "fifo_watermark": watermark,
        "wall_s": wall,
        "process_cpu_s": cpu,
        "emulator_busy_s": busy,
        "daemon_cpu_s": daemon_cpu,
        "process_cpu_pct": 100 * cpu / wall,
        "emulator_cpu_pct": 100 * busy / wall,
        "daemon_cpu_pct": 100 * daemon_cpu / wall,
        "samples_per_s": samples / wall,
        "lines_per_s": published / wall,
        "batches_total": batches,
        "daemon_cpu_us_per_sample": 1e6 * daemon_cpu / max(samples, 1),
        "faults": daemon.stats.faults,
        "exit_code": rc,
        "target_pct": CPU_TARGET_PCT,
        "meets_target": 100 * daemon_cpu / wall < CPU_TARGET_PCT,
    }


def bench_cpu(seconds: float, rate_hz: float, watermark: int = 16, which: str = "jsonlines"
              ) -> dict[str, Any]:
    import logging

    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    return asyncio.run(_run_daemon(seconds, rate_hz, watermark, which))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="CPU-share run length (default 20 s)")
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test, numbers less stable)")
    args = ap.parse_args(argv)
    seconds = 3.0 if args.quick else args.seconds

    thr = bench_throughput(bursts=30 if args.quick else 300)
    cpu_default = bench_cpu(seconds, rate_hz=10.0)
    cpu_every = bench_cpu(seconds / 2, rate_hz=0.0)
    cpu_all = bench_cpu(seconds / 2, rate_hz=10.0, which="all")
    out = {
        "benchmark": "pipeline",
        "python": sys.version.split()[0],
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpus": os.cpu_count(),
        "throughput": thr,
        "cpu_share": {"jsonlines_10hz": cpu_default, "jsonlines_every_sample": cpu_every,
                      "all_default_outputs": cpu_all},
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")

    print(f"FIFO decode + static tilt, IIS2ICLX {ODR_HZ:g} Hz, bursts of {thr['burst_samples']} samples")
    print(f"  driver decode   {thr['decode_samples_per_s']:>12,.0f} samples/s")
    print(f"  pipeline        {thr['pipeline_samples_per_s']:>12,.0f} samples/s")
    print(f"  decode + tilt   {thr['samples_per_s']:>12,.0f} samples/s   target >= {THROUGHPUT_TARGET:,.0f}  "
          f"{'OK' if thr['meets_target'] else 'MISSED'}"
          f"  ({thr['samples_per_s'] / THROUGHPUT_TARGET:.1f}x target)")
    print(f"  incl. emulator  {thr['with_emulator_samples_per_s']:>12,.0f} samples/s   "
          "(emulator not counted above)")
    print()
    print(f"Daemon CPU share, IIS2ICLX {ODR_HZ:g} Hz in real time, watermark 16, % of one core")
    print(f"  {'outputs':<22} {'wall s':>6} {'process':>8} {'emulator':>9} {'daemon':>7} {'us/sample':>9} "
          f"{'samples/s':>9} {'lines/s':>7}")
    for name, r in (("jsonlines 10 Hz", cpu_default), ("jsonlines every sample", cpu_every),
                    ("all default outputs", cpu_all)):
        share = r["daemon_cpu_pct"] / CPU_TARGET_PCT
        verdict = ("OK" if r["meets_target"] else "MISSED") + f" ({share:.2f} of budget)"
        if name == "all default outputs":
            verdict = f"(reported; {share:.2f} of the JSON-lines budget)"
        print(f"  {name:<22} {r['wall_s']:>6.1f} {r['process_cpu_pct']:>7.2f}% "
              f"{r['emulator_cpu_pct']:>8.2f}% {r['daemon_cpu_pct']:>6.2f}% "
              f"{r['daemon_cpu_us_per_sample']:>9.1f} {r['samples_per_s']:>9.1f} {r['lines_per_s']:>7.1f}  "
              f"target < {CPU_TARGET_PCT:g}%: {verdict}")
    print(f"\nwritten {RESULTS.relative_to(HERE.parent)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
