"""Settings of the zenoh output (``[outputs.zenoh]``) and their cross-key checks.

Kept apart from `gatewayd.outputs.zenoh.output` so the schema (and ``gatewayd check-config``) can
declare and validate the table without importing the zenoh library.
"""

from __future__ import annotations

import re
import string
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gatewayd.config.fields import Rule, get_value, setting

PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low",
              "background")
PLACEHOLDERS = ("gateway_id", "sensor_id")
_ENDPOINT = re.compile(r"[a-z][a-z0-9+-]*/\S+")
_CHUNK = re.compile(r"[^*$?#/\s]+")  # a literal key chunk: no wildcards, no selector characters


@dataclass(frozen=True, slots=True)
class ZenohSettings:
    """zenoh: tilt samples, status and calibration under a key prefix; queryables; liveliness.

    Keys (with the default prefix ``gatewayd/<gateway.id>/<sensor.id>``): ``.../tilt`` (every result
    at ``rate_hz``, optionally only on change beyond ``deadband_deg``), ``.../status`` (on change and
    every ``status_interval_s``), ``.../calibration`` (on change); queryables ``.../status``,
    ``.../config``, ``.../calibration`` and ``.../cmd/<command>``; liveliness token ``alive_key``.
    Payload formats: docs/zenoh.md.
    """

    enabled: bool = setting(True, doc="Publish on zenoh.")
    mode: str = setting("peer", doc="zenoh session mode: `peer` (talks to peers it connects to or that "
                        "connect to it), `client` (through a router: the fleet set-up), `router`.",
                        choices=("peer", "client", "router"))
    listen: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), doc="Endpoints this session listens on "
                                      "(zenoh locators such as tcp/127.0.0.1:7447 or tls/0.0.0.0:7447); "
                                      "[] = none (a client needs none).")
    connect: tuple[str, ...] = setting((), doc="Endpoints to connect to (a router, or peers); a client "
                                       "needs at least one.", example='["tcp/192.168.1.10:7447"]')
    multicast_scouting: bool = setting(False, doc="zenoh multicast scouting (UDP 224.0.0.224:7446): finds "
                                       "peers and routers on the LAN without endpoints. Off: only the "
                                       "endpoints above are used.")
    gossip: bool = setting(False, doc="zenoh gossip scouting (peers tell each other the locators they "
                           "know). Off: no locators are learnt beyond the endpoints above.")
    config_file: str = setting("", doc="A zenoh JSON5 config file loaded first (TLS certificates, access "
                               "control, users, transport tuning); the keys of this table (mode, "
                               "endpoints, scouting, timestamps) are applied on top of it.",
                               example="/etc/gatewayd/zenoh.json5")
    timestamps: bool = setting(True, doc="Stamp every publication with the gateway's zenoh time (HLC): "
                               "zenoh storages need it, and subscribers can measure delivery delay.")
    key_prefix: str = setting("gatewayd/{gateway_id}/{sensor_id}", doc="Key prefix of tilt, status, "
                              "calibration and the queryables; {gateway_id} and {sensor_id} are replaced "
                              "by gateway.id and sensor.id.")
    alive_key: str = setting("gatewayd/{gateway_id}/alive", doc="Liveliness token held while the daemon "
                             "runs (a fleet view sees a gateway vanish).")
    encoding: str = setting("json", doc="Tilt payload: `json` (application/json, every angle) or `binary` "
                            "(gatewayd-tilt-v1, 88 bytes little-endian; docs/zenoh.md).",
                            choices=("json", "binary"))
    rate_hz: float = setting(10.0, doc="Tilt results per second of sensor time (the first of each 1/rate "
                             "interval); 0 = every sample.", unit="Hz", min=0.0, max=10000.0)
    deadband_deg: float = setting(0.0, doc="Publish a tilt result only when an angle moved more than this "
                                  "since the last one published (or validity/flags changed, or "
                                  "heartbeat_s passed); 0 = off.", unit="deg", min=0.0, max=90.0)
    heartbeat_s: float = setting(1.0, doc="With a deadband: publish at least this often (sensor time).",
                                 unit="s", min=0.01, max=3600.0)
    status_interval_s: float = setting(5.0, doc="The status key is published on change and at least this "
                                       "often.", unit="s", min=0.1, max=3600.0)
    tilt_priority: str = setting("data_high", doc="zenoh priority of tilt samples.", choices=PRIORITIES)
    tilt_express: bool = setting(True, doc="Send tilt samples at once, not batched (lower latency).")
    tilt_reliable: bool = setting(False, doc="Tilt samples on the reliable channel; false = best effort "
                                  "(a lost sample is superseded by the next).")
    tilt_drop: bool = setting(True, doc="Drop tilt samples when the network is congested instead of "
                              "blocking (status and calibration always block briefly: they must arrive).")
    commands: bool = setting(False, doc="Answer command queryables (.../cmd/zero_set, preset, "
                             "calibration_start, ...): they change the gateway. Off: every command gets an "
                             "error reply.")
    reconnect_s: float = setting(1.0, doc="Wait between attempts to open the session when it fails (a "
                                 "client whose router is not up yet, a port in use).", unit="s",
                                 min=0.05, max=600.0)


# --- checks used by the config rules (`rules` below) ------------------------------------------


def expand_key(template: str, gateway_id: str, sensor_id: str) -> str:
    return template.format(gateway_id=gateway_id, sensor_id=sensor_id)


def key_template_problem(template: str) -> str | None:
    """What was expected, or None: placeholders known, and the expansion a literal key expression."""
    try:
        names = {f for _, f, _, _ in string.Formatter().parse(template) if f is not None}
    except ValueError as exc:
        return f"a key expression with {{gateway_id}}/{{sensor_id}} placeholders ({exc})"
    unknown = sorted(names - set(PLACEHOLDERS))
    if unknown:
        return f"only the placeholders {{gateway_id}} and {{sensor_id}} (not {{{unknown[0]}}})"
    key = expand_key(template, "g", "s")
    if not key or not all(_CHUNK.fullmatch(c) for c in key.split("/")):
        return ("a literal zenoh key expression: chunks separated by single '/', no leading or trailing "
                "'/', no '*', '$', '?', '#' or spaces")
    return None


def endpoints_problem(endpoints: tuple[str, ...]) -> str | None:
    bad = [e for e in endpoints if not _ENDPOINT.fullmatch(e)]
    if bad:
        return f'zenoh locators like "tcp/127.0.0.1:7447" ({bad[0]!r} is not one)'
    return None


def client_problem(s: Any) -> str | None:
    if s.mode != "client" or s.connect:
        return None
    return 'at least one endpoint (e.g. ["tcp/127.0.0.1:7447"], the router) for mode = "client"'


def _zenoh_rule(key: str) -> Callable[[Any], str | None]:
    """[outputs.zenoh]: key templates, endpoints, a client's router."""
    def check(c: Any) -> str | None:
        if key.endswith((".key_prefix", ".alive_key")):
            return key_template_problem(get_value(c, key))
        if key.endswith((".listen", ".connect")):
            return endpoints_problem(get_value(c, key))
        return client_problem(c.outputs.zenoh)
    return check


def rules() -> list[Rule]:
    """Cross-key rules of [outputs.zenoh] (collected by gatewayd.config.rules)."""
    return [
        *(Rule(f"outputs.zenoh.{k}", (), "A literal zenoh key expression; placeholders {gateway_id} and "
               "{sensor_id} only.", _zenoh_rule(f"outputs.zenoh.{k}")) for k in ("key_prefix", "alive_key")),
        *(Rule(f"outputs.zenoh.{k}", (), 'zenoh locators such as "tcp/127.0.0.1:7447".',
               _zenoh_rule(f"outputs.zenoh.{k}")) for k in ("listen", "connect")),
        Rule("outputs.zenoh.connect", ("outputs.zenoh.mode",), 'At least one endpoint (the router) when '
             'mode = "client".', _zenoh_rule("outputs.zenoh.mode")),
    ]
