"""Cross-process J1939 for tests: a killable, recreatable socat pty pair (the CAN adapter and the
peer's end) and the `can-j1939` peer (tests/j1939_peer.py) in its own process."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from tests.j1939_peer import RemotePeer

PEER_SCRIPT = Path(__file__).resolve().parents[1] / "j1939_peer.py"  # run by path in its process


class CanPair:
    """socat's linked ptys: the gateway's adapter and the peer's, killable and recreatable."""

    def __init__(self, tmp_path: Path) -> None:
        self.gateway, self.peer = str(tmp_path / "ttyCAN0"), str(tmp_path / "ttyPEER")
        self.proc: subprocess.Popen[bytes] | None = None
        self.plug()

    def plug(self) -> None:
        self.proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={self.gateway}",
                                      f"pty,raw,echo=0,link={self.peer}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 5.0
        while not (os.path.exists(self.gateway) and os.path.exists(self.peer)):
            assert time.monotonic() < end, "socat did not create the pty pair"
            time.sleep(0.01)

    def unplug(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(5)
            self.proc = None


def start_peer(channel: str) -> tuple[subprocess.Popen[str], RemotePeer]:
    """The can-j1939 peer on slcan ``channel`` in another process (stop it with `stop_peer`)."""
    proc = subprocess.Popen([sys.executable, str(PEER_SCRIPT), "slcan", channel],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    return proc, RemotePeer(proc)


def stop_peer(proc: subprocess.Popen[str], peer: RemotePeer) -> None:
    try:
        peer.close()
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
