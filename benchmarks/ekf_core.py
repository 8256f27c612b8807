"""EKF cost per sample: the Python reference, the compiled core and VQF, at the daemon's batch sizes.

    nice -n 10 python benchmarks/ekf_core.py              # costs + cold/warm start-up, ~2-4 min
    python benchmarks/ekf_core.py --no-startup --samples 4096

Every filter runs the same 416 Hz stream (tilting motion with noise and a gyro bias, ISM330DHCX-like)
cut into batches of 1, 4, 16, 64 and 256 samples, one call per batch as the daemon makes them: gatewayd's
`DynamicTilt.update` with core = "python" (the reference) and core = "compiled" (numba), the compiled
kernel alone (dynamic_core.run_batch: what the TiltBatch around it costs is the difference), VQF's
per-sample `update` (one Python call per sample, the loop in Python) and its `updateBatch` (one call per
batch). Cost = thread CPU time per sample (time.thread_time: other processes on a loaded machine do not
count), best of --repeats run interleaved; the ratios are what to read (absolute figures vary
1.6-3.2x between runs on a shared box). The target (issue 18): compiled per-sample cost at the
daemon's batch <= VQF's per-sample `update`.

Start-up: a fresh interpreter imports gatewayd's filter, builds it and produces its first result, once
with an empty numba cache (cold: compiles) and once with that cache filled (warm), wall time; target
<= 2 s warm. Writes benchmarks/results/ekf_core.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gatewayd.estimators.dynamic import DynamicTilt  # noqa: E402
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings  # noqa: E402
from gatewayd.sensors.base import SampleBatch, SensorInfo  # noqa: E402

ODR = 416.0
BATCHES = (1, 4, 16, 64, 256)
DAEMON_BATCH = 16  # the daemon's default FIFO watermark (issue 18: 4 for fresh data; both reported)
G = 9.81


def info() -> SensorInfo:
    return SensorInfo(chip="ism330dhcx", bus="benchmark", address=0x6B, accel_axes=3, has_gyro=True,
                      odr_hz=ODR, accel_full_scale_g=16.0, accel_sensitivity_g_per_lsb=0.488e-3,
                      gyro_full_scale_dps=4000.0, gyro_sensitivity_dps_per_lsb=0.14)


def stream(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / ODR
    ang = np.radians(25.0) * np.sin(2 * np.pi * 0.2 * t)
    acc = np.stack([np.sin(ang), np.zeros(n), np.cos(ang)], axis=1) + rng.normal(0, 0.002, (n, 3))
    gyr = np.zeros((n, 3))
    gyr[:, 1] = -np.degrees(np.gradient(ang, t)) + 0.5
    gyr += rng.normal(0, 0.07, (n, 3))
    return t, acc, gyr


def costs(n: int, repeats: int) -> dict[str, dict[str, float]]:
    """us of thread CPU per sample, per filter and batch size (best of `repeats`, interleaved)."""
    from vqf import VQF

    from gatewayd.estimators import dynamic_core

    t, acc, gyr = stream(n)
    gyr_rad = np.ascontiguousarray(np.radians(gyr))
    acc_ms2 = np.ascontiguousarray(acc * G)
    names = ("reference", "compiled", "compiled_kernel", "vqf_update", "vqf_updateBatch")
    out: dict[str, dict[str, float]] = {k: {} for k in names}
    for b in BATCHES:
        batches = [SampleBatch(t=t[i:i + b], accel_g=acc[i:i + b], gyro_dps=gyr[i:i + b])
                   for i in range(0, n, b)]

        # each maker builds a fresh filter outside the clock and returns the timed loop
        def tilt(core: str, batches=batches):
            f = DynamicTilt(DynamicTiltSettings(core=core), info())

            def loop() -> None:  # results dropped as they come, as the daemon's fan-out does
                for sb in batches:
                    f.update(sb)
            return loop

        def kernel(batches=batches):
            # dynamic_core.run_batch alone (its 4 output arrays included), no TiltBatch, no checks
            f = DynamicTilt(DynamicTiltSettings(core="compiled"), info())
            st, p = f._core_state, f._params

            def loop() -> None:
                for sb in batches:
                    dynamic_core.run_batch(sb.t, sb.accel_g, sb.gyro_dps, False, 0, st, p)
            return loop

        def vqf_update():
            v = VQF(1.0 / ODR)

            def loop() -> None:
                for i in range(n):
                    v.update(gyr_rad[i], acc_ms2[i])
            return loop

        def vqf_batch(b: int = b):
            v = VQF(1.0 / ODR)

            def loop() -> None:
                for i in range(0, n, b):
                    v.updateBatch(gyr_rad[i:i + b], acc_ms2[i:i + b])
            return loop

        makers = {"reference": lambda: tilt("python"), "compiled": lambda: tilt("compiled"),
                  "compiled_kernel": kernel, "vqf_update": vqf_update, "vqf_updateBatch": vqf_batch}
        best = dict.fromkeys(names, float("inf"))
        for _ in range(repeats):  # interleaved: a burst of load on the machine hits every filter alike
            for name in names:
                timed = makers[name]()
                c0 = time.thread_time()
                timed()
                best[name] = min(best[name], time.thread_time() - c0)
        for name in names:
            out[name][str(b)] = best[name] / n * 1e6
    return out


_STARTUP = r"""
import time, json
t0 = time.perf_counter()
import numpy as np
from gatewayd.estimators.dynamic import DynamicTilt
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings
from gatewayd.sensors.base import SampleBatch, SensorInfo
t1 = time.perf_counter()
info = SensorInfo(chip="ism330dhcx", bus="b", address=0x6B, accel_axes=3, has_gyro=True, odr_hz=416.0,
                  accel_full_scale_g=16.0, accel_sensitivity_g_per_lsb=0.488e-3, gyro_full_scale_dps=4000.0,
                  gyro_sensitivity_dps_per_lsb=0.14)
f = DynamicTilt(DynamicTiltSettings(core="compiled"), info)
t2 = time.perf_counter()
r = f.update(SampleBatch(t=np.arange(16) / 416.0, accel_g=np.tile([0.0, 0.0, 1.0], (16, 1)),
                         gyro_dps=np.zeros((16, 3))))
t3 = time.perf_counter()
assert np.isfinite(r.inclination_deg).all()
import numba
print(json.dumps({"import_s": t1 - t0, "construct_s": t2 - t1, "first_output_s": t3 - t0,
                  "numba": numba.__version__}))
"""


def startup() -> dict[str, dict[str, float]]:
    """Wall time from a fresh interpreter to the first result, cold (empty cache) and warm."""
    res = {}
    with tempfile.TemporaryDirectory(prefix="gatewayd-numba-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold", "warm", "warm_again"):
            w0 = time.perf_counter()
            c0 = os.times()
            p = subprocess.run([sys.executable, "-c", _STARTUP], env=env, cwd=ROOT, capture_output=True,
                               text=True, check=True)
            r = json.loads(p.stdout.strip().splitlines()[-1])
            r["process_s"] = time.perf_counter() - w0  # interpreter start included
            c1 = os.times()  # CPU of the child: steadier than wall time on a loaded machine
            r["process_cpu_s"] = ((c1.children_user - c0.children_user)
                                  + (c1.children_system - c0.children_system))
            res[label] = r
        res["cache_bytes"] = {"total": sum(f.stat().st_size for f in Path(cache).rglob("*") if f.is_file())}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=8192, help="samples per run (default 8192)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-startup", action="store_true", help="skip the cold/warm start-up measurement")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "ekf_core.json")
    a = ap.parse_args(argv)
    DynamicTilt(DynamicTiltSettings(core="compiled"), info())  # compile (or load the cache) before timing
    c = costs(a.samples, a.repeats)
    ratios = {str(b): {"compiled_over_vqf_update": c["compiled"][str(b)] / c["vqf_update"][str(b)],
                       "compiled_over_vqf_updateBatch": c["compiled"][str(b)] / c["vqf_updateBatch"][str(b)],
                       "reference_over_compiled": c["reference"][str(b)] / c["compiled"][str(b)]}
              for b in BATCHES}
    result = {"odr_hz": ODR, "samples": a.samples, "repeats": a.repeats, "unit": "us thread CPU per sample",
              "daemon_batch": DAEMON_BATCH, "costs_us": c, "ratios": ratios,
              "target": {"compiled_at_daemon_batch_le_vqf_update":
                         ratios[str(DAEMON_BATCH)]["compiled_over_vqf_update"] <= 1.0,
                         "compiled_at_batch_4_le_vqf_update": ratios["4"]["compiled_over_vqf_update"] <= 1.0},
              "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                          "machine": platform.machine()}}
    if not a.no_startup:
        result["startup"] = startup()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")

    print(f"us per sample (thread CPU, best of {a.repeats}, {a.samples} samples at {ODR:g} Hz)")
    print(f"{'batch':>6} {'reference':>10} {'compiled':>9} {'kernel':>7} {'vqf upd':>8} {'vqf batch':>9}"
          f" {'comp/vqf upd':>12} {'comp/vqf batch':>14} {'ref/comp':>8}")
    for b in BATCHES:
        k = str(b)
        r = ratios[k]
        print(f"{b:>6} {c['reference'][k]:>10.2f} {c['compiled'][k]:>9.3f} {c['compiled_kernel'][k]:>7.3f}"
              f" {c['vqf_update'][k]:>8.3f}"
              f" {c['vqf_updateBatch'][k]:>9.3f} {r['compiled_over_vqf_update']:>12.2f}"
              f" {r['compiled_over_vqf_updateBatch']:>14.2f} {r['reference_over_compiled']:>8.1f}")
    if "startup" in result:
        for label in ("cold", "warm", "warm_again"):
            s = result["startup"][label]
            print(f"start-up {label:>10}: import {s['import_s']:.2f} s, build {s['construct_s']:.2f} s, "
                  f"first output {s['first_output_s']:.2f} s (process {s['process_s']:.2f} s wall, "
                  f"{s['process_cpu_s']:.2f} s CPU)")
    print(f"written {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
