"""JSON lines: one `TiltResult.as_dict()` object per line, to standard output or appended to a file.

Each line carries two times: ``t``, the sensor time of the result (seconds on the sensor's clock, for
rates and intervals), and ``wall_time``, the UTC wall clock when the line was written, as ISO 8601 with
microseconds and a ``Z`` (``2025-06-02T10:00:00.123456Z``: sorts as text, reads in every log tool and
``jq``'s ``fromdateiso8601`` after trimming the fraction). Which ``flags`` make a result invalid:
docs/flags.md.

The line is written with ``os.write`` on the file descriptor, so it is flushed as soon as it is
written (a reader such as ``jq``, journald or a log shipper sees every line at once) and a line of
less than PIPE_BUF bytes reaches a pipe whole, never interleaved with other writers.

A pipe or socket whose reader stalls (a paused ``less``, a stuck journald) would block a plain write
and with it the event loop. So the line is written directly only when the descriptor is writable
right now; otherwise it is written from a worker thread and ``publish`` awaits that, which the
daemon's latest-value mailbox turns into dropped intermediate results instead of a stalled sensor
loop. A broken pipe or a full disk is reported in `health()`, never raised out of ``publish``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import select
import sys
import threading
import time
from datetime import UTC, datetime

from gatewayd.config.schema import JsonLinesSettings
from gatewayd.estimators.result import TiltResult
from gatewayd.outputs.base import Output, Snapshot

log = logging.getLogger(__name__)


def wall_time_text(unix_s: float) -> str:
    """ISO 8601 UTC with microseconds: ``2025-06-02T10:00:00.123456Z``."""
    return datetime.fromtimestamp(unix_s, tz=UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def encode_line(result: TiltResult, wall_time: float | None = None) -> bytes:
    """The JSON line for one result: compact, NaN already mapped to null by ``as_dict``; ``wall_time``
    (unix seconds, default now) is written beside the sensor time ``t``."""
    body = result.as_dict()
    stamp = wall_time_text(time.time() if wall_time is None else wall_time)
    ordered = {"t": body.pop("t")} if "t" in body else {}
    ordered["wall_time"] = stamp
    ordered.update(body)
    # allow_nan=False turns any non-finite float as_dict missed into an error instead of invalid JSON.
    return (json.dumps(ordered, separators=(",", ":"), allow_nan=False) + "\n").encode()


class JsonLinesOutput(Output):
    """Writes every published result as one JSON line; ``path = "-"`` is standard output."""

    name = "jsonlines"

    def __init__(self, settings: JsonLinesSettings) -> None:
        super().__init__()
        self.settings = settings
        self._fd: int | None = None
        self._own_fd = False  # we opened it (a file), so we close it

    @property
    def target(self) -> str:
        return "stdout" if self.settings.path == "-" else self.settings.path

    async def start(self) -> None:
        if self.settings.path == "-":
            sys.stdout.flush()  # anything printed before goes out first
            self._fd = sys.stdout.fileno()
            self._own_fd = False
        else:
            # Raises OSError naming the file; the daemon reports it and retries start().
            self._fd = os.open(self.settings.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC,
                               0o644)
            self._own_fd = True
        self._health.ok = True

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        result = snapshot.result
        if self._fd is None:
            self._error("not started")
            return
        try:
            line = encode_line(result)
        except (TypeError, ValueError) as exc:  # not JSON-able: a bug upstream, reported, not crashed on
            self._error(f"cannot encode result: {exc}")
            return
        try:
            if self._writable_now():
                _write_all(self._fd, line)
            else:
                await _write_in_thread(self._fd, line)
        except OSError as exc:  # BrokenPipeError, ENOSPC, EIO ...
            self._error(f"write to {self.target} failed: {exc}")
            return
        if not self._health.ok:
            log.info("jsonlines: writing to %s works again", self.target)
        self._health.ok = True

    async def stop(self) -> None:
        if self._fd is not None and self._own_fd:
            with contextlib.suppress(OSError):
                os.close(self._fd)
        self._fd = None

    def _writable_now(self) -> bool:
        """True if a write will not block: always for regular files; pipes, ttys, sockets if there is room."""
        try:
            _, w, _ = select.select([], [self._fd], [], 0)
        except (OSError, ValueError):
            return True  # let the write itself report the error
        return bool(w)

    def _error(self, message: str) -> None:
        h = self._health
        if h.ok:
            log.error("jsonlines: %s (further errors counted in health, not logged)", message)
        h.ok = False
        h.errors += 1
        h.last_error = message


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


async def _write_in_thread(fd: int, data: bytes) -> None:
    """A blocking write in a daemon thread (not an executor: exit must not wait for a reader that stalled)."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()

    def settle(exc: BaseException | None) -> None:
        if not done.done():
            if exc is None:
                done.set_result(None)
            else:
                done.set_exception(exc)

    def work() -> None:
        exc: BaseException | None = None
        try:
            _write_all(fd, data)
        except BaseException as e:  # handed to the awaiting task
            exc = e
        with contextlib.suppress(RuntimeError):  # loop closed meanwhile (shutdown): nobody waits any more
            loop.call_soon_threadsafe(settle, exc)

    threading.Thread(target=work, name="jsonlines-write", daemon=True).start()
    await done
