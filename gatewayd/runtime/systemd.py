"""sd_notify(3) without dependencies: READY, STATUS, RELOADING, STOPPING and the watchdog.

The protocol is one datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named by ``NOTIFY_SOCKET``
(a path, or ``@name`` for the abstract namespace). It is small enough that a hand-written sender is
safer than a dependency: ``sdnotify`` (unmaintained since 2017) connects in its constructor, swallows
every error and ignores ``WATCHDOG_USEC``/``WATCHDOG_PID``, which the daemon needs to pace its pings.

Without ``NOTIFY_SOCKET`` (run from a shell, a test, a container without systemd) every call is a
silent no-op, so the daemon calls the notifier unconditionally. Sending never blocks and never raises:
a service manager that stopped listening must not take the sensor loop down with it.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping

log = logging.getLogger(__name__)


def _socket_address(value: str) -> str | bytes | None:
    """The sendto() address for a NOTIFY_SOCKET value, or None if it is not an AF_UNIX socket we can use."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()  # abstract namespace
    if value.startswith("/"):
        return value
    return None  # e.g. "vsock:..." (systemd >= 253 for VMs): not supported here


def _parse_watchdog(env: Mapping[str, str], pid: int) -> float | None:
    """The watchdog timeout in seconds, if systemd asked *this* process for pings (sd_watchdog_enabled)."""
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    try:
        timeout_us = int(usec)
    except ValueError:
        log.warning("ignoring WATCHDOG_USEC=%r: not an integer number of microseconds", usec)
        return None
    if timeout_us <= 0:
        return None
    wd_pid = env.get("WATCHDOG_PID", "")
    if wd_pid:
        try:
            if int(wd_pid) != pid:
                return None  # meant for another process (e.g. our parent); only that pid pings
        except ValueError:
            log.warning("ignoring WATCHDOG_PID=%r: not a pid", wd_pid)
            return None
    return timeout_us / 1e6


class Notifier:
    """Sends sd_notify messages if the service manager asked for them; otherwise does nothing."""

    def __init__(self, env: Mapping[str, str] | None = None, pid: int | None = None) -> None:
        env = os.environ if env is None else env
        self.pid = os.getpid() if pid is None else pid
        self.socket_path = env.get("NOTIFY_SOCKET", "")
        self._address = _socket_address(self.socket_path) if self.socket_path else None
        if self.socket_path and self._address is None:
            log.warning("NOTIFY_SOCKET=%r is not a unix socket path or @abstract name: "
                        "systemd notifications disabled", self.socket_path)
        self.watchdog_timeout_s = _parse_watchdog(env, self.pid)
        self._sock: socket.socket | None = None
        self._failed = False  # log a send failure once, not on every STATUS line

    @property
    def enabled(self) -> bool:
        """True when there is a socket to send to."""
        return self._address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1: half the timeout, as sd_watchdog_enabled(3) recommends."""
        return None if self.watchdog_timeout_s is None else self.watchdog_timeout_s / 2.0

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram. Returns True if it was sent."""
        if self._address is None:
            return False
        msg = "\n".join(lines).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # a full receive queue drops a message, never stalls us
            self._sock.sendto(msg, self._address)
        except OSError as exc:
            if not self._failed:
                log.warning("sd_notify to %s failed: %s (further failures not logged)", self.socket_path, exc)
                self._failed = True
            return False
        if self._failed:
            log.info("sd_notify to %s works again", self.socket_path)
            self._failed = False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Startup (or a reload) is complete."""
        return self.notify("READY=1", *(() if status is None else (f"STATUS={_one_line(status)}",)))

    def status(self, text: str) -> bool:
        """Free-form status shown by ``systemctl status``."""
        return self.notify(f"STATUS={_one_line(text)}")

    def reloading(self) -> bool:
        """A reload starts; MONOTONIC_USEC lets Type=notify-reload (systemd >= 253) match it to the HUP."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self) -> bool:
        """Shutdown has begun."""
        return self.notify("STOPPING=1")

    def watchdog(self) -> bool:
        """Keep-alive ping; only sent if systemd asked this pid for a watchdog."""
        if self.watchdog_timeout_s is None:
            return False
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    """A STATUS value must not contain newlines (they would start a new KEY=VALUE pair)."""
    return " ".join(text.splitlines())
