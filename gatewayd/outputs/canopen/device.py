"""The CiA 410 inclinometer device: what canopen 2.4.1's LocalNode lacks, built on its SDO server.

canopen gives an SDO server and a data store; the rest is here and beside it (see docs/canopen.md):

- NMT state machine (this module): boot-up frame, PRE-OPERATIONAL, OPERATIONAL, STOPPED; reset node
  and reset communication end in a fresh boot-up (communication parameters back to the stored ones,
  `comm.py`); SDO is not answered in STOPPED; heartbeat 1017h from our own timer thread (supervised,
  never a silently dead python-can periodic task).
- TPDOs (`pdo.py`; canopen's PDO classes are not used): only in OPERATIONAL; transmission type 0 (on
  SYNC after a change), 1-240 (every n-th SYNC), 254/255 (event timer, change of state with inhibit
  time); SDO writes to 1800h-1803h / 1A00h-1A03h reconfigure the running PDOs.
- The data store holds the latest measured values (written for every result), so an SDO read of
  6010h is the current slope; status objects show the status the daemon pushed with the result.
- EMCY (`emcy.py`) with 1001h/1003h bookkeeping and the 1015h inhibit time.
- SDO reads and writes (`sdo.py`), through the command layer.

Threads: canopen calls SDO/NMT/SYNC handlers from the shared bus's Notifier thread; one timer
thread per node sends heartbeat, event-timer, change-of-state and EMCY frames; `update` runs on the
daemon's event loop and only stores values and wakes the timer thread, so CAN trouble never blocks it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import can
import canopen

from gatewayd.calibration.quality import quality_code
from gatewayd.commands import Gateway
from gatewayd.estimators.result import TiltResult
from gatewayd.outputs import can_bus
from gatewayd.outputs.base import GatewayStatus
from gatewayd.outputs.canopen import emcy
from gatewayd.outputs.canopen.comm import PARK_S, PARKED, Comm, NmtState, Parked
from gatewayd.outputs.canopen.od import BY_INDEX, Entry, build_od
from gatewayd.outputs.canopen.pdo import Tpdo, changed, pack, pdo_data
from gatewayd.outputs.canopen.profile_objects import profile_raw
from gatewayd.outputs.canopen.sdo import SdoHandlers
from gatewayd.outputs.canopen.settings import CanOpenSettings

log = logging.getLogger("gatewayd.canopen")

INT16_NA, INT32_NA = 0x7FFF, 0x7FFFFFFF  # slope objects when the angle is not available (NaN)


def _rounded(x: float, scale: float, na: int) -> int:
    return na if not math.isfinite(x) else round(x * scale)


class CanOpenDevice:
    """One CiA 410 node on a `SharedBus`; `update` feeds it results, `close` parks it."""

    def __init__(self, settings: CanOpenSettings, shared: can_bus.SharedBus,
                 gateway: Gateway | None, *, adopt: bool = True,
                 status: GatewayStatus | None = None) -> None:
        self.settings = settings
        self.status = status  # the newest pushed status (set by CanOpenOutput.publish)
        self.shared = shared
        self.gateway = gateway
        self.node_id = settings.node_id
        self.stats = can_bus.SendStats()
        self.lock = threading.RLock()
        self._wake = threading.Event()
        self._closing = False
        self.state = NmtState.BOOTUP
        self.emcy = emcy.EmcyProducer(self.node_id)
        self._recoveries_seen = 0
        self._raw: dict[tuple[int, int], int] = {}
        self._fresh = False
        self.heartbeat_next = math.inf
        self.received_sync = 0
        self.comm = Comm.from_settings(settings)
        self._hb_msg = can.Message(arbitration_id=0x700 + self.node_id, data=b"\x00", is_extended_id=False)
        self.sdo = SdoHandlers(self)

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
        self.node.add_read_callback(self.sdo.on_read)
        self.node.add_write_callback(self.sdo.on_write)
        self._listener = _StandardFrames(self.network.listeners[0])

        parked = PARKED.pop(self._park_key(), None) if adopt else None
        resume = parked is not None and time.monotonic() - parked.when < PARK_S
        if resume:
            assert parked is not None
            self.emcy.history, self.emcy.active = parked.history, parked.active
            if parked.settings_comm == self.stored_comm_config():
                self.comm = parked.comm  # the rebuild was not about communication: keep SDO changes
                self.resubscribe_sync()
        if status is not None and status.last_result is not None:
            self.update(status.last_result)
        shared.add_listener(self._listener)
        self._thread = threading.Thread(target=self._run, name=f"canopen-{self.node_id}", daemon=True)
        self._thread.start()
        if resume:
            assert parked is not None
            with self.lock:
                self._set_state(parked.state)
            log.info("CANopen node %d: resumed in %s after a rebuild", self.node_id, parked.state.name)
        else:
            self.boot()

    # --- lifecycle ---------------------------------------------------------------------------------

    @property
    def history(self) -> list[int]:
        """1003h, newest first."""
        return self.emcy.history

    def _park_key(self) -> tuple[str, str, int]:
        return (*self.shared.key, self.node_id)

    def stored_comm_config(self) -> dict[str, Any]:
        """The communication parameters of the settings (what reset communication returns to), as keys."""
        return Comm.from_settings(self.settings).as_config(self.node_id)

    def close(self, park: bool = True) -> None:
        """Stop sending; leave the state for a replacement started within PARK_S."""
        with self.lock:
            self._closing = True
            if park:
                PARKED[self._park_key()] = Parked(time.monotonic(), self.state, self.emcy.history,
                                                  self.emcy.active, self.stored_comm_config(), self.comm)
        self._wake.set()
        self.shared.remove_listener(self._listener)
        self._thread.join(1.0)

    def boot(self) -> None:
        """Power-on / reset: boot-up frame, then PRE-OPERATIONAL (or OPERATIONAL with start_operational)."""
        with self.lock:
            self.state = NmtState.BOOTUP
            self._send(0x700 + self.node_id, b"\x00")
            self._set_state(NmtState.OPERATIONAL if self.settings.start_operational
                            else NmtState.PRE_OPERATIONAL)
        log.info("CANopen node %d: boot-up, %s", self.node_id, self.state.name)

    def _set_state(self, new: NmtState) -> None:
        old, self.state = self.state, new
        now = time.monotonic()
        if self.heartbeat_next == math.inf or old == NmtState.BOOTUP:
            self.heartbeat_next = now + self.comm.heartbeat_ms / 1000 if self.comm.heartbeat_ms else math.inf
        entering = new == NmtState.OPERATIONAL and old != NmtState.OPERATIONAL
        for t in self.comm.tpdos:
            t.sync_counter = 0
            t.pending = False
            t.last_values = None if entering else t.last_values
            t.arm_timer(now, new == NmtState.OPERATIONAL)
        if entering:
            self._fresh = True  # change-of-state PDOs send their first frame at once
        self._wake.set()

    def resubscribe_sync(self) -> None:
        new = self.comm.sync_cob_id & 0x7FF
        if new != self._sync_id:
            self.network.unsubscribe(self._sync_id, self._on_sync)
            self._sync_id = new
            self.network.subscribe(new, self._on_sync)

    def wake(self) -> None:
        self._wake.set()

    # --- data --------------------------------------------------------------------------------------

    def update(self, r: TiltResult) -> None:
        """A new result: data store, alarms/EMCY, and wake the timer thread for change of state."""
        res = self.resolution()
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
        calib = self.status.calibration if self.status is not None else {}  # pushed with this result
        raw[(0x2200, 3)] = quality_code(calib.get("quality", "UNKNOWN"))
        raw[(0x2200, 4)] = int(bool(calib.get("valid", False)))
        alarm = emcy.limit_alarm(self.settings, r)
        raw[(0x2300, 3)] = alarm
        raw.update(profile_raw(r))  # 2400h: [profiles] alarms and quantities
        with self.lock:
            self.emcy.update(emcy.conditions(r, alarm), int(r.flags) & 0xFFFF)
            raw[(0x1001, 0)] = self.emcy.error_register()
            self._raw.update(raw)
            store = self.node.data_store
            for (index, sub), value in raw.items():
                store.setdefault(index, {})[sub] = pack(self._entry(index, sub).type, value)
            self._fresh = True
        self._wake.set()

    def resolution(self) -> int:
        return self.settings.resolution

    def error_register(self) -> int:
        return self.emcy.error_register()

    def _entry(self, index: int, sub: int) -> Entry:
        e = BY_INDEX[index].entry(sub)
        assert e is not None
        return e

    # --- sending (timer thread) ----------------------------------------------------------------------

    def _send(self, can_id: int, data: bytes) -> bool:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, check=True)
        return self.shared.send(msg, self.stats)

    def _send_pdo(self, t: Tpdo, now: float) -> None:
        data, values = pdo_data(t, self._raw)
        if self._send(t.can_id, data):
            t.sent += 1
        t.last_sent, t.last_values, t.pending = now, values, False
        if t.event_timer_ms and t.event_driven:
            t.next_event = now + t.event_timer_ms / 1000

    def _run(self) -> None:
        """The timer thread: heartbeat, event timers, change of state with inhibit, EMCY, bus supervision."""
        while True:
            with self.lock:
                if self._closing:
                    return
                now = time.monotonic()
                deadline = self._tick(now)
            timeout = max(0.0, min(deadline - time.monotonic(), 0.5))
            if self._wake.wait(timeout):
                self._wake.clear()

    def _tick(self, now: float) -> float:
        nxt = math.inf
        if now >= self.heartbeat_next:
            self._hb_msg.data = bytearray([int(self.state)])
            self.shared.send(self._hb_msg, self.stats)
            hb = self.comm.heartbeat_ms / 1000
            if not hb:
                self.heartbeat_next = math.inf
            else:  # keep the cadence; after a stall, restart it rather than send a burst
                late = now - self.heartbeat_next >= hb
                self.heartbeat_next = now + hb if late else self.heartbeat_next + hb
        nxt = min(nxt, self.heartbeat_next)
        may_send = self.state in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)
        nxt = min(nxt, self.emcy.due(now, may_send, self.comm.emcy_inhibit_100us, self._send))
        fresh, self._fresh = self._fresh, False
        if self.state == NmtState.OPERATIONAL:
            for t in self.comm.tpdos:
                if not t.valid or not t.event_driven or t.count == 0:
                    continue
                if fresh and not t.pending and changed(t, self._raw):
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
            self.emcy.bus_recovered()

    # --- NMT, SDO, SYNC (Notifier thread) ----------------------------------------------------------

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        with self.lock:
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
                self.resubscribe_sync()
                if cmd == 0x81:
                    self.emcy.history.clear()
                self.heartbeat_next = math.inf
                self.boot()
            else:
                return
        log.info("CANopen node %d: NMT %02Xh -> %s", self.node_id, cmd, self.state.name)

    def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.state == NmtState.STOPPED or self._closing:
            return  # CiA 301: no SDO in STOPPED
        self.node.sdo.on_request(can_id, data, timestamp)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            self.received_sync += 1
            if self.state != NmtState.OPERATIONAL or self._closing:
                return
            now = time.monotonic()
            for t in self.comm.tpdos:
                if not t.valid or t.trans_type > 240 or t.count == 0:
                    continue
                if t.trans_type == 0:
                    _, values = pdo_data(t, self._raw)
                    if values != t.last_values:
                        self._send_pdo(t, now)
                    continue
                t.sync_counter += 1
                if t.sync_counter >= t.trans_type:
                    t.sync_counter = 0
                    self._send_pdo(t, now)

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
