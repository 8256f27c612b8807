"""The zenoh output's queryables: status, config, calibration and commands, answered on the query
thread; anything that needs the daemon runs on the loop through `Gateway.call_threadsafe`.

`QueryAnswers` is the part of `ZenohOutput` that answers them (its only user).
"""

from __future__ import annotations

import contextlib
import json
import logging
from typing import TYPE_CHECKING, Any

import zenoh

from gatewayd.commands import COMMANDS, CommandError
from gatewayd.config.load import config_to_dict
from gatewayd.outputs.zenoh import codec

if TYPE_CHECKING:
    from gatewayd.commands import Gateway
    from gatewayd.outputs.zenoh.settings import ZenohSettings

log = logging.getLogger("gatewayd.outputs.zenoh")

QUERY_TIMEOUT_S = 5.0  # wall s a query may wait for the loop (a command, a status snapshot)


class QueryAnswers:
    """Answers the queryables (see the module docstring)."""

    settings: ZenohSettings
    gateway: Gateway | None

    # --- queries (query thread) ------------------------------------------------------------------------

    def _query_worker(self) -> None:
        while True:
            q = self._queries.get()
            if q is None:
                return
            with self._inflight_lock:
                self._inflight += 1
            try:
                self._answer(q)
            except Exception as exc:  # a reply to a vanished querier, a bug: logged, the worker goes on
                log.debug("zenoh query %s: %r", q.key_expr, exc)
            finally:
                with self._inflight_lock:
                    self._inflight -= 1
                with contextlib.suppress(Exception):
                    q.drop()  # final: the querier's get() completes now

    def _answer(self, q: zenoh.Query) -> None:
        self.queries += 1
        key = str(q.key_expr)
        if self._stopping.is_set() or self.gateway is None:
            _reply_err(q, "FAILED", "gateway is stopping")
            return
        leaf = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        if leaf == "status":
            self._reply_on_loop(q, self._status_coro())
        elif leaf == "config":
            self._reply_on_loop(q, self._config_coro())
        elif leaf == "calibration":
            self._reply_on_loop(q, self._calibration_coro())
        elif leaf == "alarm":
            body = self._alarm_json
            if body is None:
                _reply_err(q, "UNKNOWN", "no alarm report: no [profiles] alarm or profile is enabled")
            else:
                q.reply(q.key_expr, body, encoding=zenoh.Encoding(codec.JSON_ENCODING))
        elif leaf.startswith("cmd/"):
            self._command(q, leaf[4:])
        else:
            _reply_err(q, "UNKNOWN", f"no such key {key!r}")

    def _reply_on_loop(self, q: zenoh.Query, coro: Any) -> None:
        assert self.gateway is not None
        try:
            payload = self.gateway.call_threadsafe(coro, QUERY_TIMEOUT_S)
        except Exception as exc:
            _reply_err(q, "FAILED", f"{exc!r}")
            return
        q.reply(q.key_expr, payload, encoding=zenoh.Encoding(codec.JSON_ENCODING))

    async def _status_coro(self) -> bytes:
        return codec.dumps(self.status_dict())

    async def _config_coro(self) -> bytes:
        assert self.gateway is not None
        return codec.dumps(config_to_dict(self.gateway.config()))

    async def _calibration_coro(self) -> bytes:
        return codec.dumps(self._status().calibration)

    def _command(self, q: zenoh.Query, name: str) -> None:
        gw = self.gateway
        assert gw is not None
        spec = COMMANDS.get(name)
        if spec is None or "/" in name or "*" in name:
            self.commands_refused += 1
            known = ", ".join(sorted(COMMANDS)) or "none"
            _reply_err(q, "UNKNOWN", f"unknown command {name!r}; known: {known}")
            return
        if spec.writes and not self.settings.commands:
            self.commands_refused += 1
            _reply_err(q, "DENIED", f"command {name}: zenoh commands are disabled "
                       "(outputs.zenoh.commands = false)")
            return
        try:
            args = _query_args(q, spec)
        except ValueError as exc:
            self.commands_refused += 1
            _reply_err(q, "INVALID_VALUE", f"command {name}: {exc}")
            return
        try:
            result = gw.call_threadsafe(gw.command(name, args, source=f"zenoh {q.key_expr}"), QUERY_TIMEOUT_S)
        except CommandError as exc:
            self.commands_refused += 1
            _reply_err(q, exc.kind.name, str(exc), exc.problems)
            return
        except Exception as exc:  # TimeoutError (loop busy), a handler bug
            self.commands_refused += 1
            _reply_err(q, "FAILED", f"command {name}: {exc!r}")
            return
        self.commands_run += 1
        body = {"ok": True, "command": name, "args": args, "result": dict(result or {})}
        q.reply(q.key_expr, codec.dumps(body), encoding=zenoh.Encoding(codec.JSON_ENCODING))


def _query_args(q: zenoh.Query, spec: Any) -> dict[str, Any]:
    """A JSON object payload, else selector parameters (strings converted by the argument's type)."""
    payload = q.payload
    raw = payload.to_bytes() if payload is not None else b""
    if raw.strip():
        try:
            args = json.loads(raw)
        except ValueError as exc:
            raise ValueError(f"payload is not JSON: {exc}") from None
        if not isinstance(args, dict):
            raise ValueError(f"payload must be a JSON object of arguments, got {type(args).__name__}")
        return args
    out: dict[str, Any] = {}
    types = {a.name: a.type for a in spec.args}
    for k, v in dict(q.parameters).items():
        tp = types.get(k)
        if tp is bool:
            if v.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"argument {k} = {v!r}: expected true or false")
            out[k] = v.lower() in ("true", "1")
        elif tp in (int, float):
            try:
                out[k] = tp(v)
            except ValueError:
                raise ValueError(f"argument {k} = {v!r}: expected {tp.__name__}") from None
        else:
            out[k] = v  # str, or unknown: bind_args names it
    return out


def _reply_err(q: zenoh.Query, kind: str, message: str, problems: tuple[str, ...] = ()) -> None:
    body = {"ok": False, "error": kind, "message": message, "problems": list(problems)}
    q.reply_err(codec.dumps(body), encoding=zenoh.Encoding(codec.JSON_ENCODING))
