"""zenoh output: delivery latency across processes at 100 Hz and 1 kHz, and the CPU the output costs.

The daemon runs as its own process (`gatewayd run`, emulated ISM330DHCX in real time, static tilt,
JSON lines off) publishing on zenoh in peer mode on a free loopback port; this process subscribes
(peer, connected to it; multicast scouting and gossip off). Per case:

- **publish -> delivery**: the gateway stamps each publication with its zenoh HLC time (the
  ``timestamps`` setting, wall clock of the same machine); the subscriber's callback subtracts it
  from its own ``time.time_ns()``. That is zenoh's part: put, loopback TCP, the subscriber's
  runtime thread, into Python.
- **sample -> delivery**: the sensor time ``t`` of each result is mapped to the wall clock by the
  smallest (publication time - t) seen in the run, i.e. the freshest sample of a FIFO batch counts
  as published at once; so this includes the FIFO batching (up to watermark/ODR for the oldest
  sample of a batch) and the pipeline, and is a lower bound by that freshest sample's read delay
  (~1 ms). With ``rate_hz`` below the ODR only one sample per 1/rate interval is published.
- **CPU of the zenoh output**: process CPU (utime+stime from /proc) of the same daemon with zenoh on
  minus with zenoh off, per wall second, in % of one core.

Run: ``python benchmarks/zenoh_latency.py [--seconds N] [--quick]``; writes benchmarks/results/zenoh.json.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# this file is named zenoh.py (the issue says so): keep its own directory off the path, or
# `import zenoh` would import this script instead of the library
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT / "tests"))

import zenoh  # noqa: E402
from zenoh_procs import free_port, open_session  # noqa: E402

CASES = (  # (name, ODR Hz, zenoh rate_hz, watermark)
    ("100 Hz", 104, 100.0, 4),
    ("1 kHz", 1666, 1000.0, 32),
)
TICK = os.sysconf("SC_CLK_TCK")


def write_config(tmp: Path, odr: int, rate: float, watermark: int, port: int, zenoh_on: bool,
                 encoding: str) -> Path:
    text = f"""
[gateway]
id = "bench"
state_dir = "{tmp}"
[sensor]
chip = "ism330dhcx"
odr_hz = {odr}
fifo_watermark = {watermark}
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "fixed"
pitch_deg = 10.0
roll_deg = -20.0
errors = "ideal"
[outputs.jsonlines]
enabled = false
[outputs.zenoh]
enabled = {str(zenoh_on).lower()}
listen = ["tcp/127.0.0.1:{port}"]
rate_hz = {rate}
encoding = "{encoding}"
"""
    p = tmp / f"bench-{odr}-{int(zenoh_on)}-{encoding}.toml"
    p.write_text(text, encoding="utf-8")
    return p


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def wait_ready(log: Path, proc: subprocess.Popen[bytes], timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "ready: first batch" in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise SystemExit(f"daemon exited: {log.read_text()}")
        time.sleep(0.05)
    raise SystemExit(f"daemon not ready: {log.read_text()}")


def run_case(tmp: Path, odr: int, rate: float, watermark: int, seconds: float, zenoh_on: bool,
             encoding: str = "json") -> dict[str, Any]:
    from gatewayd.outputs.zenoh_codec import decode_tilt

    port = free_port()
    cfg = write_config(tmp, odr, rate, watermark, port, zenoh_on, encoding)
    log = tmp / "daemon.log"
    with open(log, "w") as lf:
        proc = subprocess.Popen([sys.executable, "-m", "gatewayd", "run", "--config", str(cfg)],
                                stdout=subprocess.DEVNULL, stderr=lf, cwd=ROOT)
    s = None
    try:
        wait_ready(log, proc)
        got: queue.SimpleQueue[tuple[int, int, bytes]] = queue.SimpleQueue()
        if zenoh_on:
            s = open_session("peer", connect=(f"tcp/127.0.0.1:{port}",))

            def cb(sample: zenoh.Sample) -> None:
                now = time.time_ns()
                ts = sample.timestamp
                got.put((now, ts.get_time_as_ntp64().as_nanos() if ts is not None else 0,
                         sample.payload.to_bytes()))

            s.declare_subscriber("gatewayd/bench/tilt0/tilt", cb)
        time.sleep(1.0)  # start-up and connection out of the window
        while not got.empty():
            got.get()
        c0, w0 = cpu_s(proc.pid), time.monotonic()
        time.sleep(seconds)
        c1, w1 = cpu_s(proc.pid), time.monotonic()
        out: dict[str, Any] = {"cpu_pct": 100 * (c1 - c0) / (w1 - w0), "wall_s": w1 - w0}
        if zenoh_on:
            rows = []
            while not got.empty():
                rows.append(got.get())
            pub_ms = [(r - p) / 1e6 for r, p, _ in rows]
            t = [decode_tilt(b)["t"] for _, _, b in rows]
            offset = min(p / 1e9 - ti for (_, p, _), ti in zip(rows, t, strict=True))
            age_ms = [(r / 1e9 - ti - offset) * 1e3 for (r, _, _), ti in zip(rows, t, strict=True)]
            out.update(received=len(rows), rate_hz=len(rows) / (w1 - w0), payload_bytes=len(rows[0][2]),
                       publish_to_delivery_ms=summary(pub_ms), sample_to_delivery_ms=summary(age_ms))
        return out
    finally:
        if s is not None:
            s.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def summary(xs: list[float]) -> dict[str, float]:
    xs = sorted(xs)
    q = statistics.quantiles(xs, n=100, method="inclusive")
    return {"median": statistics.median(xs), "p99": q[98], "max": xs[-1], "n": len(xs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window per run (default 10)")
    ap.add_argument("--quick", action="store_true", help="3 s windows")
    args = ap.parse_args()
    seconds = 3.0 if args.quick else args.seconds
    results: dict[str, Any] = {"seconds": seconds, "cases": {}}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name, odr, rate, wm in CASES:
            on = run_case(tmp, odr, rate, wm, seconds, True)
            binary = run_case(tmp, odr, rate, wm, seconds, True, "binary")
            off = run_case(tmp, odr, rate, wm, seconds, False)
            results["cases"][name] = {"odr_hz": odr, "rate_hz": rate, "fifo_watermark": wm, "json": on,
                                      "binary": binary, "zenoh_off": off,
                                      "zenoh_cpu_pct_json": on["cpu_pct"] - off["cpu_pct"],
                                      "zenoh_cpu_pct_binary": binary["cpu_pct"] - off["cpu_pct"]}
    out = ROOT / "benchmarks/results/zenoh.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print("| case | payload | received/s | publish->delivery median / p99 / max ms | "
          "sample->delivery median / p99 ms | zenoh output CPU % of a core |")
    print("|---|---|---|---|---|---|")
    for name, c in results["cases"].items():
        for enc in ("json", "binary"):
            r = c[enc]
            p, a = r["publish_to_delivery_ms"], r["sample_to_delivery_ms"]
            print(f"| {name} (ODR {c['odr_hz']}, wm {c['fifo_watermark']}) | {enc} {r['payload_bytes']} B | "
                  f"{r['rate_hz']:.0f} | {p['median']:.3f} / {p['p99']:.3f} / {p['max']:.2f} | "
                  f"{a['median']:.2f} / {a['p99']:.2f} | {c[f'zenoh_cpu_pct_{enc}']:.1f} "
                  f"(daemon {r['cpu_pct']:.1f} vs {c['zenoh_off']['cpu_pct']:.1f} without) |")
    print(f"wrote {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
