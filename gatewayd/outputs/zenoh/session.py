"""One zenoh session: its config from ``[outputs.zenoh]`` (explicit scouting and endpoints), what is
declared on it (`Live`), and closing it off the event loop."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from gatewayd.outputs.zenoh.settings import ZenohSettings

log = logging.getLogger("gatewayd.outputs.zenoh")


class ZenohConfigError(ValueError):
    """The zenoh session config cannot be built (config_file unreadable or invalid, a bad key)."""


def session_config(s: ZenohSettings) -> zenoh.Config:
    """The zenoh config: ``config_file`` (if any), then this table's keys on top (always explicit).

    Multicast scouting and gossip are written either way, so zenoh's defaults (multicast on, listen
    on all interfaces) never apply by accident.
    """
    try:
        c = zenoh.Config.from_file(s.config_file) if s.config_file else zenoh.Config()
    except Exception as exc:  # zenoh.ZError: unreadable or invalid JSON5
        raise ZenohConfigError(f"outputs.zenoh.config_file = {s.config_file!r}: {exc}") from None
    items = (
        ("mode", json.dumps(s.mode)),
        ("listen/endpoints", json.dumps(list(s.listen))),
        ("connect/endpoints", json.dumps(list(s.connect))),
        ("scouting/multicast/enabled", json.dumps(s.multicast_scouting)),
        ("scouting/gossip/enabled", json.dumps(s.gossip)),
        ("timestamping/enabled", json.dumps(s.timestamps)),
    )
    for key, value in items:
        try:
            c.insert_json5(key, value)
        except Exception as exc:
            raise ZenohConfigError(f"outputs.zenoh: zenoh refused {key} = {value}: {exc}") from None
    return c


class Live:
    """Everything declared on one open session (swapped in and out as a whole)."""

    def __init__(self, session: zenoh.Session, tilt: zenoh.Publisher, status: zenoh.Publisher,
                 calibration: zenoh.Publisher, alarm: zenoh.Publisher, handles: list[Any]) -> None:
        self.session = session
        self.tilt = tilt
        self.status = status
        self.calibration = calibration
        self.alarm = alarm  # [profiles] alarm key
        self.handles = handles  # token, queryables: undeclared before the session closes


def close_live(live: Live) -> None:
    for h in live.handles:
        with contextlib.suppress(Exception):
            h.undeclare()
    for p in (live.tilt, live.status, live.calibration, live.alarm):
        with contextlib.suppress(Exception):
            p.undeclare()
    with contextlib.suppress(Exception):
        live.session.close()


async def in_daemon_thread(fn: Callable[[], None]) -> None:
    """Run ``fn`` on a daemon thread and await it (not an executor: exit must not wait for a hung close)."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()

    def settle() -> None:
        if not done.done():
            done.set_result(None)

    def work() -> None:
        try:
            fn()
        except Exception as exc:
            log.debug("zenoh teardown: %r", exc)
        finally:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle)

    threading.Thread(target=work, name="zenoh-teardown", daemon=True).start()
    await done
