"""One python-can bus per CAN interface in the process, shared by the CANopen node and the J1939 node.

Why shared: a serial adapter (slcan) can be opened only once, and python-can refuses a second
`Notifier` on one bus, so CANopen and J1939 on the same wire must share one bus object and one
Notifier thread; each output only adds and removes its listeners.

Why it lingers: when an output's own table changes (an SDO write of a manufacturer object, a
1010 "save" of communication parameters) the daemon rebuilds that output: stop, then start a new
one at once. Closing and re-opening the port in between would lose frames (and, on slcan, toggle
the adapter), so the last `release` closes the bus only after `LINGER_S` unless someone acquired
it again meanwhile.

Sending goes through `SharedBus.send`, which never raises: errors (bus-off, ENOBUFS, a closed
adapter) are counted and reported by the caller's health, so CAN trouble never stops anything else.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("gatewayd.can")

BITRATES = (10_000, 20_000, 50_000, 83_333, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
LINGER_S = 0.5  # s a released bus stays open for the output's replacement (rebuild = stop then start)


@dataclass(slots=True)
class SendStats:
    """Send outcome counters of one user of the bus (thread-safe enough: ints under the GIL)."""

    sent: int = 0
    errors: int = 0
    last_error: str = ""
    failing: bool = False  # the last send failed
    recoveries: int = 0  # failing -> ok transitions (reported as EMCY 8140h by CANopen)


@dataclass(eq=False)
class SharedBus:
    """A python-can `ThreadSafeBus` and its one Notifier, reference counted by (interface, channel)."""

    key: tuple[str, str]
    bitrate: int
    bus: Any
    notifier: Any
    refs: int = 0
    closed: bool = False
    _close_timer: threading.Timer | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add_listener(self, listener: Any) -> None:
        self.notifier.add_listener(listener)

    def remove_listener(self, listener: Any) -> None:
        with contextlib.suppress(ValueError):
            self.notifier.remove_listener(listener)

    def send(self, msg: Any, stats: SendStats, timeout: float = 0.05) -> bool:
        """Send one frame; False (counted in ``stats``) on any CAN error. Never raises."""
        try:
            self.bus.send(msg, timeout=timeout)
        except Exception as exc:  # CanError, OSError, a closed bus: all reported, none fatal
            stats.errors += 1
            stats.last_error = f"send 0x{msg.arbitration_id:X} on {self.describe()}: {exc}"
            if not stats.failing:
                log.error("CAN: %s (further errors counted, not logged)", stats.last_error)
            stats.failing = True
            return False
        stats.sent += 1
        if stats.failing:
            stats.failing = False
            stats.recoveries += 1
            log.info("CAN: sending on %s works again", self.describe())
        return True

    def notifier_error(self) -> str | None:
        """Why the receive thread died, if it did (python-can keeps the exception)."""
        exc = getattr(self.notifier, "exception", None)
        return None if exc is None else f"CAN receive on {self.describe()} stopped: {exc!r}"

    def describe(self) -> str:
        return f"{self.key[0]} {self.key[1]!r}"


_BUSES: dict[tuple[str, str], SharedBus] = {}
_REGISTRY_LOCK = threading.Lock()


def _open(interface: str, channel: str, bitrate: int, open_delay_s: float) -> Any:
    import can

    kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
    if interface not in ("virtual", "remote"):
        kwargs["bitrate"] = bitrate
    if interface == "slcan":
        kwargs["sleep_after_open"] = open_delay_s  # python-can's 2 s default is for Arduino resets
    try:
        return can.ThreadSafeBus(**kwargs)
    except Exception as exc:
        raise OSError(f"cannot open CAN interface {interface!r} channel {channel!r} "
                      f"at {bitrate} bit/s: {exc}") from exc


def acquire(interface: str, channel: str, bitrate: int, open_delay_s: float = 0.0,
            opener: Callable[..., Any] | None = None) -> SharedBus:
    """The process's bus for (interface, channel), opened on first use. OSError names the interface."""
    import can

    key = (interface, channel)
    with _REGISTRY_LOCK:
        shared = _BUSES.get(key)
        if shared is not None and not shared.closed:
            if shared.bitrate != bitrate:
                raise OSError(f"CAN interface {interface!r} channel {channel!r} is already open at "
                              f"{shared.bitrate} bit/s; cannot also use it at {bitrate} bit/s")
            with shared._lock:
                if shared._close_timer is not None:
                    shared._close_timer.cancel()
                    shared._close_timer = None
                shared.refs += 1
            return shared
        bus = (opener or _open)(interface, channel, bitrate, open_delay_s)
        notifier = can.Notifier(bus, [], timeout=0.2)
        shared = SharedBus(key=key, bitrate=bitrate, bus=bus, notifier=notifier, refs=1)
        _BUSES[key] = shared
        log.info("CAN: opened %s at %d bit/s", shared.describe(), bitrate)
        return shared


def release(shared: SharedBus, linger_s: float = LINGER_S) -> None:
    """Drop one reference; the last one closes the bus after ``linger_s`` (0 = now)."""
    with shared._lock:
        shared.refs -= 1
        if shared.refs > 0:
            return
        if linger_s <= 0:
            _close(shared)
            return
        t = threading.Timer(linger_s, _close_if_unused, args=(shared,))
        t.daemon = True
        t.name = "can-linger"
        shared._close_timer = t
        t.start()


def _close_if_unused(shared: SharedBus) -> None:
    with shared._lock:
        if shared.refs > 0 or shared.closed:
            return
    _close(shared)


def _close(shared: SharedBus) -> None:
    with _REGISTRY_LOCK:
        if shared.closed:
            return
        shared.closed = True
        if _BUSES.get(shared.key) is shared:
            del _BUSES[shared.key]
    try:
        shared.notifier.stop(1.0)
    except Exception as exc:
        log.warning("CAN: stopping the receive thread of %s: %r", shared.describe(), exc)
    try:
        shared.bus.shutdown()
    except Exception as exc:
        log.warning("CAN: closing %s: %r", shared.describe(), exc)
    log.info("CAN: closed %s", shared.describe())


def wait_closed(interface: str, channel: str, timeout: float = 2.0) -> bool:
    """For tests and shutdown: True once no bus for (interface, channel) is open."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with _REGISTRY_LOCK:
            if (interface, channel) not in _BUSES:
                return True
        time.sleep(0.01)
    return False
