"""What protects the Modbus servers from their peers: per-peer log aggregation and the connection caps.

Everything a Modbus peer can trigger at will (a refused write, a bad frame, a refused connection) is
logged through `LogLimiter`: the first event of a kind from a peer is logged at once, the rest of the
window is counted and summarised when the window ends ("57 refused writes from 127.0.0.1 in 10 s").
One client can then cost at most a few log lines per window and kind, however fast it sends.

`ConnectionGate` decides whether a new TCP connection is served: at most ``per_peer`` from one
address, at most ``total`` in all. At the total cap the connection idle the longest is closed for the
newcomer when it has been idle for `EVICT_MIN_IDLE_S` (a flood of idle sockets cannot lock real
clients out); otherwise the newcomer is refused by closing it at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

LOG_WINDOW_S = 10.0  # one summary per kind and peer per window
EVICT_MIN_IDLE_S = 2.0  # at the total cap, a connection idle this long makes room for a new one


@dataclass(slots=True)
class _Window:
    started: float
    count: int = 0  # events after the first, not logged yet
    last: str = ""


class LogLimiter:
    """Rate-limited, aggregated log lines keyed by (kind, peer)."""

    def __init__(self, log: logging.Logger, window_s: float = LOG_WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log = log
        self.window_s = window_s
        self._clock = clock
        self._windows: dict[tuple[str, str], _Window] = {}
        self._task: asyncio.Task[None] | None = None

    def note(self, kind: str, peer: str, message: str, level: int = logging.INFO) -> None:
        """One event: logged now if it is the first of its window, else counted for the summary."""
        key = (kind, peer)
        w = self._windows.get(key)
        now = self._clock()
        if w is not None and now - w.started >= self.window_s:
            self._summarise(key, w)
            w = None
        if w is None:
            self._windows[key] = _Window(now)
            self.log.log(level, "%s: %s", peer, message)
            return
        w.count += 1
        w.last = message

    def flush(self, force: bool = False) -> None:
        """Summarise every window that ended (all of them with ``force``)."""
        now = self._clock()
        for key, w in list(self._windows.items()):
            if force or now - w.started >= self.window_s:
                self._summarise(key, w)

    def _summarise(self, key: tuple[str, str], w: _Window) -> None:
        del self._windows[key]
        if w.count:
            kind, peer = key
            self.log.warning("%d more %s from %s in %g s (last: %s)", w.count, kind, peer, self.window_s,
                             w.last)

    def start(self) -> None:
        """Summaries also when a peer goes quiet (a task on the running loop)."""
        if self._task is None:
            self._task = asyncio.create_task(self._main(), name="modbus-log-limiter")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self.flush(force=True)

    async def _main(self) -> None:
        while True:
            await asyncio.sleep(min(1.0, self.window_s / 4))
            self.flush()


@dataclass(slots=True, eq=False)  # identity: a set of live connections
class Connection:
    """One served TCP connection, as the gate sees it."""

    peer: str
    close: Callable[[], None]
    last_activity: float = field(default_factory=time.monotonic)
    busy: bool = False  # a request is being handled (never evicted or timed out then)

    def idle_s(self, now: float) -> float:
        return 0.0 if self.busy else now - self.last_activity


class ConnectionGate:
    """The connection caps (total, per peer), eviction of the most idle one, and the idle timeout."""

    def __init__(self, total: int, per_peer: int, idle_timeout_s: float, limiter: LogLimiter) -> None:
        self.total = total
        self.per_peer = per_peer
        self.idle_timeout_s = idle_timeout_s
        self.limiter = limiter
        self.connections: set[Connection] = set()
        self.refused = 0
        self.evicted = 0
        self.timed_out = 0
        self._task: asyncio.Task[None] | None = None

    def admit(self, peer: str, close: Callable[[], None]) -> Connection | None:
        """A `Connection` to serve, or None: the caller closes the socket at once."""
        mine = sum(1 for c in self.connections if c.peer == peer)
        if mine >= self.per_peer:
            self.refused += 1
            self.limiter.note("refused connections", peer, f"connection refused: {mine} open from this "
                              f"address (outputs.modbus.tcp.max_connections_per_peer = {self.per_peer})")
            return None
        if len(self.connections) >= self.total:
            now = time.monotonic()
            idlest = max(self.connections, key=lambda c: c.idle_s(now))
            if idlest.idle_s(now) < EVICT_MIN_IDLE_S:
                self.refused += 1
                self.limiter.note("refused connections", peer, f"connection refused: {self.total} open "
                                  "(outputs.modbus.tcp.max_connections), none idle")
                return None
            self.evicted += 1
            self.limiter.note("evicted connections", idlest.peer, f"closed after {idlest.idle_s(now):.0f} s "
                              f"idle to make room (outputs.modbus.tcp.max_connections = {self.total})")
            self.drop(idlest)
            idlest.close()
        conn = Connection(peer, close)
        self.connections.add(conn)
        return conn

    def drop(self, conn: Connection) -> None:
        self.connections.discard(conn)

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._sweep(), name="modbus-idle-sweep")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _sweep(self) -> None:
        while True:
            await asyncio.sleep(min(1.0, self.idle_timeout_s / 4))
            now = time.monotonic()
            for conn in [c for c in self.connections if c.idle_s(now) >= self.idle_timeout_s]:
                self.timed_out += 1
                self.limiter.note("idle connections closed", conn.peer, f"connection closed after "
                                  f"{self.idle_timeout_s:g} s idle (outputs.modbus.tcp.idle_timeout_s)")
                self.drop(conn)
                conn.close()

    def counts(self) -> dict[str, Any]:
        return {"open": len(self.connections), "refused": self.refused, "evicted": self.evicted,
                "timed_out": self.timed_out}


__all__ = ["EVICT_MIN_IDLE_S", "LOG_WINDOW_S", "Connection", "ConnectionGate", "LogLimiter"]
