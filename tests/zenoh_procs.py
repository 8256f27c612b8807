"""Processes and sessions for the zenoh tests: the daemon, a zenoh router, a loopback-only session.

Run as a script it is one of the separate processes the tests start:

- ``python tests/zenoh_procs.py daemon CONFIG`` runs `gatewayd run --config CONFIG` (the named
  commands, zero_set included, are registered by `gatewayd.commands`);
- ``python tests/zenoh_procs.py router PORT`` runs a zenoh router on tcp/127.0.0.1:PORT until killed
  or until its stdin closes.

Every session here has multicast scouting and gossip off and explicit tcp/127.0.0.1 endpoints.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
HERE = Path(__file__).resolve()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_config(mode: str = "peer", listen: tuple[str, ...] = (), connect: tuple[str, ...] = ()) -> Any:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return c


def open_session(mode: str = "peer", listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
                 user: str | None = None, password: str | None = None) -> Any:
    import zenoh

    c = loopback_config(mode, listen, connect)
    if user is not None:
        c.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        c.insert_json5("transport/auth/usrpwd/password", json.dumps(password or ""))
    return zenoh.open(c)


def daemon_toml(tmp: Path, *, gateway_id: str = "gwA", zenoh: Mapping[str, Any], pitch: float = 10.0,
                roll: float = -20.0, odr: int = 104, rate_hz: float = 20.0, jsonlines: str | None = None
                ) -> Path:
    """A config for an emulated IIS2ICLX on a fixed pose ("ideal": noise and quantisation only)."""
    lines = [f'{k} = {json.dumps(v)}' for k, v in {"rate_hz": rate_hz, **zenoh}.items()]
    jl = f'enabled = true\npath = "{jsonlines}"\nrate_hz = 20' if jsonlines else "enabled = false"
    text = f"""
[gateway]
id = "{gateway_id}"
state_dir = "{tmp}"
[sensor]
chip = "iis2iclx"
odr_hz = {odr}
[sensor.bus]
kind = "emulator"
[sensor.emulator]
scenario = "fixed"
pitch_deg = {pitch}
roll_deg = {roll}
errors = "ideal"
seed = 5
[outputs.jsonlines]
{jl}
[outputs.zenoh]
{chr(10).join(lines)}
"""
    path = tmp / f"{gateway_id}.toml"
    path.write_text(text, encoding="utf-8")
    return path


class Proc:
    """A child process with its stderr kept in a file; `kill` (SIGKILL) or `stop` (SIGTERM)."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log_path = log
        self._log = open(log, "w")  # noqa: SIM115 (closed in stop/kill)
        self.proc = subprocess.Popen([sys.executable, str(HERE), *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, stderr=self._log, cwd=ROOT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def log(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def wait_log(self, text: str, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.log():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"process exited ({self.proc.returncode}) before {text!r}:\n"
                                     f"{self.log()}")
            time.sleep(0.02)
        raise AssertionError(f"no {text!r} within {timeout} s:\n{self.log()}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)
        self._log.close()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(5)
        self._log.close()
        return rc


def start_daemon(config: Path, log: Path) -> Proc:
    p = Proc(["daemon", str(config)], log)
    p.wait_log("ready: first batch")
    return p


def start_router(port: int, log: Path, config_file: Path | None = None, users_file: Path | None = None
                 ) -> Proc:
    extra = [str(config_file)] + ([str(users_file)] if users_file else []) if config_file else []
    p = Proc(["router", str(port), *extra], log)
    p.wait_log("router up")
    return p


# --- the child side ------------------------------------------------------------------------------


def _router(port: int, config_file: str | None = None, users_file: str | None = None) -> None:
    """A router on loopback; with ``config_file`` (e.g. config/zenoh/acl.json5) loaded first, its
    endpoints, scouting and (with ``users_file``) user dictionary replaced by loopback test values."""
    import threading

    import zenoh

    if config_file:
        c = zenoh.Config.from_file(config_file)
        c.insert_json5("mode", json.dumps("router"))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        c.insert_json5("connect/endpoints", "[]")
        if users_file:
            c.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(users_file))
        s = zenoh.open(c)
    else:
        s = open_session("router", listen=(f"tcp/127.0.0.1:{port}",))
    print("router up", s.info.zid(), file=sys.stderr, flush=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    s.close()


def main() -> None:
    what = sys.argv[1]
    if what == "router":
        _router(int(sys.argv[2]), *sys.argv[3:5])
    elif what == "daemon":
        from gatewayd.cli import main as cli_main

        sys.exit(cli_main(["run", "--config", sys.argv[2]]))
    else:
        raise SystemExit(f"unknown process kind {what!r}")


if __name__ == "__main__":
    main()
