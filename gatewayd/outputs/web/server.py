"""The web output: the commissioning page, its live event stream, write commands and /metrics (aiohttp).

``publish`` is O(1) and never awaits a browser: it keeps the snapshot, appends one chart point,
observes the age histogram and resolves the "new data" future. Each browser's event stream is its
own aiohttp handler task that wakes on that future, sends at most ``rate_hz`` events a second (the
newest result; the status block once a second) and is dropped when it does not take an event within
``send_timeout_s``. So a slow browser costs its own task only; the daemon's mailbox isolates the
sensor loop from this output as from every other.

Routes: ``/`` and ``/static/*`` (package data, no CDN), ``/api/state`` (everything the page needs at
load), ``/api/events`` (Server-Sent Events), ``POST /api/command/<name>``, ``POST /api/config``,
``POST /api/save`` (the command layer: validated and persisted like every protocol's writes),
``/download/<file>`` (EDS, DBC, Modbus map CSV, effective config) and ``/metrics``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections import deque
from importlib import resources
from typing import Any

from aiohttp import web

from gatewayd.commands import COMMANDS, CommandError, CommandErrorKind
from gatewayd.outputs.base import Output
from gatewayd.outputs.endpoints import endpoints
from gatewayd.outputs.web import payload
from gatewayd.outputs.web.metrics import WebMetrics
from gatewayd.outputs.web.security import load_or_create_token, same_origin, token_ok, token_path
from gatewayd.outputs.web.settings import TOKEN_HEADER, WebSettings, page_url

log = logging.getLogger("gatewayd.outputs.web")

STATIC_FILES = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css"}
KEEPALIVE_S = 15.0  # an SSE comment this often keeps proxies from closing an idle stream
EPISODES_KEPT = 10  # fault episodes the status block lists
STATUS_EVERY_S = 1.0  # the status block (outputs, counters, calibration) at most this often per client
HTTP_STATUS = {CommandErrorKind.INVALID_VALUE: 400, CommandErrorKind.UNKNOWN: 404,
               CommandErrorKind.DENIED: 409, CommandErrorKind.FAILED: 500}
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
       "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'")
DOWNLOADS = {
    "gatewayd.eds": "application/octet-stream",
    "gatewayd-j1939.dbc": "application/octet-stream",
    "modbus-map.csv": "text/csv",
    "gatewayd.toml": "application/toml",
}


class WebOutput(Output):
    """``[outputs.web]``: see the module docstring and docs/web.md."""

    name = "web"

    def __init__(self, settings: WebSettings) -> None:
        super().__init__()
        self.settings = settings
        self.metrics = WebMetrics(self._status)
        self.port = settings.port  # the bound port once started (port = 0 picks one)
        self.url = page_url(settings.host, settings.port)
        self.token: str | None = None
        self.history: deque[tuple[float, float | None, float | None, float | None, bool]] = deque(
            maxlen=math.ceil(settings.history_s * settings.rate_hz) + 1)
        self.version = 0
        self.clients: dict[str, int] = {}  # remote address -> open event streams
        self._next: asyncio.Future[None] | None = None
        self._live_cache: tuple[int, bytes] = (-1, b"")
        self._status_cache: tuple[float, bytes] = (-math.inf, b"")
        self._static: dict[str, bytes] = {}
        self._runner: web.AppRunner | None = None
        self._stopping = False
        self.episodes: deque[dict[str, Any]] = deque(maxlen=EPISODES_KEPT)  # last fault episodes
        self._fault_key = ""

    # --- the Output interface ----------------------------------------------------------------------

    async def start(self) -> None:
        s = self.settings
        self._stopping = False
        self._static = {n: (resources.files(__package__) / "static" / n).read_bytes() for n in STATIC_FILES}
        if s.writes:
            self._load_token()
        app = web.Application(middlewares=[_headers], client_max_size=64 * 1024)
        app.add_routes([
            web.get("/", self._index), web.get("/static/{name}", self._static_file),
            web.get("/api/state", self._state), web.get("/api/events", self._events),
            web.post("/api/command/{name}", self._command), web.post("/api/config", self._config),
            web.post("/api/save", self._save), web.get("/download/{name}", self._download),
        ])
        if s.metrics:
            app.router.add_get("/metrics", self._metrics)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        try:
            await web.TCPSite(runner, s.host, s.port, reuse_address=True).start()
        except BaseException:
            await runner.cleanup()
            raise  # OSError naming the address: the daemon reports it and retries start()
        self._runner = runner
        self.port = int(runner.addresses[0][1]) if runner.addresses else s.port
        self.url = page_url(s.host, self.port)
        self._health.ok = True
        log.info("web: commissioning page at %s (%s)%s", self.url,
                 "writes with the token" if s.writes and self.token else "read-only",
                 f", Prometheus metrics at {self.url}metrics" if s.metrics else "")

    async def publish(self, snapshot: Any) -> None:
        """O(1): keep the newest, one chart point, one histogram observation, wake the streams."""
        self.last_snapshot = snapshot
        r = snapshot.result
        now = time.time()
        self.history.append((now, _f(r.slope_long_deg), _f(r.slope_lat_deg), _f(r.inclination_deg),
                             bool(r.valid)))
        self.version += 1
        created = snapshot.created_monotonic  # set by the daemon's fan-out when it built the push
        if created is None:  # a builder that did not say: the command layer's start + the status' uptime
            started = getattr(self.gateway, "started", None)
            created = None if started is None else started + snapshot.status.uptime_s
        if created is not None:
            self.metrics.observe_age(time.monotonic() - created)
        self._track_fault(snapshot.status, now)
        fut, self._next = self._next, None
        if fut is not None and not fut.done():
            fut.set_result(None)

    def _track_fault(self, st: Any, now: float) -> None:
        """Open or close a fault episode when the status' fault changes (a string compare per push)."""
        c = st.counters or {}
        key = st.fault or ", ".join(c.get("active_data_faults") or ()) or ("stale" if st.stale else "")
        if key == self._fault_key:
            return
        if self.episodes and self.episodes[-1]["until"] is None:
            self.episodes[-1]["until"] = now
        if key:
            kind = c.get("fault_kind") or key.split(",")[0]
            self.episodes.append({"since": now, "until": None, "kind": kind, "reason": key})
        self._fault_key = key

    async def stop(self) -> None:
        self._stopping = True
        fut, self._next = self._next, None
        if fut is not None and not fut.done():
            fut.set_result(None)
        runner, self._runner = self._runner, None
        if runner is not None:
            with contextlib.suppress(Exception):
                await runner.cleanup()

    # --- state -------------------------------------------------------------------------------------

    def _load_token(self) -> None:
        cfg = self.gateway.config() if self.gateway is not None else None
        state_dir = cfg.gateway.state_dir if cfg is not None else "."
        path = token_path(state_dir, self.settings.token_file)
        try:
            self.token, created = load_or_create_token(path)
        except OSError as exc:
            self.token = None
            log.error("web: writes refused: no write token (%s: %s)", path, exc.strerror or exc)
            return
        if created:
            log.warning("web: write token created in %s (mode 0600), shown this once: %s  "
                        "(the page asks for it; scripts send it as %s)", path, self.token, TOKEN_HEADER)
        else:
            log.info("web: write token from %s", path)

    def _status(self) -> Any:
        snap = self.last_snapshot
        if snap is not None:
            return snap.status
        return self.gateway.status() if self.gateway is not None else None

    def _live_bytes(self) -> bytes:
        version, data = self._live_cache
        if version != self.version or not data:
            snap = self.last_snapshot
            doc = payload.live(snap.result if snap else None, snap.status if snap else None, time.time())
            data = payload.sse("live", doc)
            self._live_cache = (self.version, data)
        return data

    def _status_bytes(self) -> bytes:
        t, data = self._status_cache
        now = time.monotonic()
        if now - t >= STATUS_EVERY_S / 2 or not data:
            doc = payload.status_doc(self._status())
            if doc is not None:
                doc["episodes"] = list(self.episodes)
            data = payload.sse("status", doc)
            self._status_cache = (now, data)
        return data

    def _wait_new(self) -> asyncio.Future[None]:
        if self._next is None or self._next.done():
            self._next = asyncio.get_running_loop().create_future()
        return self._next

    # --- pages and data ----------------------------------------------------------------------------

    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(body=self._static["index.html"], content_type="text/html", charset="utf-8")

    async def _static_file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in STATIC_FILES:
            raise web.HTTPNotFound()
        return web.Response(body=self._static[name], content_type=STATIC_FILES[name], charset="utf-8")

    async def _state(self, request: web.Request) -> web.Response:
        snap = self.last_snapshot
        # the status now, not the newest pushed one: a snapshot's status is as old as its result (up
        # to 1/rate_hz, more while this output's mailbox lags), and the page reads this right after a
        # command (a tumble's last step applies a calibration): it must show what the command did
        status = self.gateway.status() if self.gateway is not None else self._status()
        chip = status.chip if status is not None else "iis2iclx"
        s = self.settings
        status_block = payload.status_doc(status)
        if status_block is not None:
            status_block["episodes"] = list(self.episodes)
        doc = {
            "settings": {"writes": s.writes, "token_available": self.token is not None,
                         "token_header": TOKEN_HEADER, "rate_hz": s.rate_hz, "history_s": s.history_s,
                         "metrics": s.metrics},
            "commands": payload.commands_doc(),
            "tumble": payload.tumble_doc(chip),
            "flag_words": payload.FLAG_WORDS,
            "status": status_block,
            "endpoints": endpoints(self.gateway.config()) if self.gateway is not None else {},
            "live": payload.live(snap.result if snap else None, status, time.time()),
            "history": list(self.history),
            "downloads": list(DOWNLOADS),
        }
        return _json(doc)

    async def _events(self, request: web.Request) -> web.StreamResponse:
        s = self.settings
        peer = request.remote or "?"
        full = sum(self.clients.values()) >= s.max_clients
        if full or self.clients.get(peer, 0) >= s.max_clients_per_address:
            self.metrics.refused.inc()
            return web.Response(status=503, text="too many live views open; close one and reload\n",
                                headers={"Retry-After": "5"})
        try:
            hz = min(float(request.query.get("hz", s.rate_hz)), s.rate_hz)
        except ValueError:
            hz = s.rate_hz
        period = 1.0 / max(hz, 0.1)
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store",
                                           "X-Accel-Buffering": "no"})
        self.clients[peer] = self.clients.get(peer, 0) + 1
        self.metrics.clients.inc()
        try:
            await resp.prepare(request)
            await self._send(resp, b"retry: 2000\n\n" + self._status_bytes() + self._live_bytes())
            sent_version, last_sent, last_status = self.version, time.monotonic(), time.monotonic()
            while not self._stopping:
                if self.version == sent_version:
                    try:
                        await asyncio.wait_for(asyncio.shield(self._wait_new()), KEEPALIVE_S)
                    except TimeoutError:
                        await self._send(resp, b": keep-alive\n\n")
                        continue
                    if self._stopping:
                        break
                wait = period - (time.monotonic() - last_sent)
                if wait > 0:
                    await asyncio.sleep(wait)  # the per-client rate limit: newer data coalesces
                chunks = [self._live_bytes()]
                sent_version = self.version
                now = time.monotonic()
                if now - last_status >= STATUS_EVERY_S:
                    chunks.append(self._status_bytes())
                    last_status = now
                await self._send(resp, b"".join(chunks))
                last_sent = now
        except TimeoutError:
            self.metrics.disconnects.inc()
            log.info("web: live view of %s dropped: it took no event within %g s", peer, s.send_timeout_s)
        except (ConnectionError, RuntimeError):
            pass  # the browser went away (tab closed, reload)
        finally:
            self.clients[peer] -= 1
            if not self.clients[peer]:
                del self.clients[peer]
            self.metrics.clients.dec()
        return resp

    async def _send(self, resp: web.StreamResponse, data: bytes) -> None:
        await asyncio.wait_for(resp.write(data), self.settings.send_timeout_s)
        self.metrics.events.inc()

    async def _download(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in DOWNLOADS:
            raise web.HTTPNotFound()
        text = await asyncio.to_thread(self._render_download, name)
        return web.Response(text=text, content_type=DOWNLOADS[name], charset="utf-8",
                            headers={"Content-Disposition": f'attachment; filename="{name}"'})

    def _render_download(self, name: str) -> str:
        if name == "gatewayd.eds":
            from gatewayd.outputs.canopen.eds import generate_eds

            return generate_eds()
        if name == "gatewayd-j1939.dbc":
            from gatewayd.outputs.j1939 import dbc_text

            return dbc_text()
        if name == "modbus-map.csv":
            from gatewayd.outputs.modbus import docs as modbus_docs

            return modbus_docs.render_csv()
        from gatewayd.config.load import dumps_toml

        assert self.gateway is not None
        return ("# gatewayd: the effective configuration (the config file plus protocol writes)\n"
                + dumps_toml(self.gateway.config()))

    async def _metrics(self, request: web.Request) -> web.Response:
        body = await asyncio.to_thread(self.metrics.render)
        return web.Response(body=body, headers={"Content-Type": self.metrics.content_type})

    # --- writes ------------------------------------------------------------------------------------

    def _refuse(self, request: web.Request, needs_token: bool = True) -> web.Response | None:
        """403 unless same-origin, writes on and the token right (in that order); None = allowed."""
        ok, why = same_origin(request.headers, self.settings.allowed_origins)
        if not ok:
            return self._forbidden(why, "cross_origin")
        if not needs_token:
            return None
        if not self.settings.writes:
            return self._forbidden("the page is read-only: set [outputs.web] writes = true", "read_only")
        if not token_ok(self.token, request.headers.get(TOKEN_HEADER)):
            return self._forbidden(f"missing or wrong write token ({TOKEN_HEADER} header; the token is "
                                   f"in {self.settings.token_file} under the state directory)", "token")
        return None

    def _forbidden(self, why: str, result: str) -> web.Response:
        self.metrics.writes.labels(result=result).inc()
        return _json({"ok": False, "error": why, "kind": "FORBIDDEN"}, status=403)

    async def _body(self, request: web.Request) -> dict[str, Any]:
        if not request.can_read_body:
            return {}
        try:
            body = await request.json()
        except (ValueError, UnicodeDecodeError) as exc:
            raise CommandError(CommandErrorKind.INVALID_VALUE,
                               f"request body: expected JSON ({exc})") from None
        if not isinstance(body, dict):
            raise CommandError(CommandErrorKind.INVALID_VALUE, "request body: expected a JSON object")
        return body

    async def _run(self, request: web.Request, needs_token: bool, action: Any) -> web.Response:
        refused = self._refuse(request, needs_token)
        if refused is not None:
            return refused
        assert self.gateway is not None
        try:
            result = await action(await self._body(request))
        except CommandError as exc:
            self.metrics.writes.labels(result="refused").inc()
            return _json({"ok": False, "error": str(exc), "kind": exc.kind.name,
                          "problems": list(exc.problems)}, status=HTTP_STATUS[exc.kind])
        self.metrics.writes.labels(result="ok").inc()
        from gatewayd.outputs.snapshot import jsonable

        return _json({"ok": True, "result": jsonable(result)})

    async def _command(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        spec = COMMANDS.get(name)
        needs_token = spec is None or spec.writes
        return await self._run(request, needs_token,
                               lambda args: self.gateway.command(name, args, source="web"))

    async def _config(self, request: web.Request) -> web.Response:
        async def apply(body: dict[str, Any]) -> Any:
            changes = body.get("changes")
            if not isinstance(changes, dict) or not changes:
                raise CommandError(CommandErrorKind.INVALID_VALUE,
                                   'request body: expected {"changes": {"dotted.key": value, ...}}')
            return {"changed": await self.gateway.set_config(changes, source="web")}

        return await self._run(request, True, apply)

    async def _save(self, request: web.Request) -> web.Response:
        async def save(body: dict[str, Any]) -> Any:
            return {"path": str(await self.gateway.save_parameters(source="web"))}

        return await self._run(request, True, save)


@web.middleware
async def _headers(request: web.Request, handler: Any) -> web.StreamResponse:
    """Security headers on every answer: no framing (clickjacking), no sniffing, same-origin only."""
    resp = await handler(request)
    resp.headers.setdefault("Content-Security-Policy", CSP)
    resp.headers.setdefault("X-Content-Type-Options", "nosniff")
    resp.headers.setdefault("X-Frame-Options", "DENY")
    resp.headers.setdefault("Referrer-Policy", "same-origin")
    if request.path.startswith("/api/"):
        resp.headers.setdefault("Cache-Control", "no-store")
    return resp


def _json(doc: Any, status: int = 200) -> web.Response:
    return web.Response(text=json.dumps(doc, separators=(",", ":"), allow_nan=False), status=status,
                        content_type="application/json")


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None
