"""Logging: one line per event to stderr, with journald priorities under systemd; aggregation of
repeated lines an outside peer can trigger (`LogAggregator`, `FloodFilter`)."""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                    logging.CRITICAL: 2}


class _JournalFormatter(logging.Formatter):
    """``<priority>`` prefixes that journald turns into the entry's level (no timestamps: it adds them)."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return f"<{prio}>" + super().format(record).replace("\n", "\n" + f"<{prio}>")


def setup_logging(level: str) -> None:
    """One line per event to stderr: journald priorities under systemd, timestamps in a terminal.
    Repeated lines of the libraries (pymodbus logs an ERROR per malformed frame a peer sends) are
    aggregated per 10 s (`FloodFilter` on the handler, for loggers outside ``gatewayd``; our own
    floods use `LogAggregator` where they happen)."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.addFilter(FloodFilter(foreign_only=True))
        if os.environ.get("JOURNAL_STREAM"):
            handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
        else:
            handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(handler)
    set_log_level(level)


def set_log_level(level: str) -> None:
    logging.getLogger("gatewayd").setLevel(level.upper())


class LogAggregator:
    """Rate-limited, aggregated log lines for events an unauthenticated peer can trigger at will
    (refused writes, malformed frames): the first of a kind is logged at once, the repeats within
    ``window_s`` are counted and reported in one line when the window is over ("N more ... in 10 s").

    ``key`` groups the events (e.g. ``("refused write", peer)``); the message of the first one is
    logged as is. Thread-safe; the summary is written by the next event after the window or by
    `flush` (call it from a periodic task so a flood that stops is still summed up).
    """

    def __init__(self, logger: logging.Logger, window_s: float = 10.0, max_keys: int = 256) -> None:
        self.logger = logger
        self.window_s = window_s
        self.max_keys = max_keys  # a peer inventing keys cannot grow the table without bound
        self._open: dict[Any, list[Any]] = {}  # key -> [window start, repeats, level, first message]
        self._lock = threading.Lock()
        self.suppressed = 0  # repeats not logged one by one, since start

    def log(self, level: int, key: Any, msg: str, *args: Any, clock: Callable[[], float] = time.monotonic
            ) -> bool:
        """Log ``msg % args`` unless the same key was logged within the window; True if it was logged."""
        now = clock()
        with self._lock:
            summaries = self._expired(now)
            entry = self._open.get(key)
            if entry is not None:
                entry[1] += 1
                self.suppressed += 1
                logged = False
            else:
                if len(self._open) >= self.max_keys:
                    key = ("(other keys)",)
                    entry = self._open.get(key)
                    if entry is not None:
                        entry[1] += 1
                        self.suppressed += 1
                        return False
                self._open[key] = [now, 0, level, msg % args if args else msg]
                logged = True
        for s_level, text in summaries:
            self.logger.log(s_level, "%s", text)
        if logged:
            self.logger.log(level, msg, *args)
        return logged

    def flush(self, clock: Callable[[], float] = time.monotonic) -> None:
        """Write the summaries of windows that are over."""
        with self._lock:
            summaries = self._expired(clock())
        for level, text in summaries:
            self.logger.log(level, "%s", text)

    def _expired(self, now: float) -> list[tuple[int, str]]:
        out = []
        for key in [k for k, e in self._open.items() if now - e[0] >= self.window_s]:
            start, repeats, level, first = self._open.pop(key)
            if repeats:
                text = f"{repeats} more like this in {now - start:.0f} s (not logged one by one): {first}"
                out.append((level, text))
        return out


class FloodFilter(logging.Filter):
    """A `logging.Filter` for a library's logger that logs one line per bad packet (pymodbus logs an
    ERROR per malformed MBAP header): identical message templates are aggregated by `LogAggregator`.
    Install with ``logging.getLogger("pymodbus").addFilter(FloodFilter())``."""

    def __init__(self, window_s: float = 10.0, foreign_only: bool = False) -> None:
        super().__init__()
        self._seen = LogAggregator(logging.getLogger("gatewayd.flood"), window_s)
        self.foreign_only = foreign_only  # on a handler: leave gatewayd's own records alone

    def filter(self, record: logging.LogRecord) -> bool:
        if self.foreign_only and (record.name == "gatewayd" or record.name.startswith("gatewayd.")):
            return True
        key = (record.name, record.levelno, str(record.msg))
        with self._seen._lock:
            summaries = self._seen._expired(time.monotonic())
            entry = self._seen._open.get(key)
            if entry is None and len(self._seen._open) < self._seen.max_keys:
                self._seen._open[key] = [time.monotonic(), 0, record.levelno, record.getMessage()]
                passed = True
            else:
                if entry is not None:
                    entry[1] += 1
                self._seen.suppressed += 1
                passed = False
        for level, text in summaries:
            self._seen.logger.log(level, "%s", text)
        return passed
