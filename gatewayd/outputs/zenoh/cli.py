"""`gatewayd zenoh sub|get|cmd|alive`: look at gateways over zenoh from a shell.

``sub KEY`` prints every sample as one JSON line (binary tilt payloads decoded), ``get KEY`` the
replies of a query (status, config), ``cmd GATEWAY_PREFIX NAME [k=v ...]`` runs a command, ``alive``
lists the liveliness tokens and (with ``--watch``) prints them coming and going. The session is
built like the daemon's: explicit endpoints, multicast scouting and gossip off unless asked for.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import Any

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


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

    settings = ZenohSettings(mode=args.mode, listen=(), connect=tuple(args.connect or ["tcp/127.0.0.1:7447"]),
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


def main(args: argparse.Namespace) -> int:
    try:
        session = _open(args)
    except Exception as exc:
        print(f"gatewayd zenoh: cannot open a session ({', '.join(args.connect) or 'tcp/127.0.0.1:7447'}): "
              f"{exc}", file=sys.stderr)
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
