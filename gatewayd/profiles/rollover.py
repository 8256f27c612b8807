"""Rollover protection (ARP): stability margin from the load angle, roll rate, latched event log.

The vehicle tips when the resultant of gravity and the inertial force leaves its support base:
the *load angle* (the direction of the specific force the accelerometer measures, in the lateral
and longitudinal planes) reaches the static stability angle (SSA = atan(half track / CoG height)
laterally, atan(CoG to axle / CoG height) longitudinally; from the vehicle's data sheet).
In dynamic mode the slope axes are gravity only, so the load angle adds the lateral (longitudinal)
linear acceleration: ``load = slope + atan(a_lin)``; in static mode the slope already is the
accelerometer's direction, i.e. the load angle, and the accelerations read NaN.

``margin_pct = 100 (1 - |load + rate * lookahead_s| / SSA)``, the smaller of both axes: 100 % level,
0 % at the tipping point. The alarm (warn/trip on the margin, direction "below", with activation
delay = persistence time) is an `Alarm`; each trip appends an event (time, angles, rates, margin)
to ``state_dir/rollover-events.json`` (atomic write), kept until ``rollover_clear`` (latched).
Roll rate: the time derivative of the lateral slope, low-pass filtered; in dynamic mode the slope
is the gyro-propagated attitude of the EKF, so this is the gyro's roll rate in the slope frame.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

from gatewayd.config.fields import section, setting
from gatewayd.persist import atomic_write_text
from gatewayd.profiles.alarms import Alarm, AlarmLevel, AlarmSettings, AlarmState

log = logging.getLogger("gatewayd.profiles.rollover")

EVENTS_FILE = "rollover-events.json"


@dataclass(frozen=True, slots=True)
class MarginAlarmSettings(AlarmSettings):
    """Alarm on the stability margin in % (direction below; the activation delay is the persistence time)."""

    enabled: bool = setting(True, doc="Evaluate this alarm.")
    direction: str = setting("below", doc="`below`: margin at or below the thresholds.",
                             choices=("abs", "above", "below"))
    warn: float = setting(40.0, doc="Warning threshold, %.", min=-1e6, max=1e6)
    trip: float = setting(20.0, doc="Trip threshold, %.", min=-1e6, max=1e6)
    hysteresis: float = setting(5.0, doc="A level clears only this far back above its threshold, %.",
                                min=0.0, max=1e6)
    activation_delay_s: float = setting(0.5, doc="Persistence: below the threshold this long before the "
                                        "level sets.", unit="s", min=0.0, max=3600.0)
    release_delay_s: float = setting(1.0, doc="Above threshold + hysteresis this long before the level "
                                     "clears.", unit="s", min=0.0, max=3600.0)
    latched: bool = setting(True, doc="A trip stays until reset (alarm_reset or rollover_clear).")


@dataclass(frozen=True, slots=True)
class RollRateAlarmSettings(AlarmSettings):
    """Alarm on |roll rate| in dps (dynamic mode)."""

    warn: float = setting(15.0, doc="Warning threshold, dps.", min=-1e6, max=1e6)
    trip: float = setting(30.0, doc="Trip threshold, dps.", min=-1e6, max=1e6)
    hysteresis: float = setting(2.0, doc="Hysteresis, dps.", min=0.0, max=1e6)
    activation_delay_s: float = setting(0.1, doc="Above the threshold this long before the level sets.",
                                        unit="s", min=0.0, max=3600.0)
    release_delay_s: float = setting(0.5, doc="Clear this long before the level clears.", unit="s",
                                     min=0.0, max=3600.0)


@dataclass(frozen=True, slots=True)
class RolloverSettings:
    """Rollover protection for vehicles and mobile machines: docs/profiles.md."""

    enabled: bool = setting(False, doc="Run the rollover profile.")
    stability_lateral_deg: float = setting(
        30.0,
        doc="Static stability angle sideways, atan(half track / CoG height).",
        unit="deg",
        min=1.0,
        max=89.0,
    )
    stability_longitudinal_deg: float = setting(
        45.0, doc="Static stability angle fore/aft.", unit="deg", min=1.0, max=89.0
    )
    rate_lookahead_s: float = setting(
        0.0,
        doc="Add roll rate x this to the lateral load angle (predictive margin, dynamic mode); 0 = off.",
        unit="s",
        min=0.0,
        max=10.0,
    )
    rate_filter_hz: float = setting(
        5.0, doc="Low-pass cut-off of the roll rate.", unit="Hz", min=0.1, max=100.0
    )
    max_events: int = setting(100, doc="Events kept in the log (oldest dropped).", min=1, max=10000)
    margin: MarginAlarmSettings = section(MarginAlarmSettings, "Alarm on the stability margin, %.")
    roll_rate: RollRateAlarmSettings = section(RollRateAlarmSettings, "Alarm on |roll rate|, dps.")


@dataclass(frozen=True, slots=True)
class RolloverReport:
    lateral_deg: float  # load angle sideways (slope + lateral acceleration)
    longitudinal_deg: float
    roll_rate_dps: float
    lateral_accel_g: float
    longitudinal_accel_g: float
    margin_pct: float
    margin_lateral_pct: float
    margin_longitudinal_pct: float
    alarm: AlarmState
    rate_alarm: AlarmState
    event_count: int
    last_event: dict[str, float] | None

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for k in (
            "lateral_deg",
            "longitudinal_deg",
            "roll_rate_dps",
            "lateral_accel_g",
            "longitudinal_accel_g",
            "margin_pct",
            "margin_lateral_pct",
            "margin_longitudinal_pct",
        ):
            v = getattr(self, k)
            out[k] = v if math.isfinite(v) else None
        out.update(
            alarm=self.alarm.as_dict(),
            rate_alarm=self.rate_alarm.as_dict(),
            event_count=self.event_count,
            last_event=self.last_event,
        )
        return out


class EventLog:
    """Trip events in ``state_dir/rollover-events.json``: loaded at start, rewritten atomically per event."""

    def __init__(self, state_dir: str | None, max_events: int) -> None:
        self.path = Path(state_dir) / EVENTS_FILE if state_dir else None
        self.max_events = max_events
        self.events: list[dict[str, float]] = []
        if self.path is not None and self.path.exists():
            try:
                data = json.loads(self.path.read_text())
                if not isinstance(data, dict) or not isinstance(data.get("events"), list):
                    raise ValueError('expected {"events": [...]}')
                self.events = [dict(e) for e in data["events"]][-max_events:]
            except (OSError, ValueError) as exc:
                log.error("rollover event log %s unreadable, starting empty: %s", self.path, exc)

    def append(self, event: dict[str, float]) -> None:
        self.events = [*self.events, event][-self.max_events :]
        self._write()

    def clear(self) -> None:
        self.events = []
        self._write()

    def _write(self) -> None:
        if self.path is None:
            return
        try:
            atomic_write_text(self.path, json.dumps({"events": self.events}, indent=1) + "\n")
        except OSError as exc:  # the alarm itself still works; the log says why it is not kept
            log.error("rollover event log %s not written: %s", self.path, exc)


def _f(v: float) -> float | None:
    return round(v, 4) if math.isfinite(v) else None


class Rollover:
    """Per-sample rollover state: roll-rate filter, margin and rate alarms, event log."""

    def __init__(self, settings: RolloverSettings, state_dir: str | None = None) -> None:
        self.settings = settings
        self.alarm = Alarm(settings.margin, "rollover")
        self.rate_alarm = Alarm(settings.roll_rate, "roll_rate")
        self.log = EventLog(state_dir, settings.max_events)
        self._prev: tuple[float, float] | None = None  # (t, lateral slope)
        self._rate = math.nan

    def reconfigure(self, settings: RolloverSettings) -> None:
        self.settings = settings
        self.alarm.reconfigure(settings.margin)
        self.rate_alarm.reconfigure(settings.roll_rate)
        self.log.max_events = settings.max_events

    def clear(self) -> None:
        """Release the latches and empty the event log (command rollover_clear)."""
        self.alarm.reset()
        self.rate_alarm.reset()
        self.log.clear()

    def _roll_rate(self, t: float, lat: float, dynamic: bool) -> float:
        prev, self._prev = self._prev, (t, lat)
        if not dynamic or prev is None or not math.isfinite(lat) or not math.isfinite(prev[1]):
            self._rate = math.nan
            return self._rate
        dt = t - prev[0]
        if dt <= 0:
            return self._rate
        raw = (lat - prev[1]) / dt
        if not math.isfinite(self._rate):
            self._rate = raw
        else:
            a = 1.0 - math.exp(-2.0 * math.pi * self.settings.rate_filter_hz * dt)
            self._rate += a * (raw - self._rate)
        return self._rate

    def update(
        self,
        t: float,
        long_deg: float,
        lat_deg: float,
        lin_accel: tuple[float, float, float] | None,
        dynamic: bool,
        signs: tuple[float, float] = (1.0, 1.0),
    ) -> RolloverReport:
        s = self.settings
        rate = self._roll_rate(t, lat_deg, dynamic)
        ax = ay = math.nan
        load_long, load_lat = long_deg, lat_deg
        if lin_accel is not None:
            ax, ay = signs[0] * lin_accel[0], signs[1] * lin_accel[1]
            load_long = long_deg + math.degrees(math.atan(ax))
            load_lat = lat_deg + math.degrees(math.atan(ay))
        ahead = rate * s.rate_lookahead_s if s.rate_lookahead_s > 0 and math.isfinite(rate) else 0.0
        m_lat = 100.0 * (1.0 - abs(load_lat + ahead) / s.stability_lateral_deg)
        m_long = 100.0 * (1.0 - abs(load_long) / s.stability_longitudinal_deg)
        margin = min(m_lat, m_long) if math.isfinite(m_lat + m_long) else math.nan
        before = self.alarm.level
        state = self.alarm.update(t, margin)
        rstate = self.rate_alarm.update(t, rate)
        if state.level == AlarmLevel.TRIP and before != AlarmLevel.TRIP:
            self.log.append(
                {
                    "t": _f(t),
                    "unix_time": round(time.time(), 3),
                    "lateral_deg": _f(load_lat),
                    "longitudinal_deg": _f(load_long),
                    "roll_rate_dps": _f(rate),
                    "lateral_accel_g": _f(ay),
                    "margin_pct": _f(margin),
                }
            )
        events = self.log.events
        return RolloverReport(
            load_lat,
            load_long,
            rate,
            ay,
            ax,
            margin,
            m_lat,
            m_long,
            state,
            rstate,
            len(events),
            events[-1] if events else None,
        )
