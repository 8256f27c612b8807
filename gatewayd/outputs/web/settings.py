"""The ``[outputs.web]`` table: the commissioning page, its event stream, its write protection, /metrics.

Kept apart from `gatewayd.outputs.web.server` so the schema (and ``gatewayd check-config``) can declare
and validate the table without importing aiohttp or prometheus_client. The defaults give the embedded
default: the page on http://127.0.0.1:8080/ (loopback only), read-only, 10 updates a second.
"""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.config.fields import setting

TOKEN_HEADER = "X-Gatewayd-Token"  # the header a write carries (the token file's content)


@dataclass(frozen=True, slots=True)
class WebSettings:
    """Commissioning page in the browser (live view, status, commissioning, downloads) and Prometheus
    metrics at /metrics; docs/web.md. Read-only unless ``writes = true``; a write then needs the token
    from ``token_file`` in the X-Gatewayd-Token header and must come from the page's own origin."""

    enabled: bool = setting(True, doc="Serve the commissioning page and /metrics.")
    host: str = setting("127.0.0.1", doc="Address to bind. Loopback by default; to reach the page from "
                        "another machine put it behind a TLS reverse proxy (docs/web.md) rather than "
                        "binding 0.0.0.0 on a plant network.", example="0.0.0.0")
    port: int = setting(8080, doc="TCP port of the page and /metrics; 0 = any free port (the log line "
                        "at start names it).", min=0, max=65535)
    rate_hz: float = setting(10.0, doc="Live view updates per second of sensor time (the results this "
                             "output takes, and the most events a browser is sent per second).",
                             unit="Hz", min=0.1, max=50.0)
    writes: bool = setting(False, doc="Allow commands from the page (zero-set, preset, alarm limits, "
                           "calibration, save). Off: the page is read-only and every write gets 403.")
    token_file: str = setting("web-token", doc="File holding the write token (relative paths are under "
                              "gateway.state_dir); created with mode 0600 and a random token on the first "
                              "start with writes = true, which logs it once.")
    max_clients: int = setting(8, doc="Event streams (browser tabs) served at once; more get 503.",
                               min=1, max=1000)
    max_clients_per_address: int = setting(4, doc="Event streams one client address may hold at once "
                                           "(a reloading tab cannot crowd out the others).",
                                           min=1, max=1000)
    send_timeout_s: float = setting(2.0, doc="A browser that has not taken an event within this long is "
                                    "disconnected (it reconnects by itself); the sensor loop never waits "
                                    "for it.", unit="s", min=0.1, max=60.0)
    history_s: float = setting(60.0, doc="Length of the chart of recent slope values.", unit="s",
                               min=5.0, max=3600.0)
    metrics: bool = setting(True, doc="Serve Prometheus metrics at /metrics (text exposition format).")
    allowed_origins: tuple[str, ...] = setting((), doc="Extra origins allowed to write besides the page's "
                                               "own (scheme://host[:port] of a reverse proxy whose Host "
                                               "header differs).", example='["https://gw1.plant.example"]')


def page_url(host: str, port: int) -> str:
    """The page's address as a browser on this machine opens it (0.0.0.0 is reached via loopback)."""
    shown = "127.0.0.1" if host in ("", "0.0.0.0", "::") else host
    return f"http://[{shown}]:{port}/" if ":" in shown else f"http://{shown}:{port}/"
