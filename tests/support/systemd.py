"""The receiving end of systemd's NOTIFY_SOCKET for tests that watch what the daemon tells systemd."""

from __future__ import annotations

import array
import socket
import time


class FakeSystemd:
    """The receiving end of NOTIFY_SOCKET: an AF_UNIX datagram socket that also learns the sender's pid."""

    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(address)
        self.messages: list[tuple[int, str]] = []  # (sender pid, datagram)
        self.timed: list[tuple[float, int, str]] = []  # (arrival, pid, datagram)

    def receive(self, timeout: float) -> list[tuple[int, str]]:
        """Collect datagrams for up to ``timeout`` s (returns early on none pending after the deadline)."""
        deadline = time.monotonic() + timeout
        got = []
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data, anc, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(3 * 4))
            except TimeoutError:
                break
            pid = -1
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = array.array("i", payload[:12])[0]  # struct ucred {pid, uid, gid}
            got.append((pid, data.decode()))
            self.timed.append((time.monotonic(), pid, data.decode()))
        self.messages += got
        return got

    def wait_for(self, prefix: str, timeout: float) -> tuple[int, str]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for pid, msg in self.receive(min(0.2, max(deadline - time.monotonic(), 0.01))):
                if any(line.startswith(prefix) for line in msg.splitlines()):
                    return pid, msg
        raise AssertionError(f"no {prefix!r} within {timeout} s; got {self.messages}")

    def close(self) -> None:
        self.sock.close()
