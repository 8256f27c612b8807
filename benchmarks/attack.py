"""The issue-21 attack table against a real daemon process, bounded and on loopback only.

Each row starts `python -m gatewayd run --config F` (the emulator, or the switchable factory bus of
tests/attack_bus.py), attacks it from outside (config files + SIGHUP, the bus switch, the state
directory, RLIMIT_FSIZE for a full disk) and records what happened and how fast. Nothing here may
kill the daemon, lose a saved record or show a valid wrong angle: the `ok` column says so.

    python benchmarks/attack.py [--quick]

Prints the table and writes benchmarks/results/attack.json. About 2-3 minutes (--quick: ~1).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests import attack_bus  # noqa: E402
from tests.support.attack import GYRO_SAVES, Proc, emulator_config, factory_config  # noqa: E402

RESULTS = REPO / "benchmarks" / "results" / "attack.json"


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gatewayd", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO)))


def _first_invalid_after(p: Proc, t0: float, timeout: float = 5.0) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        t, d = p.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
        if t >= t0 and not d["valid"] and {"STALE", "SENSOR_FAULT"} & set(d["flag_names"]):
            return t - t0
    raise TimeoutError("no invalid result")


def reload_bad_sensor(tmp: Path, quick: bool) -> dict[str, Any]:
    cfg = tmp / "g.toml"
    good = emulator_config(tmp)
    cfg.write_text(good)
    p = Proc(cfg)
    try:
        p.results(3, timeout=30)
        outcome = {}
        for n, (name, spec) in enumerate((("nonexistent_xyz:open", "import"), ("os:getcwd", "open")), 1):
            cfg.write_text(good.replace('kind = "emulator"', f'kind = "factory"\nfactory = "{name}"'))
            t0 = time.monotonic()
            p.hup()
            p.wait_log("reload refused", timeout=10, count=n)
            outcome[name] = {"refused_ms": round((time.monotonic() - t0) * 1e3, 1), "refused_at": spec,
                             "valid_after": len(p.results(5, timeout=10))}
        return {"attack": "SIGHUP to a sensor factory that does not import / returns no bus",
                "outcome": "refused, old sensor kept, alive", "detail": outcome, "ok": p.alive()}
    finally:
        p.stop()
        p.kill()


def factory_needs_args(tmp: Path, quick: bool) -> dict[str, Any]:
    cfg = tmp / "g.toml"
    cfg.write_text(factory_config(tmp, factory="os:system"))
    check = _cli("check-config", str(cfg))
    run = _cli("run", "--config", str(cfg))
    ok = check.returncode == 2 and run.returncode == 2 and "Traceback" not in run.stderr
    return {"attack": "factory = \"os:system\" (needs an argument)", "outcome":
            f"check-config exit {check.returncode}, run exit {run.returncode}, no traceback", "ok": ok}


def bad_bus(tmp: Path, quick: bool, mode: str) -> dict[str, Any]:
    sock = str(tmp / f"bus-{mode}.sock")
    cfg = tmp / "g.toml"
    cfg.write_text(factory_config(tmp))
    p = Proc(cfg, env={"GATEWAYD_ATTACK_SOCK": sock})
    try:
        p.results(3, timeout=30)
        p.drain()
        t0 = time.monotonic()
        attack_bus.send(sock, mode)
        detect = _first_invalid_after(p, t0)
        attack_bus.send(sock, "ok")
        t1 = time.monotonic()
        p.wait_log("sensor recovered", timeout=10)
        return {"attack": f"bus {mode} ({'3 bytes short' if mode == 'short' else 'ValueError'})",
                "outcome": f"sensor fault [bus_error] in {detect * 1e3:.0f} ms, recovered in "
                           f"{(time.monotonic() - t1) * 1e3:.0f} ms", "detect_ms": round(detect * 1e3, 1),
                "ok": p.alive()}
    finally:
        p.stop()
        p.kill()


def bad_config_reloads(tmp: Path, quick: bool) -> dict[str, Any]:
    from tests.support.attack import ready_after_reloading
    from tests.support.systemd import FakeSystemd

    fake = FakeSystemd(str(tmp / "notify.sock"))
    cfg = tmp / "g.toml"
    good = emulator_config(tmp)
    cfg.write_text(good)
    p = Proc(cfg, env={"NOTIFY_SOCKET": str(tmp / "notify.sock")})
    try:
        fake.wait_for("READY=1", timeout=30)
        p.results(3, timeout=30)
        detail = {}
        for n, (name, text) in enumerate((("nested 50000 deep", "a = " + "[" * 50_000 + "]" * 50_000 + "\n"),
                                          ("2 MiB", good + "#" * (2 << 20) + "\n")), 1):
            cfg.write_text(text)
            fake.messages.clear()
            t0 = time.monotonic()
            p.hup()
            ready_after_reloading(fake, timeout=10)
            p.wait_log("reload refused", timeout=10, count=n)
            refused_ms = round((time.monotonic() - t0) * 1e3, 1)
            time.sleep(0.3)
            arrivals = [t for t, _ in list(p.lines.queue) if t >= t0 - 0.3]
            p.drain()
            gap = max((b - a for a, b in itertools.pairwise(arrivals)), default=float("nan"))
            # JSON lines at 20 Hz of sensor time (80/s wall at speed 4): a parse on the loop would
            # show as a gap of its duration
            detail[name] = {"refused_ms": refused_ms, "ready_after_reloading": True,
                            "max_result_gap_ms": round(gap * 1e3, 1)}
        storm_t0 = time.monotonic()
        cfg.write_text(good)
        for _ in range(20 if quick else 50):
            p.hup()
            time.sleep(0.01)
        p.results(5, timeout=10)
        detail["SIGHUP storm"] = {"signals": 20 if quick else 50, "alive": p.alive(),
                                  "s": round(time.monotonic() - storm_t0, 2)}
        return {"attack": "SIGHUP with a deeply nested / 2 MiB config, then a SIGHUP storm",
                "outcome": "refused, READY=1 after every RELOADING=1, data flowing", "detail": detail,
                "ok": p.alive()}
    finally:
        p.stop()
        p.kill()
        fake.close()


def import_then_save(tmp: Path, quick: bool) -> dict[str, Any]:
    from gatewayd.calibration import store

    cfg = tmp / "g.toml"
    cfg.write_text(emulator_config(tmp, chip="ism330dhcx", extra=GYRO_SAVES))
    p = Proc(cfg)
    try:
        p.results(3, timeout=30)
        path = tmp / "calibration.json"
        deadline = time.monotonic() + 30
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        s = json.loads(path.read_text())["sensor"]
        ident = store.SensorIdentity(s["chip"], s["bus"], int(s["address"]))
        rec = store.CalibrationRecord(ident, method="import",
                                      quality="GOOD", accel=store.AccelCalibration(bias_g=(0.01, 0.0, 0.0)))
        src = tmp / "import.json"
        src.write_text(store.dumps(rec))
        _cli("calibrate", "--config", str(cfg), "import", str(src))
        time.sleep(2.0)  # 8 save intervals of the running daemon
        kept = json.loads(path.read_text())["method"] == "import"
        return {"attack": "`calibrate import` while the daemon saves its gyro model every 0.25 s",
                "outcome": "import kept, re-read by the daemon" if kept else "IMPORT OVERWRITTEN", "ok": kept}
    finally:
        p.stop()
        p.kill()


def disk_full(tmp: Path, quick: bool) -> dict[str, Any]:
    cfg = tmp / "g.toml"
    cfg.write_text(emulator_config(tmp, chip="ism330dhcx", extra=GYRO_SAVES))

    def small() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200, resource.RLIM_INFINITY))

    p = Proc(cfg, preexec=small)
    try:
        p.results(3, timeout=30)
        p.wait_log("storage fault", timeout=30)
        p.drain()
        got = p.results(20, timeout=10, valid=False)
        valid = all(d["valid"] for _, d in got)
        subprocess.run(["prlimit", f"--pid={p.proc.pid}", "--fsize=unlimited"], check=True, timeout=10)
        t0 = time.monotonic()
        p.wait_log("storage fault cleared", timeout=30)
        return {"attack": "disk full during an automatic calibration save (RLIMIT_FSIZE, EFBIG)",
                "outcome": f"storage fault (WARNING), results valid: {valid}, "
                           f"saved {time.monotonic() - t0:.1f} s "
                           "after the space came back", "ok": valid and "sensor fault" not in p.text()}
    finally:
        p.stop()
        p.kill()


def full_scale_change(tmp: Path, quick: bool) -> dict[str, Any]:
    sock = str(tmp / "fs.sock")
    cfg = tmp / "g.toml"
    cfg.write_text(factory_config(tmp, odr=104, rate_hz=104))
    p = Proc(cfg, env={"GATEWAYD_ATTACK_SOCK": sock, "GATEWAYD_ATTACK_ODR": "104"})
    try:
        p.results(10, timeout=30)
        wrong = 0
        delays = []
        for n in range(1, 4 if quick else 6):
            p.drain()
            t0 = time.monotonic()
            attack_bus.send(sock, "fs")
            delays.append(_first_invalid_after(p, t0))
            p.wait_log("sensor recovered", timeout=10, count=n)
            wrong += sum(1 for _, d in p.results(10, timeout=10, valid=False)
                         if d["valid"] and abs(d["pitch_deg"] - 5.0) > 0.5)
        return {"attack": "CTRL1_XL full scale changed behind the driver (104 Hz)",
                "outcome": f"flagged in {statistics.median(delays) * 1e3:.0f} ms (median), {wrong} valid "
                           "wrong "
                           "results", "detect_ms": [round(d * 1e3, 1) for d in delays], "ok": wrong == 0}
    finally:
        p.stop()
        p.kill()


def detection_by_odr(tmp: Path, quick: bool) -> dict[str, Any]:
    rows = {}
    odrs = (52, 833) if quick else (12.5, 26, 52, 104, 208, 416, 833)
    worst = 0.0
    held = True
    for odr in odrs:
        for mode in ("silent", "absent"):
            sock = str(tmp / f"d-{odr}-{mode}.sock")
            cfg = tmp / f"d{odr}.toml"
            cfg.write_text(factory_config(tmp, odr=odr, rate_hz=odr))  # type: ignore[arg-type]
            p = Proc(cfg, env={"GATEWAYD_ATTACK_SOCK": sock, "GATEWAYD_ATTACK_ODR": str(odr)})
            try:
                p.results(3, timeout=30)
                delays = []
                for n in range(1, 4):
                    p.drain()
                    t0 = time.monotonic()
                    attack_bus.send(sock, mode)
                    delays.append(_first_invalid_after(p, t0))
                    attack_bus.send(sock, "ok")
                    p.wait_log("sensor recovered", timeout=15, count=n)
                med = statistics.median(delays) * 1e3
                # a NACK is seen at the next read (<= 20 ms apart at every ODR); a chip that stays
                # silent can only be told from a slow one after 2 sample periods (160 ms at 12.5 Hz)
                bound = 50.0 if mode == "absent" else max(50.0, 2e3 / odr + 25.0)
                held = held and med < bound
                worst = max(worst, med) if mode == "absent" else worst
                rows[f"{odr:g} Hz {mode}"] = {"median_ms": round(med, 1), "bound_ms": round(bound, 1)}
            finally:
                p.stop()
                p.kill()
    return {"attack": "silent chip (empty FIFO) and NACK at every ODR: fault seen on the outputs",
            "outcome": f"NACK median <= {worst:.0f} ms at every ODR (claim 50 ms); silent chip within "
                       "max(50 ms, 2 sample periods)", "detail": rows, "ok": held}


def orphans(tmp: Path, quick: bool) -> dict[str, Any]:
    orphan = tmp / ".calibration.json.k9x2ab1q.tmp"
    orphan.write_text("{")
    old = time.time() - 3600
    os.utime(orphan, (old, old))
    cfg = tmp / "g.toml"
    cfg.write_text(emulator_config(tmp))
    p = Proc(cfg)
    try:
        p.wait_log("removed", timeout=30)
        return {"attack": "orphan temp file of a kill -9 during a save", "outcome": "removed at start",
                "ok": not orphan.exists()}
    finally:
        p.stop()
        p.kill()


ATTACKS: list[Callable[[Path, bool], dict[str, Any]]] = [
    reload_bad_sensor, factory_needs_args,
    lambda t, q: bad_bus(t, q, "short"), lambda t, q: bad_bus(t, q, "valueerror"),
    bad_config_reloads, import_then_save, disk_full, full_scale_change, detection_by_odr, orphans,
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and ODRs")
    args = ap.parse_args()
    rows = []
    for attack in ATTACKS:
        with tempfile.TemporaryDirectory(prefix="gatewayd-attack-") as d:
            t0 = time.monotonic()
            try:
                row = attack(Path(d), args.quick)
            except Exception as exc:  # a failed row is reported, the table goes on
                row = {"attack": getattr(attack, "__name__", "attack"), "outcome": f"FAILED: {exc!r}"[:300],
                       "ok": False}
            row["seconds"] = round(time.monotonic() - t0, 1)
            rows.append(row)
            print(f"{'ok ' if row['ok'] else 'BAD'}  {row['attack']:<78} -> {row['outcome']}", flush=True)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    doc = {"machine": platform.machine(), "python": platform.python_version(), "load": os.getloadavg()[0],
           "quick": args.quick, "rows": rows}
    RESULTS.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"{sum(r['ok'] for r in rows)}/{len(rows)} held; {RESULTS.relative_to(REPO)}")
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
