"""Where each enabled output can be reached, from the configuration alone (no protocol stack imported).

One description of every output's endpoint, used by ``gatewayd check-config`` (the ``endpoints:``
lines and the warnings below them), by ``gatewayd run`` (logged at start) and by the web page's
status (beside each output's state). It needs only the settings objects, so check-config stays fast.

Two things make an enabled output unreachable from the plant, and both are warned about (the config is
still valid: a bench set-up or the embedded default wants exactly that):

- a loopback-only address (127.0.0.0/8, ::1, localhost) for Modbus TCP, the web page or every zenoh
  endpoint: only programs on this machine can connect;
- the python-can ``virtual`` interface for CANopen or J1939: an in-process bus, nothing goes on a wire.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gatewayd.outputs.web.settings import page_url

LOOPBACK_HOSTS = frozenset({"127.0.0.1", "::1", "[::1]", "localhost"})
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::", "[::]"})
CAN_OUTPUTS = ("canopen", "j1939")
_PARITY_LETTER = {"even": "E", "odd": "O", "none": "N"}


@dataclass(frozen=True, slots=True)
class Endpoint:
    """One enabled output: where it is reached, and why nothing off this machine may reach it."""

    output: str
    where: str
    findings: tuple[str, ...] = ()  # 'key = value' of each local-only setting (see local_only_findings)

    def line(self) -> str:
        return f"{self.output} {self.where}"


def is_loopback_host(host: str) -> bool:
    """127.0.0.0/8, ::1 and localhost: reachable from this machine only."""
    host = host.strip().lower()
    return host in LOOPBACK_HOSTS or host.startswith("127.")


def zenoh_host(locator: str) -> str:
    """The host part of a zenoh locator such as ``tcp/127.0.0.1:7447`` or ``tls/[::1]:7447``."""
    address = locator.split("/", 1)[-1].split("#", 1)[0]
    if address.startswith("["):
        return address[: address.index("]") + 1]
    return address.rsplit(":", 1)[0]


def _bitrate(bps: int) -> str:
    return f"{bps / 1000:g} kbit/s"


def _enabled(cfg: Any, name: str) -> Any:
    s = getattr(cfg.outputs, name, None)
    return s if s is not None and getattr(s, "enabled", True) else None


def _modbus(s: Any) -> Endpoint:
    parts, found = [], []
    if s.tcp.enabled:
        parts.append(f"tcp {s.tcp.host or '0.0.0.0'}:{s.tcp.port} unit {s.tcp.unit_id}")
        if is_loopback_host(s.tcp.host):
            found.append(f"outputs.modbus.tcp.host = {s.tcp.host}")
    if s.rtu.enabled:
        frame = f"8{_PARITY_LETTER.get(s.rtu.parity, s.rtu.parity)}{s.rtu.stop_bits}"
        parts.append(f"rtu {s.rtu.port} {s.rtu.baudrate} {frame} unit {s.rtu.unit_id}")
    return Endpoint("modbus", ", ".join(parts) or "no transport enabled", tuple(found))


def _can(name: str, s: Any, who: str) -> Endpoint:
    if s.interface == "virtual":
        return Endpoint(name, f"virtual {s.channel} {who} (in-process bus)",
                        (f"outputs.{name}.interface = virtual",))
    return Endpoint(name, f"{s.interface} {s.channel} {who} {_bitrate(s.bitrate)}")


def _zenoh(s: Any) -> Endpoint:
    parts = [f"listen {loc}" for loc in s.listen] + [f"connect {loc}" for loc in s.connect]
    if s.multicast_scouting:
        parts.append("multicast scouting")
    found = [f"outputs.zenoh.listen = {loc}" for loc in s.listen if is_loopback_host(zenoh_host(loc))]
    reachable = [loc for loc in (*s.listen, *s.connect) if not is_loopback_host(zenoh_host(loc))]
    if not reachable and not s.multicast_scouting:
        found.append("outputs.zenoh: no endpoint off this machine")
    return Endpoint("zenoh", f"{s.mode} " + (", ".join(parts) or "no endpoint"), tuple(found))


def _web(s: Any) -> Endpoint:
    where = page_url(s.host, s.port)
    if s.host in WILDCARD_HOSTS:
        where += " (every interface)"
    if s.port == 0:
        where += " (port 0: a free port, logged at start)"
    found = (f"outputs.web.host = {s.host}",) if is_loopback_host(s.host) else ()
    return Endpoint("web", where, found)


def describe_endpoints(cfg: Any) -> list[Endpoint]:
    """Every enabled output with its endpoint, fieldbuses first, in a fixed order."""
    out: list[Endpoint] = []
    if (s := _enabled(cfg, "modbus")) is not None:
        out.append(_modbus(s))
    if (s := _enabled(cfg, "canopen")) is not None:
        out.append(_can("canopen", s, f"node {s.node_id}"))
    if (s := _enabled(cfg, "j1939")) is not None:
        out.append(_can("j1939", s, f"address {s.source_address}"))
    if (s := _enabled(cfg, "web")) is not None:
        out.append(_web(s))
    if (s := _enabled(cfg, "zenoh")) is not None:
        out.append(_zenoh(s))
    if (s := _enabled(cfg, "jsonlines")) is not None:
        out.append(Endpoint("jsonlines", "stdout" if s.path == "-" else s.path))
    return out


def endpoints(cfg: Any) -> dict[str, str]:
    """Output name -> where it is reached (the web page's status shows it beside each output)."""
    return {e.output: e.where for e in describe_endpoints(cfg)}


def local_only_findings(cfg: Any) -> list[str]:
    """Every enabled output of ``cfg`` that nothing off this machine can reach, as 'key = value'
    (network outputs first, then the CAN buses)."""
    found = [f for e in describe_endpoints(cfg) for f in e.findings]
    return sorted(found, key=lambda f: f.endswith("= virtual"))  # stable: the order within each kind stays


def warnings(cfg: Any) -> list[str]:
    """One sentence per local-only finding (check-config prints them; the config stays valid)."""
    out = []
    for finding in local_only_findings(cfg):
        if finding.endswith("= virtual"):
            out.append(f"{finding}: the in-process python-can bus, nothing goes on a wire "
                       "(socketcan and a channel such as can0 for a real bus)")
        elif finding.endswith("no endpoint off this machine"):
            out.append(f"{finding}: only loopback endpoints and no multicast scouting")
        else:
            out.append(f"{finding}: loopback only, no other machine can connect "
                       "(0.0.0.0 or the address of one interface to serve the network)")
    return out
