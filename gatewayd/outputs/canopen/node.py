"""The CiA 410 inclinometer device: what canopen 2.4.1's LocalNode lacks, built on its SDO server.

canopen gives an SDO server and a data store; everything else is here (see docs/canopen.md):

- NMT state machine: boot-up frame, PRE-OPERATIONAL, OPERATIONAL, STOPPED; reset node and reset
  communication end in a fresh boot-up (communication parameters back to the stored ones); SDO is
  not answered in STOPPED; heartbeat 1017h from our own timer thread (supervised, never a silently
  dead python-can periodic task).
- TPDOs (own implementation, canopen's PDO classes are not used): only in OPERATIONAL; transmission
  type 0 (on SYNC after a change), 1-240 (every n-th SYNC), 254/255 (event timer, change of state
  with inhibit time); SDO writes to 1800h-1803h / 1A00h-1A03h reconfigure the running PDOs, mapping
  writable in PRE-OPERATIONAL with the CiA 301 checks.
- The data store holds the latest measured values (written for every result), so an SDO read of
  6010h is the current slope.
- EMCY with 1001h/1003h bookkeeping and the 1015h inhibit time: sensor fault FF01h, invalid
  calibration FF02h, temperature range 4200h, alarm limits 5010h/5020h, recovered bus 8140h; the
  reset EMCY (code 0000h) when an error clears.
- Config-backed objects (profile offsets, filter, mode, alarm limits, resolution) are read from the
  running config and written through the command layer (validated exactly like the config file);
  1010h "save" / 1011h "load" call its save/restore.

Threads: canopen calls SDO/NMT/SYNC handlers from the shared bus's Notifier thread; one timer
thread per node sends heartbeat, event-timer, change-of-state and EMCY frames; `update` runs on the
daemon's event loop and only stores values and wakes the timer thread, so CAN trouble never blocks it.
"""

from __future__ import annotations

import enum
import logging
import math
import struct
import threading
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import can
import canopen
from canopen.sdo import SdoAbortedError

from gatewayd import __version__
from gatewayd.commands import COMMANDS, CommandError, CommandErrorKind, Gateway
from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs import can_bus
from gatewayd.outputs.base import GatewayStatus, Output, Snapshot
from gatewayd.outputs.canopen.od import (
    BY_INDEX,
    ENUM_KEYS,
    ERROR_HISTORY_LEN,
    LOAD_SIGNATURE,
    RES,
    SAVE_SIGNATURE,
    TYPE_BITS,
    TYPE_RANGE,
    Entry,
    build_od,
    mappable,
    parse_mapping,
)
from gatewayd.outputs.canopen.settings import TRANSMISSION_TYPES, CanOpenSettings, TpdoSettings
from gatewayd.profiles.canopen_objects import EMCY_PROFILE_TRIP, profile_raw, profile_trip

log = logging.getLogger("gatewayd.canopen")

# SDO abort codes (CiA 301)
ABORT_READ_ONLY = 0x06010002
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_NO_OBJECT = 0x06020000
ABORT_NO_SUB = 0x06090011
ABORT_VALUE = 0x06090030
ABORT_TOO_HIGH = 0x06090031
ABORT_TOO_LOW = 0x06090032
ABORT_STORE = 0x08000020  # data cannot be transferred or stored (also: wrong signature)
ABORT_STATE = 0x08000022  # not in the present device state
ABORT_GENERAL = 0x08000000

# EMCY codes and the error register bits they set
ERR_GENERIC, ERR_TEMPERATURE, ERR_COMMUNICATION, ERR_PROFILE, ERR_MANUFACTURER = 0x01, 0x08, 0x10, 0x20, 0x80
EMCY_SENSOR = 0xFF01  # sensor fault or stale data (as Baumer: internal sensor error)
EMCY_CALIBRATION = 0xFF02
EMCY_TEMPERATURE = 0x4200
EMCY_ALARM_LONG = 0x5010  # longitudinal slope beyond the 2300h.1 limit (ifm: X out of range)
EMCY_ALARM_LAT = 0x5020
EMCY_BUS_RECOVERED = 0x8140
EMCY_BITS = {EMCY_SENSOR: ERR_MANUFACTURER, EMCY_CALIBRATION: ERR_MANUFACTURER,
             EMCY_TEMPERATURE: ERR_TEMPERATURE, EMCY_ALARM_LONG: ERR_PROFILE, EMCY_ALARM_LAT: ERR_PROFILE,
             EMCY_BUS_RECOVERED: ERR_COMMUNICATION}
EMCY_BITS[EMCY_PROFILE_TRIP] = ERR_PROFILE  # any [profiles] alarm at trip (docs/profiles.md)

PARK_S = 2.0  # s a stopped node's state waits for its replacement (an output rebuild)
INT16_NA, INT32_NA = 0x7FFF, 0x7FFFFFFF  # slope objects when the angle is not available (NaN)


class NmtState(enum.IntEnum):
    BOOTUP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


@dataclass(slots=True)
class Tpdo:
    """The running parameters and trigger state of one TPDO."""

    n: int
    cob_id: int  # full 1800h.1 value: bit 31 = not valid
    trans_type: int
    inhibit_100us: int
    event_timer_ms: int
    threshold: int
    mapping: list[int]  # 1A00h entries (index << 16 | sub << 8 | bits), all 8
    count: int
    # trigger state
    sync_counter: int = 0
    last_sent: float = -math.inf  # monotonic
    last_values: tuple[int, ...] | None = None
    next_event: float = math.inf
    pending: bool = False  # a change of state waits for the inhibit time
    sent: int = 0

    @property
    def valid(self) -> bool:
        return not self.cob_id & 0x80000000

    @property
    def can_id(self) -> int:
        return self.cob_id & 0x7FF

    def entries(self) -> list[tuple[int, int, int]]:
        return [(m >> 16, (m >> 8) & 0xFF, m & 0xFF) for m in self.mapping[:self.count]]


def default_cob(n: int, node_id: int) -> int:
    return (0x180, 0x280, 0x380, 0x480)[n] + node_id


def tpdo_from_settings(n: int, s: TpdoSettings, node_id: int) -> Tpdo:
    cob = (s.cob_id or default_cob(n, node_id)) | (0 if s.enabled else 0x80000000)
    mapping = []
    for text in s.mapping:
        index, sub = parse_mapping(text)
        mapping.append(index << 16 | sub << 8 | TYPE_BITS[mappable(index, sub).type])
    count = len(mapping)
    mapping += [0] * (8 - count)
    return Tpdo(n, cob, s.transmission_type, s.inhibit_time_100us, s.event_timer_ms, s.change_threshold,
                mapping, count)


def check_tpdo_settings(n: int, s: TpdoSettings) -> str | None:
    """What is wrong with a [outputs.canopen.tpdoN] table (for the config rule), None if fine."""
    total = 0
    if len(s.mapping) > 8:
        return f"at most 8 mapped objects (got {len(s.mapping)})"
    for text in s.mapping:
        try:
            index, sub = parse_mapping(text)
            total += TYPE_BITS[mappable(index, sub).type]
        except ValueError as exc:
            return str(exc)
    if total > 64:
        return (f"mapped objects of at most 64 bits (8 bytes) in one PDO; {', '.join(s.mapping)} is "
                f"{total} bits")
    return None


@dataclass(slots=True)
class Comm:
    """The communication parameters of the running node (what reset communication restores)."""

    heartbeat_ms: int
    sync_cob_id: int
    emcy_inhibit_100us: int
    error_behaviour: int
    tpdos: list[Tpdo]

    @classmethod
    def from_settings(cls, s: CanOpenSettings) -> Comm:
        return cls(s.heartbeat_ms, s.sync_cob_id, s.emcy_inhibit_100us, s.error_behaviour,
                   [tpdo_from_settings(i, t, s.node_id) for i, t in enumerate(s.tpdos())])

    def as_config(self, node_id: int) -> dict[str, Any]:
        """The ``outputs.canopen.*`` keys that store these parameters (1010h "save")."""
        out: dict[str, Any] = {
            "outputs.canopen.heartbeat_ms": self.heartbeat_ms,
            "outputs.canopen.sync_cob_id": self.sync_cob_id & 0x7FF,
            "outputs.canopen.emcy_inhibit_100us": self.emcy_inhibit_100us,
            "outputs.canopen.error_behaviour": self.error_behaviour,
        }
        for t in self.tpdos:
            p = f"outputs.canopen.tpdo{t.n + 1}."
            out[p + "enabled"] = t.valid
            out[p + "cob_id"] = 0 if t.can_id == default_cob(t.n, node_id) else t.can_id
            out[p + "transmission_type"] = t.trans_type
            out[p + "inhibit_time_100us"] = t.inhibit_100us
            out[p + "event_timer_ms"] = t.event_timer_ms
            out[p + "mapping"] = [f"{i:04X}" if s == 0 else f"{i:04X}.{s:X}" for i, s, _ in t.entries()]
        return out


@dataclass(slots=True)
class Parked:
    """What a stopped node leaves for its replacement: the device keeps its NMT state across a rebuild."""

    when: float
    state: NmtState
    history: list[int]
    active: dict[int, int]
    settings_comm: dict[str, Any]
    comm: Comm


_PARKED: dict[tuple[str, str, int], Parked] = {}


class CommandCall:
    """Runs command-layer coroutines from the Notifier thread (or directly in tests without a loop)."""

    def __init__(self, gateway: Gateway | None) -> None:
        self.gateway = gateway

    def __call__(self, make: Callable[[Gateway], Any], timeout: float = 5.0) -> Any:
        if self.gateway is None:
            raise CommandError(CommandErrorKind.FAILED, "node not bound to a gateway")
        return self.gateway.call_threadsafe(make(self.gateway), timeout)


def _pack(typ: int, value: int) -> bytes:
    fmt = {8: "B", 16: "H", 32: "I"}[TYPE_BITS[typ]]
    lo, hi = TYPE_RANGE[typ]
    value = min(max(int(value), lo), hi)
    if value < 0:
        value += 1 << TYPE_BITS[typ]
    return struct.pack("<" + fmt, value)


def _rounded(x: float, scale: float, na: int) -> int:
    return na if not math.isfinite(x) else round(x * scale)



def _mapped_bits(mapping: int) -> int:
    """The bit length a PDO mapping entry (index << 16 | sub << 8 | bits) declares, after checking that the
    object is mappable (abort 0x06040041) and that the length is its type's (abort 0x06040042)."""
    index, sub, bits = mapping >> 16, (mapping >> 8) & 0xFF, mapping & 0xFF
    try:
        entry = mappable(index, sub)
    except ValueError:
        raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
    if bits != TYPE_BITS[entry.type]:
        raise SdoAbortedError(ABORT_PDO_LENGTH)
    return bits

class CanOpenDevice:
    """One CiA 410 node on a `SharedBus`; `update` feeds it results, `close` parks it."""

    def __init__(self, settings: CanOpenSettings, shared: can_bus.SharedBus,
                 gateway: Gateway | None, *, adopt: bool = True,
                 status: GatewayStatus | None = None) -> None:
        self.settings = settings
        self.status = status  # the newest pushed status (set by CanOpenOutput.publish)
        self.shared = shared
        self.gateway = gateway
        self.call = CommandCall(gateway)
        self.node_id = settings.node_id
        self.stats = can_bus.SendStats()
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self._closing = False
        self.state = NmtState.BOOTUP
        self.history: list[int] = []  # 1003h, newest first
        self.active: dict[int, int] = {}  # EMCY code -> manufacturer info (16 bit)
        self._emcy_queue: list[tuple[int, int, bytes]] = []
        self._emcy_last = -math.inf
        self._recoveries_seen = 0
        self._raw: dict[tuple[int, int], int] = {}
        self._fresh = False
        self._last_result: TiltResult | None = None
        self._calib: dict[str, Any] = {}
        self._heartbeat_next = math.inf
        self.received_sync = 0
        self.comm = Comm.from_settings(settings)
        self._hb_msg = can.Message(arbitration_id=0x700 + self.node_id, data=b"\x00", is_extended_id=False)

        self.od = build_od(self.node_id)
        self.node = canopen.LocalNode(self.node_id, self.od)
        self.network = canopen.Network(shared.bus)
        self.network.add_node(self.node)
        # take NMT and SDO dispatch from canopen: our state machine, SDO silent in STOPPED
        self.network.unsubscribe(0, self.node.nmt.on_command)
        self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        self.node._write_callbacks.remove(self.node.nmt.on_write)  # its own heartbeat task is not used
        self.network.subscribe(0, self._on_nmt)
        self.network.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        self._sync_id = self.comm.sync_cob_id & 0x7FF
        self.network.subscribe(self._sync_id, self._on_sync)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self._listener = _StandardFrames(self.network.listeners[0])

        parked = _PARKED.pop(self._park_key(), None) if adopt else None
        resume = parked is not None and time.monotonic() - parked.when < PARK_S
        if resume:
            assert parked is not None
            self.history, self.active = parked.history, parked.active
            if parked.settings_comm == Comm.from_settings(settings).as_config(self.node_id):
                self.comm = parked.comm  # the rebuild was not about communication: keep SDO changes
                self._resubscribe_sync()
        self._seed_from_status()
        shared.add_listener(self._listener)
        self._thread = threading.Thread(target=self._run, name=f"canopen-{self.node_id}", daemon=True)
        self._thread.start()
        if resume:
            assert parked is not None
            with self._lock:
                self._set_state(parked.state)
            log.info("CANopen node %d: resumed in %s after a rebuild", self.node_id, parked.state.name)
        else:
            self.boot()

    # --- lifecycle ---------------------------------------------------------------------------------

    def _park_key(self) -> tuple[str, str, int]:
        return (*self.shared.key, self.node_id)

    def close(self, park: bool = True) -> None:
        """Stop sending; leave the state for a replacement started within PARK_S."""
        with self._lock:
            self._closing = True
            if park:
                _PARKED[self._park_key()] = Parked(time.monotonic(), self.state, self.history, self.active,
                                                   Comm.from_settings(self.settings).as_config(self.node_id),
                                                   self.comm)
        self._wake.set()
        self.shared.remove_listener(self._listener)
        self._thread.join(1.0)

    def boot(self) -> None:
        """Power-on / reset: boot-up frame, then PRE-OPERATIONAL (or OPERATIONAL with start_operational)."""
        with self._lock:
            self.state = NmtState.BOOTUP
            self._send(0x700 + self.node_id, b"\x00")
            self._set_state(NmtState.OPERATIONAL if self.settings.start_operational
                            else NmtState.PRE_OPERATIONAL)
        log.info("CANopen node %d: boot-up, %s", self.node_id, self.state.name)

    def _set_state(self, new: NmtState) -> None:
        old, self.state = self.state, new
        now = time.monotonic()
        if self._heartbeat_next == math.inf or old == NmtState.BOOTUP:
            self._heartbeat_next = now + self.comm.heartbeat_ms / 1000 if self.comm.heartbeat_ms else math.inf
        for t in self.comm.tpdos:
            t.sync_counter = 0
            t.pending = False
            t.last_values = None if new == NmtState.OPERATIONAL and old != NmtState.OPERATIONAL \
                else t.last_values
            t.next_event = now + t.event_timer_ms / 1000 if new == NmtState.OPERATIONAL and \
                t.event_timer_ms and t.trans_type >= 254 else math.inf
        if new == NmtState.OPERATIONAL and old != NmtState.OPERATIONAL:
            self._fresh = True  # change-of-state PDOs send their first frame at once
        self._wake.set()

    def _resubscribe_sync(self) -> None:
        new = self.comm.sync_cob_id & 0x7FF
        if new != self._sync_id:
            self.network.unsubscribe(self._sync_id, self._on_sync)
            self._sync_id = new
            self.network.subscribe(new, self._on_sync)

    # --- data --------------------------------------------------------------------------------------

    def _seed_from_status(self) -> None:
        status = self.status
        if status is None:
            return
        self._calib = dict(status.calibration)
        if status.last_result is not None:
            self.update(status.last_result)

    def update(self, r: TiltResult) -> None:
        """A new result: data store, alarms/EMCY, and wake the timer thread for change of state."""
        res = self._resolution()
        raw = {
            (0x6010, 0): _rounded(r.slope_long_deg, 1000 / res, INT16_NA),
            (0x6020, 0): _rounded(r.slope_lat_deg, 1000 / res, INT16_NA),
            (0x6110, 0): _rounded(r.slope_long_deg, 1000 / res, INT32_NA),
            (0x6120, 0): _rounded(r.slope_lat_deg, 1000 / res, INT32_NA),
            (0x2100, 1): _rounded(r.temperature_c, 100, INT16_NA),
            (0x2100, 2): _rounded(r.pitch_deg, 1000, INT32_NA),
            (0x2100, 3): _rounded(r.roll_deg, 1000, INT32_NA),
            (0x2100, 4): int(r.valid),
            (0x2100, 5): _rounded(r.error_deg, 1000, 0xFFFF),
            (0x2100, 6): int(r.flags) & 0xFFFFFFFF,
            (0x2100, 7): r.sample_count & 0xFFFFFFFF,
        }
        if self.status is not None:  # the daemon's status pushed with this result
            self._calib = self.status.calibration
        quality = ("UNKNOWN", "POOR", "OK", "GOOD")
        q = str(self._calib.get("quality", "UNKNOWN")).upper()
        raw[(0x2200, 3)] = quality.index(q) if q in quality else 0
        raw[(0x2200, 4)] = int(bool(self._calib.get("valid", False)))
        alarm = 0
        s = self.settings
        if 0 < s.alarm_long_deg < abs(r.slope_long_deg):  # NaN compares False: no alarm without a slope
            alarm |= 1
        if 0 < s.alarm_lat_deg < abs(r.slope_lat_deg):
            alarm |= 2
        raw[(0x2300, 3)] = alarm
        raw.update(profile_raw(r))  # 2400h: [profiles] alarms and quantities
        errors = {
            # every invalidating sensor condition (a saturated or stuck reading is as wrong as no reading)
            EMCY_SENSOR: bool(r.flags & (ResultFlag.SENSOR_FAULT | ResultFlag.STALE | ResultFlag.SATURATED
                                         | ResultFlag.STUCK)),
            EMCY_CALIBRATION: bool(r.flags & ResultFlag.CALIBRATION_INVALID),
            EMCY_TEMPERATURE: bool(r.flags & ResultFlag.TEMPERATURE_RANGE),
            EMCY_ALARM_LONG: bool(alarm & 1),
            EMCY_ALARM_LAT: bool(alarm & 2),
            EMCY_PROFILE_TRIP: profile_trip(r),
        }
        with self._lock:
            self._last_result = r
            for code, on in errors.items():
                if on and code not in self.active:
                    self._raise_error(code, int(r.flags) & 0xFFFF)
                elif not on and code in self.active:
                    self._clear_error(code)
            raw[(0x1001, 0)] = self.error_register()
            self._raw.update(raw)
            store = self.node.data_store
            for (index, sub), value in raw.items():
                store.setdefault(index, {})[sub] = _pack(self._entry(index, sub).type, value)
            self._fresh = True
        self._wake.set()

    def _resolution(self) -> int:
        return self.settings.resolution

    def _entry(self, index: int, sub: int) -> Entry:
        e = BY_INDEX[index].entry(sub)
        assert e is not None
        return e

    # --- EMCY and error register -------------------------------------------------------------------

    def error_register(self) -> int:
        bits = 0
        for code in self.active:
            bits |= EMCY_BITS.get(code, 0) | ERR_GENERIC
        return bits

    def _raise_error(self, code: int, info: int = 0) -> None:
        self.active[code] = info
        self.history.insert(0, (info << 16 | code) & 0xFFFFFFFF)
        del self.history[ERROR_HISTORY_LEN:]
        self._queue_emcy(code, info.to_bytes(2, "little") + b"\x00\x00\x00")
        log.warning("CANopen node %d: EMCY %04Xh raised", self.node_id, code)

    def _clear_error(self, code: int) -> None:
        self.active.pop(code, None)
        self._queue_emcy(0x0000, code.to_bytes(2, "little") + b"\x00\x00\x00")  # which error cleared
        log.info("CANopen node %d: EMCY %04Xh cleared", self.node_id, code)

    def _queue_emcy(self, code: int, extra: bytes) -> None:
        self._emcy_queue.append((code, self.error_register(), extra))
        self._wake.set()

    def _emcy_due(self, now: float) -> float:
        """Send queued EMCYs the 1015h inhibit time allows; the next due time."""
        gap = self.comm.emcy_inhibit_100us / 10_000
        while self._emcy_queue and self.state in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            if now - self._emcy_last < gap:
                return self._emcy_last + gap
            code, register, extra = self._emcy_queue.pop(0)
            self._send(0x80 + self.node_id, struct.pack("<HB5s", code, register, extra))
            self._emcy_last = now
        return math.inf

    # --- sending -----------------------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> bool:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, check=True)
        return self.shared.send(msg, self.stats)

    def _pdo_data(self, t: Tpdo) -> tuple[bytes, tuple[int, ...]]:
        data = bytearray()
        values = []
        for index, sub, bits in t.entries():
            v = self._raw.get((index, sub), 0)
            values.append(v)
            data += _pack(self._entry(index, sub).type, v)[:bits // 8]
        return bytes(data), tuple(values)

    def _send_pdo(self, t: Tpdo, now: float) -> None:
        data, values = self._pdo_data(t)
        if self._send(t.can_id, data):
            t.sent += 1
        t.last_sent, t.last_values, t.pending = now, values, False
        if t.event_timer_ms and t.trans_type >= 254:
            t.next_event = now + t.event_timer_ms / 1000

    def _changed(self, t: Tpdo) -> bool:
        if t.threshold <= 0:
            return False
        _, values = self._pdo_data(t)
        if t.last_values is None:
            return True
        return any(abs(a - b) >= t.threshold for a, b in zip(values, t.last_values, strict=True))

    def _run(self) -> None:
        """The timer thread: heartbeat, event timers, change of state with inhibit, EMCY, bus supervision."""
        while True:
            with self._lock:
                if self._closing:
                    return
                now = time.monotonic()
                deadline = self._tick(now)
            timeout = max(0.0, min(deadline - time.monotonic(), 0.5))
            if self._wake.wait(timeout):
                self._wake.clear()

    def _tick(self, now: float) -> float:
        nxt = math.inf
        if now >= self._heartbeat_next:
            self._hb_msg.data = bytearray([int(self.state)])
            self.shared.send(self._hb_msg, self.stats)
            hb = self.comm.heartbeat_ms / 1000
            if not hb:
                self._heartbeat_next = math.inf
            else:  # keep the cadence; after a stall, restart it rather than send a burst
                late = now - self._heartbeat_next >= hb
                self._heartbeat_next = now + hb if late else self._heartbeat_next + hb
        nxt = min(nxt, self._heartbeat_next)
        nxt = min(nxt, self._emcy_due(now))
        fresh, self._fresh = self._fresh, False
        if self.state == NmtState.OPERATIONAL:
            for t in self.comm.tpdos:
                if not t.valid or t.trans_type < 254 or t.count == 0:
                    continue
                if fresh and not t.pending and self._changed(t):
                    t.pending = True
                if t.pending or now >= t.next_event:
                    ready = t.last_sent + t.inhibit_100us / 10_000
                    if now >= ready:
                        self._send_pdo(t, now)
                    else:
                        t.pending = True
                        nxt = min(nxt, ready)
                nxt = min(nxt, t.next_event)
        self._supervise_bus()
        return nxt

    def _supervise_bus(self) -> None:
        if self.stats.failing and self.state == NmtState.OPERATIONAL and self.comm.error_behaviour != 1:
            new = NmtState.PRE_OPERATIONAL if self.comm.error_behaviour == 0 else NmtState.STOPPED
            log.error("CANopen node %d: CAN send errors in OPERATIONAL: going to %s (1029h.1 = %d)",
                      self.node_id, new.name, self.comm.error_behaviour)
            self._set_state(new)
        if self.stats.recoveries != self._recoveries_seen:
            self._recoveries_seen = self.stats.recoveries
            self.history.insert(0, EMCY_BUS_RECOVERED)
            del self.history[ERROR_HISTORY_LEN:]
            register = self.error_register() | ERR_COMMUNICATION | ERR_GENERIC
            self._emcy_queue.append((EMCY_BUS_RECOVERED, register, b"\x00" * 5))
            self._emcy_queue.append((0x0000, self.error_register(), EMCY_BUS_RECOVERED.to_bytes(2, "little")
                                     + b"\x00\x00\x00"))

    # --- NMT, SDO, SYNC (Notifier thread) ----------------------------------------------------------

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        with self._lock:
            if self._closing:
                return
            if cmd == 0x01:
                self._set_state(NmtState.OPERATIONAL)
            elif cmd == 0x02:
                self._set_state(NmtState.STOPPED)
            elif cmd == 0x80:
                self._set_state(NmtState.PRE_OPERATIONAL)
            elif cmd in (0x81, 0x82):
                # both reload the stored communication parameters (this table, i.e. file + saved
                # parameters); reset node also clears the error history (application reset)
                self.comm = Comm.from_settings(self.settings)
                self._resubscribe_sync()
                if cmd == 0x81:
                    self.history.clear()
                self._heartbeat_next = math.inf
                self.boot()
            else:
                return
        log.info("CANopen node %d: NMT %02Xh -> %s", self.node_id, cmd, self.state.name)

    def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.state == NmtState.STOPPED or self._closing:
            return  # CiA 301: no SDO in STOPPED
        self.node.sdo.on_request(can_id, data, timestamp)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self._lock:
            self.received_sync += 1
            if self.state != NmtState.OPERATIONAL or self._closing:
                return
            now = time.monotonic()
            for t in self.comm.tpdos:
                if not t.valid or t.trans_type > 240 or t.count == 0:
                    continue
                if t.trans_type == 0:
                    _, values = self._pdo_data(t)
                    if values != t.last_values:
                        self._send_pdo(t, now)
                    continue
                t.sync_counter += 1
                if t.sync_counter >= t.trans_type:
                    t.sync_counter = 0
                    self._send_pdo(t, now)

    # --- SDO read/write callbacks --------------------------------------------------------------------

    def _on_read(self, index: int, subindex: int, od: Any) -> Any:
        obj = BY_INDEX.get(index)
        e = obj.entry(subindex) if obj else None
        if e is None:
            return None
        if e.comm:
            return self._comm_value(e.comm)
        if e.key:
            return self._key_value(e)
        src = e.source
        if src == "hardware_version":
            return self._status_text(lambda s: s.chip.upper())
        if src == "software_version":
            return __version__
        if src == "vendor_id":
            return self.settings.vendor_id
        if src == "product_code":
            return self.settings.product_code
        if src == "revision":
            major, minor = ([int(p) for p in __version__.split(".")[:2]] + [0, 0])[:2]
            return major << 16 | minor
        if src == "serial_number":
            return self.settings.serial_number or self._status_text(
                lambda s: zlib.crc32(s.gateway_id.encode()), 0)
        if src == "calibration_state":
            return str(self._calib.get("state", "unknown"))
        if src in ("preset_lon", "preset_lat", "calibration_command"):
            return None  # the last value written (data store), 0 before
        if (index, subindex) == (0x1001, 0):
            with self._lock:
                return self.error_register()
        return None  # measured values: the data store

    def _status_text(self, f: Callable[[Any], Any], default: Any = "") -> Any:
        if self.status is None:
            return default
        try:
            return f(self.status)
        except Exception:
            return default

    def _comm_value(self, name: str) -> int:
        c = self.comm
        with self._lock:
            if name == "heartbeat":
                return c.heartbeat_ms
            if name == "sync_cob_id":
                return c.sync_cob_id & 0x7FF
            if name == "emcy_cob_id":
                return 0x80 + self.node_id
            if name == "emcy_inhibit":
                return c.emcy_inhibit_100us
            if name == "error_behaviour":
                return c.error_behaviour
            if name.startswith(("store.", "restore.")):
                return 1  # saves/restores on command
            if name == "errors.count":
                return len(self.history)
            if name.startswith("errors."):
                i = int(name.split(".")[1])
                return self.history[i - 1] if i <= len(self.history) else 0
            pdo, _, what = name.partition(".")
            t = c.tpdos[int(pdo[4:])]
            if what == "cob_id":
                return t.cob_id | 0x40000000  # no RTR
            if what == "transmission_type":
                return t.trans_type
            if what == "inhibit":
                return t.inhibit_100us
            if what == "event_timer":
                return t.event_timer_ms
            if what == "count":
                return t.count
            return t.mapping[int(what[3:]) - 1]

    def _key_value(self, e: Entry) -> int:
        cfg = self._config()
        if e.key.endswith(".invert"):
            return 0b10 | int(bool(_get(cfg, e.key)))
        value = _get(cfg, e.key)
        if e.key in ENUM_KEYS:
            return ENUM_KEYS[e.key].index(value)
        scale = 1000 / self._resolution() if e.scale == RES else float(e.scale)
        return round(float(value) * scale)

    def _config(self) -> Any:
        if self.gateway is None:
            from gatewayd.config.schema import Config
            return replace(Config(), outputs=replace(Config().outputs, canopen=self.settings))
        return self.gateway.config()

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        obj = BY_INDEX.get(index)
        e = obj.entry(subindex) if obj else None
        if e is None:
            return
        value = od.decode_raw(data)
        if isinstance(value, int):
            if e.low is not None and value < e.low:
                raise SdoAbortedError(ABORT_TOO_LOW)
            if e.high is not None and value > e.high:
                raise SdoAbortedError(ABORT_TOO_HIGH)
            if e.choices and value not in e.choices:
                raise SdoAbortedError(ABORT_VALUE)
        if e.comm:
            self._write_comm(e.comm, value)
        elif e.key:
            self._write_key(e, value)
        elif e.source in ("preset_lon", "preset_lat"):
            axis = "longitudinal" if e.source == "preset_lon" else "lateral"
            self._preset(axis, value * self._resolution() / 1000)
        elif e.source == "calibration_command":
            self._calibration_command(value)

    def _run_command(self, make: Callable[[Gateway], Any],
                     limits: tuple[float | None, float | None] = (None, None),
                     value: float | None = None) -> Any:
        try:
            return self.call(make)
        except CommandError as exc:
            log.warning("CANopen node %d: SDO write refused: %s", self.node_id, exc)
            if exc.kind is CommandErrorKind.INVALID_VALUE:
                lo, hi = limits
                if value is not None and hi is not None and value > hi:
                    raise SdoAbortedError(ABORT_TOO_HIGH) from None
                if value is not None and lo is not None and value < lo:
                    raise SdoAbortedError(ABORT_TOO_LOW) from None
                raise SdoAbortedError(ABORT_VALUE) from None
            if exc.kind is CommandErrorKind.DENIED:
                raise SdoAbortedError(ABORT_STATE) from None
            if exc.kind is CommandErrorKind.UNKNOWN:
                raise SdoAbortedError(ABORT_STORE) from None
            raise SdoAbortedError(ABORT_STORE) from None
        except TimeoutError:
            log.error("CANopen node %d: command layer did not answer in time", self.node_id)
            raise SdoAbortedError(ABORT_GENERAL) from None

    def _write_key(self, e: Entry, raw: Any) -> None:
        key = e.key
        if key.endswith(".invert"):
            value: Any = bool(raw & 1)  # bit 1 (scaling): always on, the written value is ignored
        elif key in ENUM_KEYS:
            choices = ENUM_KEYS[key]
            if not 0 <= raw < len(choices):
                raise SdoAbortedError(ABORT_TOO_HIGH if raw >= len(choices) else ABORT_TOO_LOW)
            value = choices[raw]
        elif e.scale == RES:
            value = raw * self._resolution() / 1000
        elif key == "outputs.canopen.resolution" or float(e.scale) == 1.0:
            value = int(raw)
        else:
            value = raw / float(e.scale)
        meta = _key_meta(key)
        number = value if isinstance(value, float | int) and not isinstance(value, bool) else None
        self._run_command(lambda g: g.set_config({key: value}, source=f"CANopen SDO {key}"),
                          (meta.get("min"), meta.get("max")), number)

    def _preset(self, axis: str, value_deg: float) -> None:
        """6012h/6022h: the named command `preset` if registered, else the CiA 410 arithmetic here."""
        if "preset" in COMMANDS:
            self._run_command(lambda g: g.command("preset", {"axis": axis, "value_deg": value_deg},
                                                  source="CANopen SDO preset"))
            return
        r = self._last_result
        current = getattr(r, "slope_long_deg" if axis == "longitudinal" else "slope_lat_deg", math.nan) \
            if r is not None else math.nan
        if not math.isfinite(current):
            raise SdoAbortedError(ABORT_STATE)  # no valid slope to preset against
        offset = _get(self._config(), f"slope.{axis}.offset_deg")
        new = round(value_deg - current + offset, 6)
        meta = _key_meta(f"slope.{axis}.offset_deg")
        key = f"slope.{axis}.offset_deg"
        self._run_command(lambda g: g.set_config({key: new}, source="CANopen SDO preset"),
                          (meta.get("min"), meta.get("max")), new)

    def _calibration_command(self, code: int) -> None:
        if code == 0:
            return
        name, args = {
            1: ("calibration_start", {"method": "runtime"}),
            2: ("calibration_stop", {}),
            3: ("calibration_reset", {}),
            4: ("zero_set", {"axis": "both"}),
            5: ("zero_set", {"axis": "longitudinal"}),
            6: ("zero_set", {"axis": "lateral"}),
        }[code]
        if name == "zero_set" and name not in COMMANDS:
            for axis in ("longitudinal", "lateral"):
                if args["axis"] in ("both", axis):
                    self._preset(axis, 0.0)
            return
        self._run_command(lambda g: g.command(name, args, source="CANopen SDO 2200h"))

    def _write_comm(self, name: str, value: int) -> None:
        if name.startswith("store."):
            if value != SAVE_SIGNATURE:
                raise SdoAbortedError(ABORT_STORE)
            self._save(name in ("store.all", "store.communication"))
            return
        if name.startswith("restore."):
            if value != LOAD_SIGNATURE:
                raise SdoAbortedError(ABORT_STORE)
            self._run_command(lambda g: g.restore_parameters(source="CANopen 1011h"))
            return
        with self._lock:
            c = self.comm
            if name == "errors.count":
                self.history.clear()  # only 0 passes the range check
            elif name == "heartbeat":
                c.heartbeat_ms = value
                self._heartbeat_next = time.monotonic() if value else math.inf
            elif name == "sync_cob_id":
                if value & 0x40000000:
                    raise SdoAbortedError(ABORT_VALUE)  # we do not produce SYNC
                if value & 0x7FF == 0 or value & 0x20000000:
                    raise SdoAbortedError(ABORT_VALUE)
                c.sync_cob_id = value & 0x7FF
                self._resubscribe_sync()
            elif name == "emcy_cob_id":
                if value != 0x80 + self.node_id:
                    raise SdoAbortedError(ABORT_VALUE)  # fixed at 80h + node-ID (no "EMCY invalid" bit)
            elif name == "emcy_inhibit":
                c.emcy_inhibit_100us = value
            elif name == "error_behaviour":
                c.error_behaviour = value
            elif name.startswith("tpdo"):
                self._write_tpdo(name, value)
            self._wake.set()

    def _write_tpdo(self, name: str, value: int) -> None:
        pdo, _, what = name.partition(".")
        t = self.comm.tpdos[int(pdo[4:])]
        now = time.monotonic()
        if what == "cob_id":
            if value & 0x20000000 or value & 0x1FFFF800:
                raise SdoAbortedError(ABORT_VALUE)  # 29-bit CAN-IDs are not supported
            if t.valid and not value & 0x80000000 and (value & 0x7FF) != t.can_id:
                raise SdoAbortedError(ABORT_VALUE)  # CiA 301: change the CAN-ID only while not valid
            if not value & 0x80000000 and t.count == 0:
                pass  # valid with nothing mapped: allowed, sends nothing
            t.cob_id = value & 0x800007FF
            t.next_event = now + t.event_timer_ms / 1000 if t.event_timer_ms and t.trans_type >= 254 \
                and self.state == NmtState.OPERATIONAL else math.inf
            t.last_values = None
        elif what == "transmission_type":
            if value not in TRANSMISSION_TYPES:
                raise SdoAbortedError(ABORT_VALUE)  # 241-251 reserved, 252/253 RTR not supported
            t.trans_type, t.sync_counter = value, 0
            t.next_event = now + t.event_timer_ms / 1000 if t.event_timer_ms and value >= 254 \
                and self.state == NmtState.OPERATIONAL else math.inf
        elif what == "inhibit":
            t.inhibit_100us = value
        elif what == "event_timer":
            t.event_timer_ms = value
            t.next_event = now + value / 1000 if value and t.trans_type >= 254 and \
                self.state == NmtState.OPERATIONAL else math.inf
        elif what == "count":
            if self.state != NmtState.PRE_OPERATIONAL:
                raise SdoAbortedError(ABORT_STATE)
            total = 0
            for m in t.mapping[:value]:
                total += _mapped_bits(m)
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            t.count = value
            t.last_values = None
        else:  # mapN
            if self.state != NmtState.PRE_OPERATIONAL:
                raise SdoAbortedError(ABORT_STATE)
            if t.count != 0:
                raise SdoAbortedError(ABORT_STATE)  # CiA 301: set sub 0 to 0 before changing entries
            if value:
                obj = BY_INDEX.get(value >> 16)
                if obj is None or obj.entry((value >> 8) & 0xFF) is None:
                    raise SdoAbortedError(ABORT_NO_OBJECT)
                _mapped_bits(value)
            t.mapping[int(what[3:]) - 1] = value

    def _save(self, communication: bool) -> None:
        """1010h "save": communication parameters into this table (sub 1/2), then the command layer's save."""
        changes = self.comm.as_config(self.node_id) if communication else {}
        current = Comm.from_settings(self.settings).as_config(self.node_id)
        changes = {k: v for k, v in changes.items() if current.get(k) != v}

        async def save(g: Gateway) -> None:
            if changes:
                await g.set_config(changes, source="CANopen 1010h")
            await g.save_parameters(source="CANopen 1010h")

        self._run_command(save)

    # --- health ------------------------------------------------------------------------------------

    def problem(self) -> str | None:
        err = self.shared.notifier_error()
        if err:
            return err
        if not self._thread.is_alive() and not self._closing:
            return "CANopen timer thread died"
        if self.stats.failing:
            return self.stats.last_error
        return None


class _StandardFrames(can.Listener):
    """canopen's MessageListener, fed 11-bit frames only (J1939 shares the bus)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_extended_id:
            self.inner.on_message_received(msg)

    def stop(self) -> None:
        pass


def _get(cfg: Any, key: str) -> Any:
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _key_meta(key: str) -> Mapping[str, Any]:
    """The schema metadata (min/max) of a config key, to tell 'too high' from 'too low'."""
    from gatewayd.config.schema import Config

    cls: Any = Config
    parts = key.split(".")
    for i, part in enumerate(parts):
        f = {x.name: x for x in fields(cls)}.get(part)
        if f is None:
            return {}
        if i == len(parts) - 1:
            return f.metadata
        cls = f.default_factory  # a section: its dataclass
    return {}





class CanOpenOutput(Output):
    """``[outputs.canopen]``: the daemon's handle on one `CanOpenDevice` and its shared bus."""

    name = "canopen"

    def __init__(self, settings: CanOpenSettings) -> None:
        super().__init__()
        self.settings = settings
        self.shared: can_bus.SharedBus | None = None
        self.device: CanOpenDevice | None = None

    async def start(self) -> None:
        s = self.settings
        self.shared = can_bus.acquire(s.interface, s.channel, s.bitrate, s.open_delay_s)
        try:
            self.device = CanOpenDevice(s, self.shared, self.gateway, status=self.last_status)
        except Exception:
            can_bus.release(self.shared, linger_s=0)
            self.shared = None
            raise
        self._health.ok = True
        log.info("CANopen node %d on %s (EDS: docs/gatewayd.eds)", s.node_id, self.shared.describe())

    async def publish(self, snapshot: Snapshot) -> None:
        self.last_snapshot = snapshot
        if self.device is None:
            return
        self.device.status = snapshot.status
        self.device.update(snapshot.result)
        problem = self.device.problem()
        h = self._health
        h.errors = self.device.stats.errors
        h.ok = problem is None
        if problem:
            h.last_error = problem

    async def stop(self) -> None:
        if self.device is not None:
            self.device.close(park=True)
            self.device = None
        if self.shared is not None:
            can_bus.release(self.shared)
            self.shared = None
