"""An independent J1939 peer for the J1939 tests: the `can-j1939` stack (its own ECU, controller
application, transport protocol and BAM reassembly) on python-can, run as a separate process and
driven by JSON lines on stdin/stdout (like tests/canopen_master.py):

    python tests/j1939_peer.py INTERFACE CHANNEL [ADDRESS]

It records every raw frame (python-can listener on the ECU's bus) and every parameter group the
stack delivers (multi-packet ones reassembled by can-j1939), and sends requests, parameter groups
(can-j1939 picks BAM for a global destination over 8 bytes) and raw frames on command.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from typing import Any

import can
import j1939

TOOL_ADDRESS = 0xF9  # J1939 "off-board diagnostic-service tool #1"


class _Raw(can.Listener):
    def __init__(self) -> None:
        self.frames: list[tuple[float, int, str]] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data).hex()))


class Peer:
    def __init__(self, interface: str, channel: str, address: int = TOOL_ADDRESS) -> None:
        self.ecu = j1939.ElectronicControlUnit()
        kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
        if interface == "slcan":
            kwargs.update(bitrate=250000, sleep_after_open=0)
        self.ecu.connect(**kwargs)
        self.raw = _Raw()
        self.ecu._notifier.add_listener(self.raw)  # raw frames beside the stack's own listener
        self.pgs: list[tuple[float, int, int, str]] = []
        self.lock = threading.Lock()
        self.ecu.subscribe(self._on_pg)
        name = j1939.Name(arbitrary_address_capable=0, industry_group=j1939.Name.IndustryGroup.Global,
                          vehicle_system_instance=0, vehicle_system=0, function=130, function_instance=0,
                          ecu_instance=0, manufacturer_code=666, identity_number=4321)
        self.ca = j1939.ControllerApplication(name, address, bypass_address_claim=True)
        self.ecu.add_ca(controller_application=self.ca)
        self.ca.start()
        self.address = address

    def _on_pg(self, priority: int, pgn: int, sa: int, timestamp: float, data: Any) -> None:
        with self.lock:
            self.pgs.append((time.monotonic(), pgn, sa, bytes(data).hex()))

    def request(self, pgn: int, dest: int = 255) -> dict[str, Any]:
        self.ca.send_request(0, pgn, dest)
        return {"t": time.monotonic()}

    def requests(self, pgn: int, dest: int, count: int, gap_s: float) -> dict[str, Any]:
        """``count`` requests ``gap_s`` apart (blocks; the recorders keep recording)."""
        t0 = time.monotonic()
        for i in range(count):
            self.ca.send_request(0, pgn, dest)
            time.sleep(max(0.0, t0 + (i + 1) * gap_s - time.monotonic()))
        return {"t0": t0, "t1": time.monotonic()}

    def send_pgn(self, pgn: int, dest: int, data: str, priority: int = 6) -> dict[str, Any]:
        pf, ps = (pgn >> 8) & 0xFF, pgn & 0xFF
        if pf < 240:
            ps = dest
        self.ca.send_pgn((pgn >> 16) & 1, pf, ps, priority, list(bytes.fromhex(data)))
        return {"t": time.monotonic()}

    def raw_send(self, can_id: int, data: str) -> dict[str, Any]:
        self.ecu.send_message(can_id, True, bytes.fromhex(data))
        return {"t": time.monotonic()}

    def mark(self) -> dict[str, Any]:
        with self.raw.lock, self.lock:
            return {"raw": len(self.raw.frames), "pgs": len(self.pgs), "t": time.monotonic()}

    def frames(self, since: int = 0, ids: list[int] | None = None) -> dict[str, Any]:
        with self.raw.lock:
            got = self.raw.frames[since:]
        return {"frames": got if ids is None else [f for f in got if f[1] in ids]}

    def groups(self, since: int = 0) -> dict[str, Any]:
        with self.lock:
            return {"groups": self.pgs[since:]}

    def close(self) -> dict[str, Any]:
        self.ca.stop()
        self.ecu.disconnect()
        return {"ok": True}


class RemotePeer:
    """`Peer`'s methods, served by a peer in a subprocess."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"J1939 peer did not start: {proc.stderr.read()}")
        assert json.loads(line) == {"ready": True}, line

    def _call(self, op: str, **kw: Any) -> dict[str, Any]:
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"J1939 peer died: {self.proc.stderr.read()}")
        out = json.loads(line)
        if "error" in out:
            raise RuntimeError(f"J1939 peer {op}: {out['error']}")
        return out

    def __getattr__(self, op: str) -> Any:
        return lambda **kw: self._call(op, **kw)


def main(argv: list[str]) -> int:
    interface, channel = argv[0], argv[1]
    p = Peer(interface, channel, int(argv[2]) if len(argv) > 2 else TOOL_ADDRESS)
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        op = req.pop("op")
        try:
            out = getattr(p, op)(**req)
        except Exception as exc:  # reported to the test, which fails with it
            out = {"error": repr(exc)}
        print(json.dumps(out), flush=True)
        if op == "close":
            break
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
