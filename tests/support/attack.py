"""Shared parts of the attack tests (tests/runtime/test_attack.py) and benchmarks/attack.py: daemon
configs, a daemon in its own process with its log, and systemd's view of a reload."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tests.helpers import REPO_ROOT
from tests.support.systemd import FakeSystemd

REPO = REPO_ROOT

QUIET = """
[outputs.modbus]
enabled = false
[outputs.zenoh]
enabled = false
[outputs.canopen]
enabled = false
[outputs.j1939]
enabled = false
[outputs.web]
enabled = false
"""


def emulator_config(state: Path, *, chip: str = "iis2iclx", odr: int = 104, speed: float = 4.0,
                    rate_hz: float = 20.0, extra: str = "") -> str:
    return f"""
[gateway]
id = "attack"
state_dir = "{state}"
[sensor]
chip = "{chip}"
odr_hz = {odr}
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "fixed"
pitch_deg = 5.0
errors = "ideal"
speed = {speed}
[daemon]
recovery_backoff_s = 0.05
recovery_backoff_max_s = 0.2
status_interval_s = 0.5
[outputs.jsonlines]
path = "-"
rate_hz = {rate_hz}
{QUIET}
{extra}
"""


def factory_config(state: Path, *, odr: int = 52, rate_hz: float = 52.0,
                   factory: str = "tests.attack_bus:open_bus", extra: str = "") -> str:
    return f"""
[gateway]
id = "attack"
state_dir = "{state}"
[sensor]
chip = "iis2iclx"
odr_hz = {odr}
[sensor.bus]
kind = "factory"
factory = "{factory}"
[daemon]
recovery_backoff_s = 0.05
recovery_backoff_max_s = 0.2
status_interval_s = 0.5
[outputs.jsonlines]
path = "-"
rate_hz = {rate_hz}
{QUIET}
{extra}
"""


class Proc:
    """`python -m gatewayd run --config F`: JSON lines (with arrival time) and log lines, read by threads."""

    def __init__(self, config: Path, env: dict[str, str] | None = None, preexec: Any = None,
                 argv: list[str] | None = None) -> None:
        full_env = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
        cmd = argv or [sys.executable, "-m", "gatewayd", "run", "--config", str(config)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=full_env, cwd=REPO, preexec_fn=preexec)
        self.lines: queue.Queue[tuple[float, dict[str, Any]]] = queue.Queue()
        self.log: list[str] = []
        self._threads = [threading.Thread(target=self._out, daemon=True),
                         threading.Thread(target=self._err, daemon=True)]
        for t in self._threads:
            t.start()

    def _out(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.lines.put((time.monotonic(), json.loads(line)))
            except ValueError:
                self.log.append("stdout: " + line.rstrip())

    def _err(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.log.append(line.rstrip("\n"))

    def text(self) -> str:
        return "\n".join(self.log)

    def wait_log(self, text: str, timeout: float = 10.0, count: int = 1) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hits = [x for x in self.log if text in x]
            if len(hits) >= count:
                return hits[count - 1]
            if self.proc.poll() is not None:
                time.sleep(0.2)
                raise AssertionError(f"exited {self.proc.returncode} before {text!r}; log:\n{self.text()}")
            time.sleep(0.02)
        raise AssertionError(f"no {count} log line(s) with {text!r} in {timeout} s; log:\n{self.text()}")

    def results(self, n: int, timeout: float = 10.0, valid: bool = True
                ) -> list[tuple[float, dict[str, Any]]]:
        out: list[tuple[float, dict[str, Any]]] = []
        deadline = time.monotonic() + timeout
        while len(out) < n:
            try:
                t, d = self.lines.get(timeout=max(deadline - time.monotonic(), 0.001))
            except queue.Empty:
                why = f"{len(out)} of {n} results in {timeout} s; log:\n{self.text()}"
                raise AssertionError(why) from None
            if d["valid"] or not valid:
                out.append((t, d))
        return out

    def drain(self) -> None:
        while not self.lines.empty():
            self.lines.get_nowait()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def hup(self) -> None:
        self.proc.send_signal(signal.SIGHUP)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                return self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for t in self._threads:
            t.join(timeout=2)


def ready_after_reloading(fake: FakeSystemd, timeout: float) -> None:
    """A READY=1 datagram after the RELOADING=1 one (both may come in one receive)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msgs = [m for _, m in fake.messages]
        starts = [i for i, m in enumerate(msgs) if m.startswith("RELOADING=1")]
        if starts and any(m.startswith("READY=1") for m in msgs[starts[0] + 1:]):
            return
        fake.receive(0.2)
    raise AssertionError(f"no READY=1 after RELOADING=1 within {timeout} s: {fake.messages}")


GYRO_SAVES = """
[calibration.gyro]
save_interval_s = 1.0
"""
