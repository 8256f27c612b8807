"""A real canopen master (RemoteNode on python-can) for the CANopen tests, in this process or another.

`Master` records every frame it sees and offers SDO, NMT and SYNC; run as a script it serves the
same methods as JSON lines on stdin/stdout, so a test drives a master in a separate process:

    python tests/canopen_master.py INTERFACE CHANNEL NODE_ID EDS
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError

SDO_TIMEOUT_S = 2.0  # generous: a loaded 2-core box (canopen's 0.3 s default gave false "no answer")


class _Recorder(can.Listener):
    def __init__(self) -> None:
        self.frames: list[tuple[float, int, str]] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data).hex()))


class Master:
    def __init__(self, interface: str, channel: str, node_id: int, eds: str) -> None:
        self.network = canopen.Network()
        self.recorder = _Recorder()
        self.network.listeners.append(self.recorder)
        kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
        if interface == "slcan":
            kwargs.update(bitrate=250000, sleep_after_open=0)
        self.network.connect(**kwargs)
        self.node = self.network.add_node(node_id, eds)
        self.node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        self.node_id = node_id
        self.eds = eds

    def read(self, index: int, sub: int, node: int | None = None) -> dict[str, Any]:
        target = self.node if node is None else self._other(node)
        try:
            return {"value": target.sdo.upload(index, sub).hex()}
        except SdoAbortedError as exc:
            return {"abort": exc.code}

    def _other(self, node_id: int) -> Any:
        if node_id not in self.network:
            self.network.add_node(node_id, self.eds).sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
        return self.network[node_id]

    def write(self, index: int, sub: int, data: str, node: int | None = None) -> dict[str, Any]:
        target = self.node if node is None else self._other(node)
        try:
            target.sdo.download(index, sub, bytes.fromhex(data))
            return {"ok": True}
        except SdoAbortedError as exc:
            return {"abort": exc.code}

    def write_then_read(self, index: int, sub: int, data: str, rindex: int, rsub: int,
                        timeout: float = 1.5, delay_s: float = 0.0) -> dict[str, Any]:
        """A write and, at once (no pause, no SDO retry), a read: what 'write then verify' masters do."""
        sdo = self.node.sdo
        retries, response = sdo.MAX_RETRIES, sdo.RESPONSE_TIMEOUT
        sdo.MAX_RETRIES, sdo.RESPONSE_TIMEOUT = 0, timeout
        try:
            sdo.download(index, sub, bytes.fromhex(data))
            if delay_s:
                time.sleep(delay_s)
            t = time.monotonic()
            try:
                value = sdo.upload(rindex, rsub).hex()
            except SdoAbortedError as exc:
                return {"abort": exc.code}
            except Exception as exc:  # no answer: SdoCommunicationError
                return {"error": repr(exc), "after_s": time.monotonic() - t}
            return {"value": value}
        finally:
            sdo.MAX_RETRIES, sdo.RESPONSE_TIMEOUT = retries, response

    def send(self, can_id: int, data: str, count: int = 1, gap_s: float = 0.0) -> dict[str, Any]:
        """Raw frames (foreign heartbeats, malformed SDO requests, ...)."""
        for _ in range(count):
            self.network.send_message(can_id, bytes.fromhex(data))
            if gap_s:
                time.sleep(gap_s)
        return {"ok": True}

    def lss(self, service: str, **kw: Any) -> dict[str, Any]:
        """python canopen's LSS master (network.lss): ``service`` is one of its methods."""
        from canopen import lss

        master = self.network.lss
        master.RESPONSE_TIMEOUT = 1.5  # generous for a loaded box (each absent reply in fastscan costs it)
        if service == "inquire":
            codes = {"vendor": lss.CS_INQUIRE_VENDOR_ID, "product": lss.CS_INQUIRE_PRODUCT_CODE,
                     "revision": lss.CS_INQUIRE_REVISION_NUMBER, "serial": lss.CS_INQUIRE_SERIAL_NUMBER}
            return {"value": master.inquire_lss_address(codes[kw["what"]])}
        try:
            out = getattr(master, service)(**kw)
        except lss.LssError as exc:
            return {"lss_error": str(exc)}
        return {"value": list(out) if isinstance(out, tuple) else out}

    def nmt(self, cmd: int, node: int | None = None) -> dict[str, Any]:
        self.network.send_message(0, bytes([cmd, self.node_id if node is None else node]))
        return {"ok": True}

    def sync(self) -> dict[str, Any]:
        self.network.send_message(0x80, b"")
        return {"t": time.monotonic()}

    def mark(self) -> dict[str, Any]:
        with self.recorder.lock:
            return {"mark": len(self.recorder.frames), "t": time.monotonic()}

    def frames(self, since: int = 0) -> dict[str, Any]:
        with self.recorder.lock:
            return {"frames": self.recorder.frames[since:]}

    def close(self) -> dict[str, Any]:
        self.network.disconnect()
        return {"ok": True}


class RemoteMaster:
    """The same methods as `Master`, served by a master in a subprocess."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc
        ready = json.loads(proc.stdout.readline())
        assert ready == {"ready": True}, ready

    def _call(self, op: str, **kw: Any) -> dict[str, Any]:
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"master process died: {self.proc.stderr.read()}")
        return json.loads(line)

    def __getattr__(self, op: str) -> Any:
        return lambda **kw: self._call(op, **kw)


def main(argv: list[str]) -> int:
    interface, channel, node_id, eds = argv
    m = Master(interface, channel, int(node_id), eds)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        op = req.pop("op")
        try:
            out = getattr(m, op)(**req)
        except Exception as exc:  # reported to the test, which fails with it
            out = {"error": repr(exc)}
        print(json.dumps(out), flush=True)
        if op == "close":
            break
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
