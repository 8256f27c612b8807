"""Where each enabled output can be reached, from the configuration alone (no protocol stack imported).

The page's status lists it beside each output's state; `gatewayd check-config` can print the same
lines (it only needs the settings objects, so it stays fast).
"""

from __future__ import annotations

from typing import Any

from gatewayd.outputs.web.settings import page_url


def endpoints(cfg: Any) -> dict[str, str]:
    """Where each enabled output can be reached, from the config (what `check-config` could list too)."""
    o = cfg.outputs
    out: dict[str, str] = {}

    def on(name: str) -> Any:
        s = getattr(o, name, None)
        return s if s is not None and getattr(s, "enabled", True) else None

    if (s := on("jsonlines")) is not None:
        out["jsonlines"] = "stdout" if s.path == "-" else s.path
    if (s := on("modbus")) is not None:
        parts = [f"tcp {s.tcp.host}:{s.tcp.port} unit {s.tcp.unit_id}"] if s.tcp.enabled else []
        if s.rtu.enabled:
            parts.append(f"rtu {s.rtu.port} {s.rtu.baudrate} unit {s.rtu.unit_id}")
        out["modbus"] = ", ".join(parts) or "no transport"
    if (s := on("zenoh")) is not None:
        out["zenoh"] = f"{s.mode} " + ", ".join((*s.listen, *(f"-> {c}" for c in s.connect)))
    if (s := on("canopen")) is not None:
        out["canopen"] = f"{s.interface} {s.channel} node {s.node_id}"
    if (s := on("j1939")) is not None:
        out["j1939"] = f"{s.interface} {s.channel} address {s.source_address}"
    if (s := on("web")) is not None:
        out["web"] = page_url(s.host, s.port)
    return out
