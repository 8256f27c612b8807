"""J1939 from an independent stack in another process (issue 16 items 11-12): the `can-j1939` peer
(tests/j1939_peer.py) on one end of a socat pty pair, our `J1939Node` on python-can slcan on the other
end, in this process so the test chooses the results (and with them the faults) it is fed.

Requests (J1939-21): every supported PGN answered, destination-specific or global; unsupported ones
NACKed only when destination-specific. Diagnostics (J1939-73): DM1 once a second and on change, one
DTC in a frame, several by BAM (reassembled by can-j1939); DM2, DM3, DM11; identification by BAM;
commanded address by BAM (can-j1939) and by RTS/CTS (raw frames).

Bounds: an answer within 2 s (it takes milliseconds; a loaded 2-core box); "no answer" = none in
0.6 s; DM1 periodic counts with +-1 s slack; BAM packet gaps >= 20 ms each and 90 ms for two
(J1939-21: 50-200 ms at the sender; the receiver's timestamps jitter).
"""

from __future__ import annotations

import itertools
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cantools
import pytest

from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs import can_bus
from gatewayd.outputs.j1939 import dm
from gatewayd.outputs.j1939.node import J1939Node
from gatewayd.outputs.j1939.settings import J1939Settings
from tests.helpers import REPO_ROOT
from tests.j1939_peer import TOOL_ADDRESS, RemotePeer
from tests.support.j1939 import CanPair, start_peer, stop_peer

pytestmark = pytest.mark.skipif(shutil.which("socat") is None, reason="socat not installed (apt socat)")

DBC = REPO_ROOT / "docs" / "gatewayd-j1939.dbc"
SA = 128
PGN_ACK, PGN_DM1, PGN_DM2 = 59392, 65226, 65227
ANSWER_S, SILENT_S = 2.0, 0.6


def result(flags: ResultFlag = ResultFlag.NONE, temperature_c: float = 25.0) -> TiltResult:
    valid = not flags & (ResultFlag.SENSOR_FAULT | ResultFlag.SATURATED | ResultFlag.TEMPERATURE_RANGE
                         | ResultFlag.CALIBRATION_INVALID | ResultFlag.STALE)
    return TiltResult(t=0.0, pitch_deg=2.0, roll_deg=-1.0, inclination_deg=2.2, theta_deg=2.0,
                      psi_deg=-1.0, phi_deg=2.2, tilt_asin_deg=2.2, tilt_acos_deg=2.2, tilt_atan_deg=2.2,
                      up=(0.0, 0.0, 1.0),
                      temperature_c=temperature_c, error_deg=0.01, valid=valid, flags=flags, sample_count=1,
                      slope_long_deg=2.0, slope_lat_deg=-1.0)


def dtcs(data: bytes) -> list[tuple[int, int, int]]:
    """(SPN, FMI, OC) of a DM1/DM2 payload (SPN 0 = none)."""
    out = []
    for i in range(2, len(data) - 3, 4):
        b = data[i:i + 4]
        spn = b[0] | b[1] << 8 | (b[2] & 0xE0) << 11
        if spn or b[2] & 0x1F:
            out.append((spn, b[2] & 0x1F, b[3] & 0x7F))
    return out


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[CanPair]:
    p = CanPair(tmp_path)
    yield p
    p.unplug()


@pytest.fixture
def peer(pair: CanPair) -> Iterator[RemotePeer]:
    proc, p = start_peer(pair.peer)
    yield p
    stop_peer(proc, p)


@pytest.fixture
def node(pair: CanPair, peer: RemotePeer, request: pytest.FixtureRequest) -> Iterator[J1939Node]:
    """Our node on the other pty; ``@pytest.mark.parametrize("node", [{...}], indirect=True)`` sets
    J1939Settings fields."""
    extra = getattr(request, "param", {})
    shared = can_bus.acquire("slcan", pair.gateway, 250_000)
    n = J1939Node(J1939Settings(interface="slcan", channel=pair.gateway, **extra), shared, "gw1")
    try:
        wait(lambda: n._may_transmit(time.monotonic()), 2.0, "claim wait over")
        yield n
    finally:
        n.close()
        can_bus.release(shared, linger_s=0)


def wait(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = cond()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"no {what} within {timeout} s")


def groups(peer: RemotePeer, since: int, pgn: int, sa: int = SA) -> list[bytes]:
    return [bytes.fromhex(d) for _, p, s, d in peer.groups(since=since)["groups"] if p == pgn and s == sa]


def answer(peer: RemotePeer, pgn: int, dest: int, answer_pgn: int | None = None) -> bytes:
    """Request ``pgn`` and return the parameter group that answers it (``answer_pgn``, default pgn)."""
    mark = peer.mark()
    since = mark["pgs"]
    peer.request(pgn=pgn, dest=dest)
    want = pgn if answer_pgn is None else answer_pgn
    if want == 60928:  # can-j1939 keeps address claims to itself: the raw frame
        claim = 0x18EEFF00 | SA
        return bytes.fromhex(wait(lambda: peer.frames(since=mark["raw"], ids=[claim])["frames"], ANSWER_S,
                                  "address claim")[0][2])
    if want == PGN_ACK:
        return wait(lambda: [d for d in groups(peer, since, PGN_ACK) if d[5:8] == pgn.to_bytes(3, "little")],
                    ANSWER_S, f"acknowledgment of PGN {pgn}")[0]
    return wait(lambda: groups(peer, since, want), ANSWER_S, f"answer to a request for PGN {pgn}")[0]


def no_ack(peer: RemotePeer, pgn: int, dest: int) -> list[bytes]:
    since = peer.mark()["pgs"]
    peer.request(pgn=pgn, dest=dest)
    time.sleep(SILENT_S)
    return [d for d in groups(peer, since, PGN_ACK) if d[5:8] == pgn.to_bytes(3, "little")]


@pytest.mark.parametrize("node", [{"ssi2_period_ms": 0}], indirect=True)  # only answers carry SSI2
def test_every_request_is_answered_or_nacked(node: J1939Node, peer: RemotePeer,
                                            caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="gatewayd.j1939")
    db = cantools.database.load_file(str(DBC))
    for dest in (SA, 255):
        assert answer(peer, 61481, dest) == b"\xff" * 8  # no result yet: every SPN "not available"
    node.update(result())
    for dest in (SA, 255):
        assert int.from_bytes(answer(peer, 60928, dest), "little") == node.name
        ssi2 = db.decode_message(0x0CF02980, answer(peer, 61481, dest))
        assert abs(ssi2["PitchAngleExtRange"] - 2.0) < 1e-3 and abs(ssi2["RollAngleExtRange"] + 1.0) < 1e-3
        ssi = db.decode_message(0x0CF01380, answer(peer, 61459, dest))
        assert abs(ssi["PitchAngle"] - 2.0) <= 0.002
        assert dtcs(answer(peer, PGN_DM1, dest)) == []
        assert dtcs(answer(peer, PGN_DM2, dest)) == []
        sw = answer(peer, 65242, dest)  # 16 bytes: by BAM, reassembled by can-j1939
        assert sw[0] == 1 and sw[1:].decode().startswith("gatewayd ") and sw.endswith(b"*")
        comp = answer(peer, 65259, dest).decode().split("*")
        assert comp[0] == dm.COMPONENT_MAKE and comp[2] == str(node.identity) and comp[3] == "gw1"
    # DM3 / DM11 (clear): ACK when destination-specific, nothing when global
    for pgn in (65228, 65235):
        ack = answer(peer, pgn, SA, PGN_ACK)
        assert ack[0] == 0 and ack[4] == TOOL_ADDRESS, ack.hex()  # control 0 (ACK), requester's address
        assert no_ack(peer, pgn, 255) == []
    # unsupported PGNs: NACK (control 1) when destination-specific, silence when global (J1939-21)
    for pgn in (65260, 65254, 0xEF00, 64965):
        nack = answer(peer, pgn, SA, PGN_ACK)
        assert nack[0] == 1 and nack[1] == 0xFF and nack[4] == TOOL_ADDRESS, nack.hex()
        assert no_ack(peer, pgn, 255) == []
    assert no_ack(peer, 65260, 0x20) == []  # a request for another node is not ours to answer
    assert node.nacks == 4
    # each request was answered by the node (DM1 also goes out once a second by itself)
    assert all(node.answered.get(p) == 2 for p in (61459, PGN_DM1, PGN_DM2, 65242, 65259)), node.answered
    assert node.answered[61481] == 4 and node.answered[60928] >= 2
    # 4 clears from anyone on the bus, one log line (at most one per 10 s: no log flood)
    assert len([r for r in caplog.records if "diagnostic information cleared" in r.getMessage()]) == 1


def test_dm1_periodic_on_change_and_by_bam(node: J1939Node, peer: RemotePeer) -> None:
    db = cantools.database.load_file(str(DBC))
    node.update(result())
    since = peer.mark()
    time.sleep(3.2)
    periodic = groups(peer, since["pgs"], PGN_DM1)
    assert 2 <= len(periodic) <= 5, len(periodic)  # once a second
    assert all(d == bytes.fromhex("00ff00000000ffff") for d in periodic)  # lamps off, SPN 0 FMI 0

    since = peer.mark()
    t0 = time.monotonic()
    node.update(result(ResultFlag.SENSOR_FAULT))
    one = wait(lambda: [d for d in groups(peer, since["pgs"], PGN_DM1) if dtcs(d)], ANSWER_S, "DM1 on change")
    assert time.monotonic() - t0 < 0.9  # on change, not at the next periodic one
    assert dtcs(one[0]) == [(dm.SPN_BASE, 12, 1)]
    m = db.decode_message(0x18FECA80, one[0])  # one DTC: a single frame the DBC decodes
    assert m["AmberWarningLampStatus"] == 1 and m["RedStopLampStatus"] == 0
    assert m["DTC1_SPN"] + 65536 * m["DTC1_SPN_High"] == dm.SPN_BASE and m["DTC1_FMI"] == 12

    since = peer.mark()
    node.update(result(ResultFlag.SATURATED | ResultFlag.TEMPERATURE_RANGE, temperature_c=120.0))
    two = wait(lambda: [d for d in groups(peer, since["pgs"], PGN_DM1) if len(dtcs(d)) == 2], 2.5,
               "DM1 with two DTCs (BAM)")
    assert len(two[0]) == 10 and two[0][0] == dm.LAMP_AMBER
    assert dtcs(two[0]) == [(dm.SPN_BASE + 2, 16, 1), (dm.SPN_BASE + 3, 0, 1)]
    raw = peer.frames(since=since["raw"], ids=[0x1CECFF80, 0x1CEBFF80])["frames"]
    cm = [f for f in raw if f[1] == 0x1CECFF80 and f[2].endswith("cafe00")]  # BAM announce of DM1
    assert cm and bytes.fromhex(cm[0][2])[:4] == bytes((32, 10, 0, 2))  # BAM, 10 bytes, 2 packets
    dts = [f for f in raw if f[1] == 0x1CEBFF80 and f[0] > cm[0][0]][:2]
    assert [bytes.fromhex(d)[0] for _, _, d in dts] == [1, 2]
    # J1939-21 BAM pacing (50 ms at the sender): each gap and the whole, as the receiver timestamps them
    gaps = [b[0] - a[0] for a, b in itertools.pairwise([cm[0], *dts])]
    assert min(gaps) >= 0.02 and sum(gaps) >= 0.09, gaps

    node.update(result(ResultFlag.SATURATED, temperature_c=-45.0))  # below range: FMI 18, OC 2
    node.update(result(ResultFlag.SATURATED | ResultFlag.TEMPERATURE_RANGE, temperature_c=-45.0))
    node.update(result())  # all clear
    time.sleep(1.2)
    assert dtcs(answer(peer, PGN_DM1, SA)) == []
    previous = sorted(dtcs(answer(peer, PGN_DM2, SA)))
    assert previous == [(dm.SPN_BASE, 12, 1), (dm.SPN_BASE + 2, 16, 1), (dm.SPN_BASE + 2, 18, 1),
                        (dm.SPN_BASE + 3, 0, 1)], previous
    assert answer(peer, 65228, SA, PGN_ACK)[0] == 0  # DM3: clear previously active
    assert dtcs(answer(peer, PGN_DM2, SA)) == []
    # DM11 with a fault still present: it stays active, counted once from the clear
    for _ in range(3):
        node.update(result(ResultFlag.CALIBRATION_INVALID))
        node.update(result())
    node.update(result(ResultFlag.CALIBRATION_INVALID))
    assert dtcs(answer(peer, PGN_DM1, SA)) == [(dm.SPN_BASE + 1, 13, 4)]
    assert answer(peer, 65235, SA, PGN_ACK)[0] == 0
    assert dtcs(answer(peer, PGN_DM1, SA)) == [(dm.SPN_BASE + 1, 13, 1)]


def test_commanded_address_by_bam_and_by_rts_cts(node: J1939Node, peer: RemotePeer) -> None:
    node.update(result())
    name = node.name.to_bytes(8, "little")
    since = peer.mark()
    peer.send_pgn(pgn=65240, dest=255, data=(name + bytes((0x90,))).hex())  # can-j1939 sends it by BAM
    claim = wait(lambda: [f for f in peer.frames(since=since["raw"])["frames"] if f[1] == 0x18EEFF90],
                 ANSWER_S, "address claim at the commanded address 0x90")
    assert bytes.fromhex(claim[0][2]) == name and node.address == 0x90
    ssi2 = wait(lambda: [f for f in peer.frames(since=since["raw"])["frames"] if f[1] == 0x0CF02990],
                ANSWER_S, "SSI2 from 0x90")
    assert ssi2[0][0] - claim[0][0] >= 0.2  # a new claim: the J1939-81 250 ms wait (receive jitter)
    assert not [f for f in peer.frames(since=since["raw"])["frames"]
                if f[1] == 0x0CF02980 and f[0] > claim[0][0] + 0.05]  # the old address is given up

    # another NAME: not for us
    other = (node.name ^ 1).to_bytes(8, "little")
    peer.send_pgn(pgn=65240, dest=255, data=(other + bytes((0x91,))).hex())
    time.sleep(1.0)
    assert node.address == 0x90

    # RTS/CTS to our address (a tool's connection mode): raw frames from the peer's process, from
    # address 0xFA (not its can-j1939 CA, which would abort a CTS it did not ask for)
    since = peer.mark()
    payload = name + bytes((0x85,))
    tp_cm, tp_dt = 0x1CEC90FA, 0x1CEB90FA  # priority 7, to 0x90 from 0xFA
    peer.raw_send(can_id=tp_cm, data=bytes((16, 9, 0, 2, 0xFF, 0xD8, 0xFE, 0x00)).hex())  # RTS
    cts = wait(lambda: [f for f in peer.frames(since=since["raw"])["frames"] if f[1] == 0x1CECFA90],
               ANSWER_S, "CTS")
    assert bytes.fromhex(cts[0][2])[:3] == bytes((17, 2, 1))  # CTS: 2 packets from 1
    peer.raw_send(can_id=tp_dt, data=(bytes((1,)) + payload[:7]).hex())
    peer.raw_send(can_id=tp_dt, data=(bytes((2,)) + payload[7:] + b"\xff" * 5).hex())
    eom = wait(lambda: [f for f in peer.frames(since=since["raw"])["frames"]
                        if f[1] == 0x1CECFA90 and f[2].startswith("13")], ANSWER_S, "end-of-message ack")
    assert bytes.fromhex(eom[0][2])[:4] == bytes((19, 9, 0, 2))
    wait(lambda: [f for f in peer.frames(since=since["raw"])["frames"] if f[1] == 0x18EEFF85], ANSWER_S,
         "address claim at 0x85")
    assert node.address == 0x85
