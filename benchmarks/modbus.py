"""Modbus TCP: requests per second for the core block with 1, 8 and 32 clients, and the age of the value.

One command: ``python benchmarks/modbus.py [--seconds N]``. A server process runs the real daemon
(emulated IIS2ICLX at its maximum ODR, 833 Hz, in real time; FIFO watermark 16) with the Modbus output
and a recorder output that notes, for every sample, its sensor time and when the daemon handed it to
the outputs. This process runs the clients (pymodbus `AsyncModbusTcpClient`, one connection each,
back-to-back requests of input registers 0-103: the whole core incl. the float pairs).

Age of a value = response time - sample time. The sample time is its sensor time mapped onto the wall
clock (CLOCK_MONOTONIC, shared by both processes) by the smallest delay seen between a sample's sensor
time and its hand-off; that makes the age a slight under-estimate by that smallest delay (the driver
read of the newest sample of a batch, well under a millisecond on the emulator). Results go to
benchmarks/results/modbus.json and a table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "modbus.json"
ODR = 833


def config(port: int, state_dir: str) -> str:
    return f"""
[gateway]
state_dir = "{state_dir}"
[sensor]
chip = "iis2iclx"
odr_hz = {ODR}
fifo_watermark = 16
[sensor.emulator]
scenario = "sweep"
errors = "typical"
[outputs.jsonlines]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.modbus.tcp]
port = {port}
"""


def serve(port: int, records_path: str, state_dir: str) -> int:
    """The server process: the daemon with the Modbus output and a recorder, until SIGTERM."""
    from gatewayd.config.load import loads_config
    from gatewayd.outputs.base import Output
    from gatewayd.outputs.modbus.server import ModbusOutput
    from gatewayd.runtime.daemon import Daemon
    from gatewayd.runtime.systemd import Notifier

    records: list[tuple[int, float, float]] = []

    class Recorder(Output):
        async def start(self) -> None: ...

        async def publish(self, result: Any) -> None:
            records.append((result.sample_count, result.t, time.monotonic()))

        async def stop(self) -> None: ...

    cfg = loads_config(config(port, state_dir), "<benchmark>")
    modbus = ModbusOutput(cfg.outputs.modbus)

    async def main() -> int:
        d = Daemon(cfg, None, notifier=Notifier(env={}),
                   outputs=[("modbus", modbus, 0.0), ("recorder", Recorder(), 0.0)])
        return await d.run(install_signals=True)

    rc = asyncio.run(main())
    Path(records_path).write_text(json.dumps({"records": records, "reads": modbus.registers.reads}))
    return rc


async def run_clients(port: int, n: int, seconds: float) -> tuple[list[tuple[int, float]], int]:
    from pymodbus.client import AsyncModbusTcpClient

    responses: list[tuple[int, float]] = []
    errors = 0

    async def one() -> None:
        nonlocal errors
        c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert await c.connect()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rr = await c.read_input_registers(0, count=104, device_id=1)
            t = time.monotonic()
            if rr.isError():
                errors += 1
            else:
                responses.append((rr.registers[3] << 16 | rr.registers[4], t))
        c.close()

    await asyncio.gather(*(one() for _ in range(n)))
    return responses, errors


def wait_port(port: int, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise SystemExit(f"server did not listen on {port}")


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="per client count (default 5)")
    ap.add_argument("--serve", nargs=3, metavar=("PORT", "RECORDS", "STATE_DIR"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        return serve(int(args.serve[0]), args.serve[1], args.serve[2])

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        records_path = os.path.join(tmp, "records.json")
        server = subprocess.Popen([sys.executable, __file__, "--serve", str(port), records_path, tmp])
        runs = []
        try:
            wait_port(port)
            time.sleep(1.0)  # sensor open and settled
            for n in (1, 8, 32):
                responses, errors = asyncio.run(run_clients(port, n, args.seconds))
                runs.append((n, responses, errors))
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(15)
        data = json.loads(Path(records_path).read_text())
    sensor_t = {c: t for c, t, _ in data["records"]}
    offset = min(m - t for _, t, m in data["records"])  # wall = sensor time + offset (smallest delay)
    rows = []
    for n, responses, errors in runs:
        ages_ms = [(t - (sensor_t[c] + offset)) * 1000 for c, t in responses if c in sensor_t]
        rows.append({"clients": n, "seconds": args.seconds, "requests": len(responses), "errors": errors,
                     "requests_per_s": len(responses) / args.seconds,
                     "age_median_ms": statistics.median(ages_ms), "age_p99_ms": pct(ages_ms, 0.99),
                     "age_max_ms": max(ages_ms)})
    out = {"sensor": f"iis2iclx emulated, {ODR} Hz, FIFO watermark 16 ({ODR / 16:.0f} batches/s)",
           "request": "FC 04, input registers 0-103 (the whole core), one TCP connection per client",
           "machine": f"{os.cpu_count()} cores, shared; server and clients in two processes",
           "runs": rows}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"{out['sensor']}; {out['request']}")
    print("| clients | requests/s | errors | age median | age p99 | age max |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['clients']} | {r['requests_per_s']:.0f} | {r['errors']} | {r['age_median_ms']:.1f} ms | "
              f"{r['age_p99_ms']:.1f} ms | {r['age_max_ms']:.1f} ms |")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
