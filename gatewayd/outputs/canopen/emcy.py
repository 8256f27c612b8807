"""EMCY (CiA 301): which conditions raise which code, the error register 1001h, the history 1003h and
the queue the 1015h inhibit time drains; plus the node's own 2300h slope limits (EMCY 5010h/5020h).

The 2300h limits are the CiA 410 device's alarm outputs, kept beside the `[profiles]` alarms (EMCY
5030h) because PLC programs written for CiA 410 inclinometers set them over SDO.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable

from gatewayd.estimators.result import ResultFlag, TiltResult
from gatewayd.outputs.canopen.od import ERROR_HISTORY_LEN
from gatewayd.outputs.canopen.profile_objects import EMCY_PROFILE_TRIP, profile_trip
from gatewayd.outputs.canopen.settings import CanOpenSettings

log = logging.getLogger("gatewayd.canopen")

# error register bits (1001h)
ERR_GENERIC, ERR_TEMPERATURE, ERR_COMMUNICATION, ERR_PROFILE, ERR_MANUFACTURER = 0x01, 0x08, 0x10, 0x20, 0x80
EMCY_SENSOR = 0xFF01  # sensor fault or stale data (as Baumer: internal sensor error)
EMCY_CALIBRATION = 0xFF02
EMCY_TEMPERATURE = 0x4200
EMCY_ALARM_LONG = 0x5010  # longitudinal slope beyond the 2300h.1 limit (ifm: X out of range)
EMCY_ALARM_LAT = 0x5020
EMCY_BUS_RECOVERED = 0x8140
EMCY_HEARTBEAT = 0x8130  # CiA 301: life guard error or heartbeat error (a consumer 1016h timed out)
EMCY_COLLISION = 0x8150  # CiA 301: CAN-ID collision (a foreign node sends on our COB-IDs)
EMCY_BITS = {EMCY_SENSOR: ERR_MANUFACTURER, EMCY_CALIBRATION: ERR_MANUFACTURER,
             EMCY_TEMPERATURE: ERR_TEMPERATURE, EMCY_ALARM_LONG: ERR_PROFILE, EMCY_ALARM_LAT: ERR_PROFILE,
             EMCY_BUS_RECOVERED: ERR_COMMUNICATION, EMCY_HEARTBEAT: ERR_COMMUNICATION,
             EMCY_COLLISION: ERR_COMMUNICATION,
             EMCY_PROFILE_TRIP: ERR_PROFILE}  # any [profiles] alarm at trip (docs/profiles.md)
# every invalidating sensor condition (a saturated or stuck reading is as wrong as no reading)
SENSOR_FLAGS = ResultFlag.SENSOR_FAULT | ResultFlag.STALE | ResultFlag.SATURATED | ResultFlag.STUCK


def limit_alarm(settings: CanOpenSettings, r: TiltResult) -> int:
    """2300h.3: bit 0 = |longitudinal slope| above 2300h.1, bit 1 = lateral above 2300h.2 (0 = off)."""
    alarm = 0
    if 0 < settings.alarm_long_deg < abs(r.slope_long_deg):  # NaN compares False: no alarm without a slope
        alarm |= 1
    if 0 < settings.alarm_lat_deg < abs(r.slope_lat_deg):
        alarm |= 2
    return alarm


def conditions(r: TiltResult, alarm: int) -> dict[int, bool]:
    """EMCY code -> whether its condition holds for this result."""
    return {
        EMCY_SENSOR: bool(r.flags & SENSOR_FLAGS),
        EMCY_CALIBRATION: bool(r.flags & ResultFlag.CALIBRATION_INVALID),
        EMCY_TEMPERATURE: bool(r.flags & ResultFlag.TEMPERATURE_RANGE),
        EMCY_ALARM_LONG: bool(alarm & 1),
        EMCY_ALARM_LAT: bool(alarm & 2),
        EMCY_PROFILE_TRIP: profile_trip(r),
    }


class EmcyProducer:
    """Active errors, the 1003h history (newest first) and the frames waiting for the inhibit time.

    Not locked itself: the device calls it under its own lock.
    """

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.history: list[int] = []  # 1003h, newest first
        self.active: dict[int, int] = {}  # EMCY code -> manufacturer info (16 bit)
        self.queue: list[tuple[int, int, bytes]] = []
        self.last_sent = -math.inf

    def error_register(self) -> int:
        bits = 0
        for code in self.active:
            bits |= EMCY_BITS.get(code, 0) | ERR_GENERIC
        return bits

    def update(self, states: dict[int, bool], info: int, hold: frozenset[int] = frozenset()) -> bool:
        """Raise the codes that turned on, clear those that turned off (except those in ``hold``: still
        active by another account, e.g. the daemon's open fault episode); True if a frame was queued."""
        before = len(self.queue)
        for code, on in states.items():
            if on and code not in self.active:
                self.raise_error(code, info)
            elif not on and code in self.active and code not in hold:
                self.clear_error(code)
        return len(self.queue) != before

    def raise_error(self, code: int, info: int = 0) -> None:
        self.active[code] = info
        self._remember(info << 16 | code)
        self._queue(code, info.to_bytes(2, "little") + b"\x00\x00\x00")
        log.warning("CANopen node %d: EMCY %04Xh raised", self.node_id, code)

    def clear_error(self, code: int) -> None:
        self.active.pop(code, None)
        self._queue(0x0000, code.to_bytes(2, "little") + b"\x00\x00\x00")  # which error cleared
        log.info("CANopen node %d: EMCY %04Xh cleared", self.node_id, code)

    def bus_recovered(self) -> None:
        """8140h: sending works again after CAN errors (raised and cleared at once)."""
        self._remember(EMCY_BUS_RECOVERED)
        register = self.error_register() | ERR_COMMUNICATION | ERR_GENERIC
        self.queue.append((EMCY_BUS_RECOVERED, register, b"\x00" * 5))
        self.queue.append((0x0000, self.error_register(), EMCY_BUS_RECOVERED.to_bytes(2, "little")
                           + b"\x00\x00\x00"))

    def due(self, now: float, may_send: bool, inhibit_100us: int,
            send: Callable[[int, bytes], object], valid: bool = True) -> float:
        """Send queued EMCYs the 1015h inhibit time allows (only if ``may_send``); the next due time.
        With 1014h bit 31 set (``valid`` False) the frames are dropped: no EMCY, 1003h still records."""
        if not valid:
            self.queue.clear()
            return math.inf
        gap = inhibit_100us / 10_000
        while self.queue and may_send:
            if now - self.last_sent < gap:
                return self.last_sent + gap
            code, register, extra = self.queue.pop(0)
            send(0x80 + self.node_id, struct.pack("<HB5s", code, register, extra))
            self.last_sent = now
        return math.inf

    def _remember(self, entry: int) -> None:
        self.history.insert(0, entry & 0xFFFFFFFF)
        del self.history[ERROR_HISTORY_LEN:]

    def _queue(self, code: int, extra: bytes) -> None:
        self.queue.append((code, self.error_register(), extra))
