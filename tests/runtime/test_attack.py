"""The attack findings of issue 21, each from outside the daemon: its own process (`python -m gatewayd
run`), its config and state files, signals, a NOTIFY_SOCKET we read, and a bus factory we switch over
a socket (`tests.attack_bus`). Each test failed on the code before the fix (noted per test).

Bounds: counts and times are generous for a loaded 2-core box; the tight numbers (detection in ms)
are measured by benchmarks/attack.py.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

from tests import attack_bus
from tests.helpers import REPO_ROOT
from tests.support.attack import (
    GYRO_SAVES,
    Proc,
    emulator_config,
    factory_config,
    ready_after_reloading,
)
from tests.support.systemd import FakeSystemd

REPO = REPO_ROOT








@pytest.fixture
def spawn():
    procs: list[Proc] = []

    def start(config: Path, **kw: Any) -> Proc:
        p = Proc(config, **kw)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.kill()


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def check_config(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gatewayd", "check-config", str(path)],
                          capture_output=True, text=True, cwd=REPO, timeout=60,
                          env=dict(os.environ, PYTHONPATH=str(REPO)))


# --- the process dies ------------------------------------------------------------------------------


def test_reload_to_a_sensor_that_does_not_open_keeps_the_old_one(tmp_path: Path, spawn: Any) -> None:
    """Old code: `CRITICAL sensor task crashed: ValueError`, exit 1, for each of these reloads."""
    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
    p = spawn(cfg)
    p.results(3, timeout=20)
    good = cfg.read_text()
    emulator, fixed = 'kind = "emulator"', 'scenario = "fixed"'
    bad_files = {
        # check-config refuses these now (probed: import + resolve, stat)
        "nonexistent": good.replace(emulator, 'kind = "factory"\nfactory = "nonexistent_xyz:open"'),
        "replay": good.replace(fixed, f'scenario = "replay"\nreplay_file = "{tmp_path}/nope.csv"'),
        # resolves and is callable, so check-config accepts it; it returns no bus: refused at open
        "not_a_bus": good.replace(emulator, 'kind = "factory"\nfactory = "os:getcwd"'),
    }
    for n, (name, text) in enumerate(bad_files.items(), start=1):
        write(cfg, text)
        accepted = check_config(cfg).returncode == 0
        assert accepted == (name == "not_a_bus"), (name, check_config(cfg))
        p.drain()
        p.hup()
        p.wait_log("reload refused", timeout=10, count=n)
        p.results(5, timeout=10)  # the old sensor goes on delivering valid results
        assert p.alive(), p.text()
    write(cfg, good)
    assert p.stop() == 0
    assert "CRITICAL" not in p.text() and "Traceback" not in p.text()
    assert "the previous sensor" in p.text()  # the not_a_bus reload, refused at open


@pytest.mark.parametrize("factory", ["os:system", "json:loads"])
def test_factory_needing_arguments_is_a_config_error_not_a_crash(tmp_path: Path, factory: str) -> None:
    """Old code: check-config OK, then `run` crashed at start with a TypeError traceback."""
    cfg = write(tmp_path / "g.toml", factory_config(tmp_path, factory=factory))
    r = check_config(cfg)
    assert r.returncode == 2 and "cannot be called without arguments" in r.stdout + r.stderr, r
    run = subprocess.run([sys.executable, "-m", "gatewayd", "run", "--config", str(cfg)], capture_output=True,
                         text=True, cwd=REPO, timeout=60)
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr


@pytest.mark.parametrize("mode", ["short", "valueerror"])
def test_bus_returning_short_data_or_raising_is_a_sensor_fault(tmp_path: Path, spawn: Any, mode: str) -> None:
    """Old code: IndexError / ValueError out of the driver, `sensor task crashed`, exit 1."""
    sock = str(tmp_path / "bus.sock")
    cfg = write(tmp_path / "g.toml", factory_config(tmp_path))
    p = spawn(cfg, env={"GATEWAYD_ATTACK_SOCK": sock})
    p.results(3, timeout=20)
    for episode in (1, 2):
        attack_bus.send(sock, mode)
        p.wait_log("sensor fault [bus_error]", timeout=10, count=episode)
        attack_bus.send(sock, "ok")
        p.wait_log("sensor recovered", timeout=10, count=episode)
        p.drain()
        p.results(3, timeout=10)
    assert p.stop() == 0 and "CRITICAL" not in p.text()




def test_deep_or_huge_config_reload_is_refused_and_answered_ready(tmp_path: Path, spawn: Any) -> None:
    """Old code: RecursionError traceback; on reload RELOADING=1 without READY=1; a big file parsed on
    the loop."""
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 50_000 + "]" * 50_000 + "\n")
    r = check_config(deep)
    assert r.returncode == 2 and "nested too deeply" in r.stdout + r.stderr and "Traceback" not in r.stderr, r
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    try:
        cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
        good = cfg.read_text()
        p = spawn(cfg, env={"NOTIFY_SOCKET": str(tmp_path / "notify.sock")})
        fake.wait_for("READY=1", timeout=20)
        p.results(3, timeout=20)
        for n, text in enumerate((deep.read_text(), good + "#" * (2 << 20) + "\n"), start=1):
            write(cfg, text)
            fake.messages.clear()
            p.hup()
            ready_after_reloading(fake, timeout=10)  # the reload is over for systemd, refused or not
            p.wait_log("reload refused", timeout=10, count=n)
            p.drain()
            p.results(3, timeout=10)
        assert "at most 1048576 bytes" in p.text() and "nested too deeply" in p.text()
        write(cfg, good)
        assert p.stop() == 0 and "Traceback" not in p.text()
    finally:
        fake.close()


# --- data is lost ----------------------------------------------------------------------------------



def _wait_file(path: Path, timeout: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            time.sleep(0.1)
    raise AssertionError(f"{path} not written within {timeout} s")


def test_imported_calibration_is_not_overwritten_by_the_running_daemon(tmp_path: Path, spawn: Any) -> None:
    """Old code: within save_interval_s the daemon wrote its stale record (method none) over the import."""
    from gatewayd.calibration import store

    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path, chip="ism330dhcx", extra=GYRO_SAVES))
    p = spawn(cfg)
    p.results(3, timeout=20)
    written = _wait_file(tmp_path / "calibration.json", 30)  # the learnt gyro bias, saved by the daemon
    sensor = written["sensor"]
    imported = store.CalibrationRecord(
        store.SensorIdentity(sensor["chip"], sensor["bus"], int(sensor["address"])), method="import",
        quality="GOOD", accel=store.AccelCalibration(bias_g=(0.01, -0.005, 0.0)))
    source = write(tmp_path / "import.json", store.dumps(imported))
    r = subprocess.run([sys.executable, "-m", "gatewayd", "calibrate", "--config", str(cfg), "import",
                        str(source)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r
    p.wait_log("changed on disk", timeout=15)  # the next periodic save found it, wrote nothing
    p.wait_log("calibration loaded", timeout=10)  # ...and the daemon re-read it
    time.sleep(1.5)  # several more save intervals (1 s of sensor time = 0.25 s wall)
    now = json.loads((tmp_path / "calibration.json").read_text())
    assert now["method"] == "import" and now["accel"]["bias_g"] == [0.01, -0.005, 0.0], now
    p.hup()  # SIGHUP re-reads the store too (when it changed): no crash, no "no change" overwrite
    p.wait_log("reloaded", timeout=10)
    assert p.stop() == 0
    assert json.loads((tmp_path / "calibration.json").read_text())["method"] == "import"


def test_failed_calibration_save_is_a_storage_fault_not_a_sensor_fault(tmp_path: Path, spawn: Any) -> None:
    """Disk full during an automatic save. We run as root, where a read-only chmod does not stop
    writes, so the daemon gets RLIMIT_FSIZE = 200 bytes: every file write beyond it fails with EFBIG
    (Python ignores SIGXFSZ), as ENOSPC would; `prlimit` lifts it from outside later.
    Old code: `sensor fault [i2c_nack]`, outputs SENSOR_FAULT, chip re-opened, save lost."""
    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path, chip="ism330dhcx", extra=GYRO_SAVES))

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (200, resource.RLIM_INFINITY))

    p = spawn(cfg, preexec=small_files)
    p.results(3, timeout=20)
    line = p.wait_log("storage fault", timeout=30)
    assert "WARNING" in line and "stays applied" in line, line
    p.drain()
    got = p.results(20, timeout=10, valid=False)
    assert all(d["valid"] for _, d in got), [d["flag_names"] for _, d in got]  # results stay valid
    assert "sensor fault" not in p.text()
    st = subprocess.run([sys.executable, "-m", "gatewayd", "status", "--json", "--config", str(cfg)],
                        capture_output=True, text=True, cwd=REPO, timeout=30)
    counters = json.loads(st.stdout)["counters"]
    assert counters["storage_fault"] and "File too large" in counters["storage_fault"], counters
    assert counters["faults_by_kind"]["storage"] == 1 and counters["faults_by_kind"]["i2c_nack"] == 0
    subprocess.run(["prlimit", f"--pid={p.proc.pid}", "--fsize=unlimited"], check=True, timeout=10)
    p.wait_log("storage fault cleared", timeout=30)  # retried with backoff (1, 2, 4... s)
    assert _wait_file(tmp_path / "calibration.json", 5)["gyro"] is not None
    assert p.stop() == 0


def test_orphan_temp_files_are_removed_at_start(tmp_path: Path, spawn: Any) -> None:
    """Old code: a kill -9 between write and rename left .calibration.json.XXXX.tmp for ever."""
    orphan = tmp_path / ".calibration.json.k9x2ab1q.tmp"
    orphan.write_text('{"half": ')
    old = time.time() - 3600
    os.utime(orphan, (old, old))
    young = tmp_path / ".parameters.toml.abcdefgh.tmp"  # a writer that may be at work right now
    young.write_text("")
    other = tmp_path / "notes.tmp"  # not our naming: never touched
    other.write_text("mine")
    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
    p = spawn(cfg)
    p.wait_log("removed", timeout=20)
    assert not orphan.exists() and young.exists() and other.exists()
    assert p.stop() == 0


# --- silenced or misled ----------------------------------------------------------------------------


def test_ready_and_watchdog_with_the_sensor_absent(tmp_path: Path, spawn: Any) -> None:
    """Old code: no READY=1 while the sensor was absent (a start-timeout loop under systemd) and no
    WATCHDOG=1 during an outage (a restart of every output)."""
    sock = str(tmp_path / "bus.sock")
    fake = FakeSystemd(str(tmp_path / "notify.sock"))
    try:
        cfg = write(tmp_path / "g.toml", factory_config(tmp_path))
        p = spawn(cfg, env={"GATEWAYD_ATTACK_SOCK": sock, "GATEWAYD_ATTACK_MODE": "absent",
                            "NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "400000"})
        _, ready = fake.wait_for("READY=1", timeout=20)
        assert ("STATUS=" in ready and "SENSOR FAULT" in ready) or "waiting" in ready, ready
        fake.messages.clear()
        fake.receive(1.5)
        pings = [m for _, m in fake.messages if m == "WATCHDOG=1"]
        assert len(pings) >= 3, fake.messages  # every 0.2 s: ~7 in 1.5 s
        attack_bus.send(sock, "ok")
        p.results(3, timeout=10)  # the chip appears: valid results, no restart needed
        assert p.stop() == 0
    finally:
        fake.close()


def test_full_scale_changed_behind_the_driver_gives_no_valid_wrong_result(tmp_path: Path, spawn: Any) -> None:
    """Old code: 923 ms of VALID pitch 9.97 deg against a true 5.0 deg (read-back once a second)."""
    sock = str(tmp_path / "bus.sock")
    cfg = write(tmp_path / "g.toml", factory_config(tmp_path, odr=104, rate_hz=104))
    p = spawn(cfg, env={"GATEWAYD_ATTACK_SOCK": sock, "GATEWAYD_ATTACK_ODR": "104"})
    before = p.results(10, timeout=20)
    assert all(abs(d["pitch_deg"] - 5.0) < 0.5 for _, d in before)
    for n in (1, 2, 3):
        p.drain()
        attack_bus.send(sock, "fs")
        p.wait_log("[chip_reset]", timeout=10, count=n)
        p.wait_log("sensor recovered", timeout=10, count=n)
        after = p.results(10, timeout=10)
    wrong = [d for _, d in list(p.lines.queue) + after if d["valid"] and abs(d["pitch_deg"] - 5.0) > 0.5]
    assert wrong == [], wrong[:3]
    assert "CTRL1_XL reads back" in p.text()
    assert p.stop() == 0


def test_silent_chip_is_a_fault_within_the_claim_at_52hz(tmp_path: Path, spawn: Any) -> None:
    """The chip answers but no sample comes (FIFO empty). Old code: stale after read_timeout_s = 0.5 s at
    any ODR. Now: an empty FIFO for 2 sample periods (38 ms at 52 Hz). Bound 150 ms: the 50 ms claim
    plus the pipe and scheduling on a loaded box (benchmarks/attack.py measures it)."""
    sock = str(tmp_path / "bus.sock")
    cfg = write(tmp_path / "g.toml", factory_config(tmp_path, odr=52, rate_hz=52))
    p = spawn(cfg, env={"GATEWAYD_ATTACK_SOCK": sock})
    p.results(5, timeout=20)
    delays = []
    for n in (1, 2, 3):
        p.drain()
        t0 = time.monotonic()
        attack_bus.send(sock, "silent")
        while True:
            t, d = p.lines.get(timeout=5)
            if not d["valid"] and ({"STALE", "SENSOR_FAULT"} & set(d["flag_names"])):
                delays.append(t - t0)
                break
        attack_bus.send(sock, "ok")
        p.wait_log("sensor recovered", timeout=10, count=n)
    assert sorted(delays)[1] < 0.150, delays  # the median of 3
    assert p.stop() == 0


# --- not root (issue 17) ---------------------------------------------------------------------------

NOBODY = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups",
          # only to reach the venv under /root (0700): search/read, never write; access(2) and every
          # write are still checked as nobody
          "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search"]


@pytest.mark.skipif(os.geteuid() != 0, reason="becoming user nobody needs root (setpriv)")
def test_non_root_user_gets_a_per_user_state_dir(tmp_path: Path, spawn: Any,
                                                 request: pytest.FixtureRequest) -> None:
    """Old code: a PermissionError traceback (rollover-events.json) under /var/lib/gatewayd (root,
    0750). The default state dir is not writable for nobody here, configured or not."""
    # under /tmp itself: pytest's tmp_path sits in root-only (0700) directories nobody cannot search
    top = Path(tempfile.mkdtemp(prefix="gatewayd-nobody-", dir="/tmp"))
    request.addfinalizer(lambda: shutil.rmtree(top, ignore_errors=True))
    top.chmod(0o755)
    home = top / "home"
    home.mkdir()
    home.chmod(0o777)
    cfg = top / "g.toml"
    text = emulator_config(tmp_path).replace(f'state_dir = "{tmp_path}"\n', "")
    cfg.write_text(text)
    cfg.chmod(0o644)
    env = {k: v for k, v in os.environ.items() if k != "XDG_STATE_HOME"}
    env.update(HOME=str(home), PYTHONPATH=str(REPO))
    run = [*NOBODY, sys.executable, "-m", "gatewayd", "run", "--config", str(cfg)]
    p = spawn(cfg, argv=run, env={"HOME": str(home)})
    p.results(3, timeout=30)
    line = p.wait_log("using the per-user", timeout=5)
    user_dir = home / ".local" / "state" / "gatewayd"
    assert str(user_dir) in line and "WARNING" in line, line
    st = subprocess.run([*NOBODY, sys.executable, "-m", "gatewayd", "status", "--config", str(cfg)],
                        capture_output=True, text=True, cwd=REPO, timeout=30, env=env)
    assert st.returncode == 0 and "state    ready" in st.stdout, st  # `status` finds the same socket
    assert p.stop() == 0 and "Traceback" not in p.text()
    assert (user_dir / "status.sock").exists() is False  # removed on a clean stop

    # a configured directory that cannot be used: one clear line, exit 2
    cfg.write_text(emulator_config(Path("/var/lib/gatewayd-nobody-cannot/state")))
    r = subprocess.run(run, capture_output=True, text=True, cwd=REPO, timeout=60, env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    errors = [x for x in r.stderr.splitlines() if "ERROR" in x]
    assert len(errors) == 1, r.stderr
    assert "gateway.state_dir = '/var/lib/gatewayd-nobody-cannot/state'" in errors[0], r.stderr


# --- trust: the calibration store is keyed to the part ----------------------------------------------


def test_calibration_of_another_part_at_the_same_place_is_refused(tmp_path: Path, spawn: Any) -> None:
    """The chips have no unique ID register; the factory trim INTERNAL_FREQ_FINE tells parts apart
    (not always: parts share values). A board swapped under the same bus and address used to get the
    old part's calibration (identity = chip, bus, address only)."""
    def config(trim: int) -> str:
        return emulator_config(tmp_path, chip="ism330dhcx", extra=GYRO_SAVES).replace(
            "speed = 4.0", f"speed = 4.0\nfreq_fine = {trim}")

    cfg = write(tmp_path / "g.toml", config(3))
    p = spawn(cfg)
    p.results(3, timeout=20)
    saved = _wait_file(tmp_path / "calibration.json", 30)
    assert saved["sensor"]["freq_fine"] == 3, saved["sensor"]  # the part's trim is in the record
    assert p.stop() == 0
    write(cfg, config(3))
    p = spawn(cfg)  # the same part again: accepted
    p.wait_log("calibration loaded", timeout=20)
    assert p.stop() == 0
    write(cfg, config(-7))  # another part at the same place
    p = spawn(cfg)
    line = p.wait_log("calibration refused", timeout=20)
    assert "another part at the same place" in line and "FREQ_FINE 3" in line, line
    got = p.results(5, timeout=10, valid=False)
    assert all("CALIBRATION_INVALID" in d["flag_names"] for _, d in got)
    time.sleep(1.0)  # several save intervals: the refused record is not overwritten
    assert json.loads((tmp_path / "calibration.json").read_text())["sensor"]["freq_fine"] == 3
    assert p.stop() == 0


def test_busy_status_socket_is_taken_once_it_is_free(tmp_path: Path, spawn: Any) -> None:
    """Two daemons on one state dir (an old one still stopping, a hand-started one beside the service):
    the second retries the status socket and takes it when the first is gone. Old code: never."""
    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
    first = spawn(cfg)
    first.results(2, timeout=20)
    second = spawn(cfg)
    second.wait_log("retrying every", timeout=20)
    assert first.stop() == 0
    second.wait_log("(free again)", timeout=10)
    st = subprocess.run([sys.executable, "-m", "gatewayd", "status", "--config", str(cfg)],
                        capture_output=True, text=True, cwd=REPO, timeout=30)
    assert st.returncode == 0, st
    assert second.stop() == 0


def test_sighup_rereads_the_calibration_store(tmp_path: Path, spawn: Any) -> None:
    """`calibrate import` while the daemon runs, then SIGHUP (as the CLI's docs say). Old code: "no
    change", the import ignored until a restart (and later overwritten)."""
    from gatewayd.calibration import store

    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
    p = spawn(cfg)
    p.results(3, timeout=20)
    before = subprocess.run([sys.executable, "-m", "gatewayd", "status", "--json", "--config", str(cfg)],
                            capture_output=True, text=True, cwd=REPO, timeout=30)
    assert json.loads(before.stdout)["calibration"]["state"] == "uncalibrated", before.stdout
    imported = store.CalibrationRecord(store.SensorIdentity("iis2iclx", "emulator", 0x6A), method="import",
                                       quality="GOOD", accel=store.AccelCalibration(bias_g=(0.01, 0.0, 0.0)))
    source = write(tmp_path / "import.json", store.dumps(imported))
    r = subprocess.run([sys.executable, "-m", "gatewayd", "calibrate", "--config", str(cfg), "import",
                        str(source)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r
    p.hup()
    line = p.wait_log("reloaded", timeout=10)
    assert "calibration store re-read" in line, line
    after = subprocess.run([sys.executable, "-m", "gatewayd", "status", "--json", "--config", str(cfg)],
                           capture_output=True, text=True, cwd=REPO, timeout=30)
    cal = json.loads(after.stdout)["calibration"]
    assert cal["state"] == "calibrated", cal
    assert p.stop() == 0


def test_sighup_storm_on_a_bad_file_logs_one_refusal(tmp_path: Path, spawn: Any) -> None:
    """30 SIGHUPs on the same refused file: one ERROR line (the repeats are summed up later), the
    daemon answers and keeps its data flowing. Old code: one ERROR per signal."""
    cfg = write(tmp_path / "g.toml", emulator_config(tmp_path))
    p = spawn(cfg)
    p.results(3, timeout=20)
    write(cfg, "[sensor]\nodr_hz = 7\n")
    for _ in range(30):
        p.hup()
        time.sleep(0.02)
    time.sleep(1.0)
    p.drain()
    p.results(5, timeout=10)
    assert sum("reload refused" in x for x in p.log) == 1, [x for x in p.log if "refused" in x]
    assert p.alive() and p.stop() == 0
