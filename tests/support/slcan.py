"""Cross-process CAN for tests: a socat pty pair (slcan on each end) and a canopen master
(tests/canopen_master.py) in its own process on one end. The pytest fixtures `ptys` and `remote`
in tests/conftest.py wrap these."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tests.canopen_master import RemoteMaster
from tests.support.canopen import EDS, NODE

MASTER_SCRIPT = Path(__file__).resolve().parents[1] / "canopen_master.py"  # run by path in its process


def pty_pair(directory: Path) -> Iterator[tuple[Path, Path]]:
    """socat's linked raw ptys ``directory/ttyA`` and ``ttyB``; socat is stopped when the generator ends."""
    a, b = directory / "ttyA", directory / "ttyB"
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 5
    while not (a.exists() and b.exists()):
        assert time.monotonic() < deadline and proc.poll() is None, "socat did not create the ptys"
        time.sleep(0.01)
    yield a, b
    proc.send_signal(signal.SIGTERM)
    proc.wait(5)


def remote_master(port: Path, node: int = NODE, eds: str = EDS) -> Iterator[RemoteMaster]:
    """A canopen master in another process on slcan ``port``; closed and waited for at the end."""
    proc = subprocess.Popen([sys.executable, str(MASTER_SCRIPT), "slcan", str(port), str(node), eds],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    m = RemoteMaster(proc)
    yield m
    try:
        m.close()
    finally:
        proc.stdin.close()
        proc.wait(5)


def ids(m: RemoteMaster, since: int, can_id: int) -> list[tuple[float, str]]:
    """(time, data hex) of the frames with ``can_id`` the master saw since a mark."""
    return [(t, d) for t, i, d in m.frames(since=since)["frames"] if i == can_id]


async def call(m: RemoteMaster, op: str, **kw: Any) -> Any:
    """One master operation (blocking pipe round trip) off the event loop."""
    return await asyncio.to_thread(getattr(m, op), **kw)
