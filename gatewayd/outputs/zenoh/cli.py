"""`gatewayd zenoh sub|get|cmd|alive`: look at gateways over zenoh from a shell.

``sub KEY`` prints every sample as one JSON line (binary tilt payloads decoded), ``get KEY`` the
replies of a query (status, config), ``cmd GATEWAY_PREFIX NAME [k=v ...]`` runs a command, ``alive``
lists the liveliness tokens and (with ``--watch``) prints them coming and going. The session is
built like the daemon's: explicit endpoints, multicast scouting and gossip off unless asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import threading
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
# zenoh's errors end with the Rust source line that raised them (" at /root/.cargo/.../lib.rs:1507."):
# of no use to the user, and it makes one problem two screens wide
_RUST_LOCATION = re.compile(r"\s*\bat \S+\.rs:\d+\.?")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to (repeatable; default tcp/127.0.0.1:7447)")
    p.add_argument("--mode", choices=("peer", "client"), default="client",
                   help="session mode (default client)")
    p.add_argument("--multicast-scouting", action="store_true", help="also scout by multicast (LAN)")
    p.add_argument("--config-file", default="", help="a zenoh JSON5 config (TLS, credentials) loaded first")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for replies (get, cmd, alive)")
    sub = p.add_subparsers(dest="zenoh_command", required=True)
    s = sub.add_parser("sub", help="print samples as JSON lines")
    s.add_argument("key", nargs="?", default="gatewayd/*/*/tilt")
    s.add_argument("-n", "--count", type=int, default=0, help="stop after N samples (0 = until Ctrl-C)")
    g = sub.add_parser("get", help="query a key (e.g. gatewayd/gw1/tilt0/status or .../config)")
    g.add_argument("key")
    c = sub.add_parser("cmd", help="run a command: PREFIX NAME [arg=value ...]")
    c.add_argument("prefix", help="the gateway's key prefix, e.g. gatewayd/gw1/tilt0")
    c.add_argument("name", help="zero_set, preset, calibration_start, ...")
    c.add_argument("args", nargs="*", metavar="ARG=VALUE",
                   help="arguments (values parsed as JSON, else text)")
    a = sub.add_parser("alive", help="list live gateways")
    a.add_argument("key", nargs="?", default="gatewayd/*/alive")
    a.add_argument("--watch", action="store_true", help="keep printing gateways appearing and vanishing")


def _open(args: argparse.Namespace) -> Any:
    import zenoh

    from gatewayd.outputs.zenoh.session import session_config
    from gatewayd.outputs.zenoh.settings import ZenohSettings

    settings = ZenohSettings(mode=args.mode, listen=(), connect=tuple(args.connect or [DEFAULT_CONNECT]),
                             multicast_scouting=args.multicast_scouting, config_file=args.config_file,
                             timestamps=False)
    return zenoh.open(session_config(settings))


def _decode(payload: bytes) -> Any:
    from gatewayd.outputs.zenoh.codec import decode_tilt

    try:
        return decode_tilt(payload)
    except ValueError:
        return payload.decode("utf-8", "replace")


def _print(obj: Any) -> None:
    print(json.dumps(obj, separators=(",", ":")), flush=True)


def without_rust_location(text: str) -> str:
    """zenoh's message without the Rust source paths it carries."""
    return _RUST_LOCATION.sub("", text).strip()


def one_line(text: str) -> str:
    """A zenoh message on one line: a JSON5 parse error (a pest report: ``--> L:C``, the source line,
    ``= expected ...``) becomes ``at line L:C: expected ...``."""
    text = without_rust_location(text)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if len(lines) <= 1:
        return text
    where = re.search(r"-->\s*(\d+:\d+)", text)
    said = [ln.lstrip("=").strip() for ln in lines if ln.startswith("=")]
    head = lines[0].split("-->")[0].strip().rstrip(":")
    return f"{head}: not valid JSON5" + (f" at line:column {where.group(1)}" if where else "") + \
        (f": {'; '.join(said)}" if said else "")


def arguments_problem(args: argparse.Namespace) -> str | None:
    """Bad input found before a session is opened (exit 2): the options, named, and what they take."""
    from gatewayd.outputs.zenoh.settings import endpoints_problem

    if args.connect:
        problem = endpoints_problem(tuple(args.connect))
        if problem is not None:
            return f"--connect: expected {problem}"
    if args.config_file:
        p = Path(args.config_file)
        if not p.is_file():
            why = "is a directory" if p.is_dir() else \
                ("is not a regular file" if p.exists() else "no such file")
            return f"--config-file {p}: {why} (expected a zenoh JSON5 config file)"
        if not os.access(p, os.R_OK):
            return f"--config-file {p}: permission denied (expected a readable zenoh JSON5 config file)"
    if not args.timeout > 0:
        return f"--timeout {args.timeout:g}: expected a positive number of seconds"
    return None


def main(args: argparse.Namespace) -> int:
    problem = arguments_problem(args)
    if problem is not None:
        print(f"gatewayd zenoh: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        from gatewayd.outputs.zenoh.session import ZenohConfigError  # imports zenoh
    except ImportError as exc:
        print(f"gatewayd zenoh: the zenoh Python package (eclipse-zenoh) is not installed ({exc})",
              file=sys.stderr)
        return EXIT_FAILURE
    try:
        session = _open(args)
    except ZenohConfigError as exc:  # a config file zenoh does not accept (its JSON5): bad input
        message = one_line(str(exc)).replace("outputs.zenoh.config_file = ", "--config-file ")
        print(f"gatewayd zenoh: {message}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # nobody to connect to, a port in use: a runtime failure
        print(f"gatewayd zenoh: cannot open a session ({', '.join(args.connect) or DEFAULT_CONNECT}): "
              f"{one_line(str(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    try:
        return _run(session, args)
    finally:
        session.close()


def _run(session: Any, args: argparse.Namespace) -> int:
    import zenoh

    what = args.zenoh_command
    if what == "sub":
        done = threading.Event()
        n = [0]

        def cb(sample: Any) -> None:
            if done.is_set():
                return
            _print({"key": str(sample.key_expr), "value": _decode(sample.payload.to_bytes())})
            n[0] += 1
            if args.count and n[0] >= args.count:
                done.set()

        session.declare_subscriber(args.key, cb)
        done.wait()
        return EXIT_OK
    if what in ("get", "cmd"):
        if what == "get":
            key, payload = args.key, None
        else:
            key = f"{args.prefix.rstrip('/')}/cmd/{args.name}"
            kv = {}
            for item in args.args:
                k, sep, v = item.partition("=")
                if not sep:
                    print(f"gatewayd zenoh cmd: {item!r}: expected ARG=VALUE", file=sys.stderr)
                    return EXIT_USAGE
                try:
                    kv[k] = json.loads(v)
                except ValueError:
                    kv[k] = v
            payload = json.dumps(kv)
        rc = EXIT_FAILURE
        for r in session.get(key, payload=payload, timeout=args.timeout):
            if r.ok is not None:
                _print({"key": str(r.ok.key_expr), "value": _decode(r.ok.payload.to_bytes())})
                rc = EXIT_OK
            else:
                _print({"error": _decode(r.err.payload.to_bytes())})
        if rc != EXIT_OK:
            print(f"gatewayd zenoh {what}: no successful reply for {key}", file=sys.stderr)
        return rc
    # alive
    for r in session.liveliness().get(args.key, timeout=args.timeout):
        if r.ok is not None:
            _print({"alive": str(r.ok.key_expr)})
    if args.watch:
        def cb(sample: Any) -> None:
            _print({"alive" if sample.kind == zenoh.SampleKind.PUT else "gone": str(sample.key_expr)})

        session.liveliness().declare_subscriber(args.key, cb)
        threading.Event().wait()
    return EXIT_OK
