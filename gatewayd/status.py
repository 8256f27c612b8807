"""`gatewayd status`: ask a running daemon for its status and counters over a local unix socket.

The daemon listens on ``<gateway.state_dir>/status.sock`` (under systemd: /var/lib/gatewayd, which
StateDirectory= creates for the dynamic user). A client connects and reads one JSON document; it
sends nothing, so the socket cannot be used to change anything (changes go through the protocols
and the command layer). The same counters are in `GatewayStatus.counters`, which the status outputs
publish (zenoh status key, Modbus/CANopen objects where their maps carry them).

Counters (``counters`` in the JSON): samples, dropped_samples (lost in the chip before reaching the
daemon), faults and faults_by_kind (every kind in `gatewayd.daemon.FAULT_KINDS`, zeros included),
recoveries, active_data_faults, output_errors / output_dropped / output_published by output,
loop_latency_ms {last, max, mean}, open_attempts, reloads, reloads_refused.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import socket
import sys
from enum import IntFlag
from pathlib import Path
from typing import Any

log = logging.getLogger("gatewayd.status")

SOCKET_NAME = "status.sock"
CLIENT_TIMEOUT_S = 3.0


def socket_path(state_dir: str | os.PathLike[str]) -> Path:
    """Where the daemon of a configuration listens."""
    return Path(state_dir) / SOCKET_NAME


def jsonable(value: Any) -> Any:
    """GatewayStatus / TiltResult / numpy values as plain JSON (NaN and inf as null)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        if hasattr(value, "as_dict"):
            return jsonable(value.as_dict())
        return {f.name: jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, IntFlag):
        return int(value)
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float) or hasattr(value, "__float__"):
        f = float(value)
        return f if math.isfinite(f) else None
    return str(value)


class StatusServer:
    """The daemon's end: every connection gets one JSON snapshot, then EOF."""

    def __init__(self, path: Path, snapshot: Any) -> None:
        self.path = path
        self._snapshot = snapshot  # () -> GatewayStatus
        self._server: asyncio.AbstractServer | None = None
        self.served = 0

    async def start(self) -> None:
        """Listen; an old socket file left by a killed daemon is replaced (a live one is refused)."""
        if self.path.exists() or self.path.is_symlink():
            if _alive(self.path):
                raise OSError(f"{self.path}: another gatewayd is already listening there")
            self.path.unlink()
        self._server = await asyncio.start_unix_server(self._serve, path=str(self.path))
        with contextlib.suppress(OSError):
            os.chmod(self.path, 0o660)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            doc = jsonable(self._snapshot())
            writer.write(json.dumps(doc, separators=(",", ":")).encode() + b"\n")
            await asyncio.wait_for(writer.drain(), CLIENT_TIMEOUT_S)
            self.served += 1
        except Exception as exc:  # a client that hangs up early is its own problem
            log.debug("status client: %r", exc)
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), CLIENT_TIMEOUT_S)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None
        with contextlib.suppress(OSError):
            self.path.unlink()


def _alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def query(path: str | os.PathLike[str], timeout: float = CLIENT_TIMEOUT_S) -> dict[str, Any]:
    """The daemon's status document; OSError naming the socket if nobody answers."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        try:
            s.connect(str(path))
        except OSError as exc:
            raise OSError(exc.errno, f"no gatewayd answers on {path}: {exc.strerror or exc} "
                          "(is it running, with this configuration's gateway.state_dir?)") from None
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
    finally:
        s.close()
    data = b"".join(chunks)
    try:
        return json.loads(data)
    except ValueError as exc:
        raise OSError(f"{path}: not a gatewayd status reply ({exc})") from None


def render(doc: dict[str, Any]) -> str:
    """A human-readable summary of a status document."""
    c = doc.get("counters") or {}
    r = doc.get("last_result") or {}
    lines = [f"gateway {doc.get('gateway_id')}  sensor {doc.get('sensor_id')} ({doc.get('chip')})  "
             f"firmware {doc.get('firmware_version')}  up {doc.get('uptime_s') or 0:.1f} s"]
    state = ("FAULT: " + str(doc["fault"]) if doc.get("fault")
             else ("ready" if doc.get("ready") else "starting"))
    lines.append(f"state    {state}")
    if r:
        flags = ",".join(r.get("flag_names") or []) or "-"
        pitch, roll = r.get("pitch_deg"), r.get("roll_deg")
        numbers = isinstance(pitch, float) and isinstance(roll, float)
        pose = f"pitch {pitch:.3f} roll {roll:.3f} deg" if numbers else "no angle"
        lines.append(f"result   {'valid' if r.get('valid') else 'INVALID'}  {pose}  flags {flags}")
    lines.append(f"samples  {c.get('samples', doc.get('samples'))}  dropped {c.get('dropped_samples', 0)}")
    by_kind = {k: v for k, v in (c.get("faults_by_kind") or {}).items() if v}
    lines.append(f"faults   {c.get('faults', doc.get('faults'))}  "
                 + (" ".join(f"{k}={v}" for k, v in by_kind.items()) or "(none)")
                 + f"  recoveries {c.get('recoveries', 0)}")
    if c.get("active_data_faults"):
        lines.append(f"active   {', '.join(c['active_data_faults'])}")
    lat = c.get("loop_latency_ms") or {}
    if lat:
        lines.append(f"latency  last {lat.get('last') or 0:.2f} ms  max {lat.get('max') or 0:.2f} ms  "
                     f"mean {lat.get('mean') or 0:.2f} ms")
    for name, text in (doc.get("outputs") or {}).items():
        errs = (c.get("output_errors") or {}).get(name, 0)
        lines.append(f"output   {text}  ({errs} errors)")
    return "\n".join(lines)


# --- CLI -------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="config file whose gateway.state_dir names the "
                        "socket (default as for `run`)")
    parser.add_argument("--socket", metavar="PATH", help="the status socket (overrides --config)")
    parser.add_argument("--json", action="store_true", help="print the raw JSON document")


def main(args: argparse.Namespace) -> int:
    if args.socket:
        path = Path(args.socket)
    else:
        from gatewayd.config.load import ConfigError, resolve_config

        try:
            cfg, _ = resolve_config(args.config)
        except ConfigError as exc:
            print(f"gatewayd status: {exc}", file=sys.stderr)
            return 2
        path = socket_path(cfg.gateway.state_dir)
    try:
        doc = query(path)
    except OSError as exc:
        print(f"gatewayd status: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(json.dumps(doc, indent=2) if args.json else render(doc))
    return 0 if doc.get("ready") and not doc.get("fault") else 3
