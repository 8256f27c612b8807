"""Alarms and limits: warn and trip thresholds with hysteresis, activation/release delays and latching.

Shaped like x-io's Fusion: a small frozen `AlarmSettings`, an `Alarm` holding the state, and
``update(t, value) -> AlarmState``. Every profile (leveling, rollover, solar) and the generic
per-angle limits use this one state machine, so the boundary semantics are the same everywhere:

- ``direction = "above"``: a level *sets* when ``value >= threshold`` and *clears* when
  ``value < threshold - hysteresis`` (strict); in between the level holds. With hysteresis 0 the
  two conditions are exact complements. ``"below"`` mirrors it (sets at ``value <= threshold``,
  clears at ``value > threshold + hysteresis``); ``"abs"`` is ``"above"`` on ``|value|``.
- ``activation_delay_s``: the set condition must hold on every sample for at least that long
  (sensor time, ``t - t_first >= delay``: exactly at the delay the level sets). A sample that does
  not meet it restarts the count. 0 = on the first sample.
- ``release_delay_s``: likewise for the clear condition; a sample back inside the hysteresis band
  (neither set nor clear) restarts the release count too: only a sustained release releases.
- ``latched``: once the trip level is reached it stays until `Alarm.reset` (the ``alarm_reset``
  command) *and* the trip's clear condition holds; warn never latches (it follows the value).
- An invalid input (NaN: sensor fault, quantity not available) keeps the level, stops both counts
  and sets ``fault``; with ``fail_safe`` it trips at once (for protective functions).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from gatewayd.config.fields import setting


class AlarmLevel(IntEnum):
    """Ordered levels: protocols report the number (Modbus, CANopen), zenoh the name."""

    OK = 0
    WARN = 1
    TRIP = 2


@dataclass(frozen=True, slots=True)
class AlarmSettings:
    """One alarm: thresholds, hysteresis, delays, latching (see gatewayd/profiles/alarms.py)."""

    enabled: bool = setting(False, doc="Evaluate this alarm.")
    direction: str = setting(
        "abs",
        doc="`abs`: |value| at or above the thresholds; `above`: value at or "
        "above; `below`: value at or below.",
        choices=("abs", "above", "below"),
    )
    warn: float = setting(
        5.0, doc="Warning threshold (in the unit of the alarm's quantity).", min=-1e6, max=1e6
    )
    trip: float = setting(
        10.0, doc="Trip (alarm) threshold; beyond warn in the alarm's direction.", min=-1e6, max=1e6
    )
    hysteresis: float = setting(
        0.5, doc="A level clears only this far back on the safe side of its threshold.", min=0.0, max=1e6
    )
    activation_delay_s: float = setting(
        0.0,
        doc="The threshold must be exceeded this long without a break before the level sets.",
        unit="s",
        min=0.0,
        max=3600.0,
    )
    release_delay_s: float = setting(
        0.0, doc="The value must stay clear this long before the level clears.", unit="s", min=0.0, max=3600.0
    )
    latched: bool = setting(
        False, doc="A trip stays until reset (command alarm_reset) even when the value returns."
    )
    fail_safe: bool = setting(
        False, doc="An invalid input (sensor fault, NaN) trips at once instead of holding the level."
    )


def threshold_order_problem(s: AlarmSettings) -> str | None:
    """Trip must be at or beyond warn in the alarm's direction, else warn would never show."""
    if s.direction == "below":
        return None if s.trip <= s.warn else f'at most warn = {s.warn:g} (direction = "below")'
    return None if s.trip >= s.warn else f'at least warn = {s.warn:g} (direction = "{s.direction}")'


@dataclass(frozen=True, slots=True)
class AlarmState:
    """What an alarm reports after a sample."""

    level: AlarmLevel
    value: float  # the quantity as compared (|value| for abs), NaN when invalid
    pending: bool  # a level change is being timed (activation or release delay running)
    latched: bool  # the trip is held by the latch (value returned, reset needed)
    fault: bool  # the input was invalid on this sample
    since_t: float  # sensor time of the last level change (NaN: never)
    trips: int  # trip episodes since start

    @property
    def name(self) -> str:
        return self.level.name

    def as_dict(self) -> dict[str, object]:
        return {
            "level": self.level.name,
            "value": None if not math.isfinite(self.value) else self.value,
            "pending": self.pending,
            "latched": self.latched,
            "fault": self.fault,
            "since_t": None if not math.isfinite(self.since_t) else self.since_t,
            "trips": self.trips,
        }


class _Threshold:
    """One threshold's set/clear state machine with its delays (warn and trip each have one)."""

    __slots__ = ("_t_clear", "_t_set", "active")

    def __init__(self) -> None:
        self.active = False
        self._t_set: float | None = None  # first sample of the current run meeting the set condition
        self._t_clear: float | None = None

    def update(
        self, t: float, v: float, thr: float, hyst: float, below: bool, on_delay: float, off_delay: float
    ) -> bool:
        if below:
            want_set, want_clear = v <= thr, v > thr + hyst
        else:
            want_set, want_clear = v >= thr, v < thr - hyst
        if not self.active:
            self._t_clear = None
            if want_set:
                if self._t_set is None:
                    self._t_set = t
                if t - self._t_set >= on_delay:
                    self.active, self._t_set = True, None
            else:
                self._t_set = None
        else:
            self._t_set = None
            if want_clear:
                if self._t_clear is None:
                    self._t_clear = t
                if t - self._t_clear >= off_delay:
                    self.active, self._t_clear = False, None
            else:
                self._t_clear = None
        return self.active

    @property
    def pending(self) -> bool:
        return self._t_set is not None or self._t_clear is not None

    def hold(self) -> None:
        self._t_set = self._t_clear = None


class Alarm:
    """One alarm's state; ``update`` once per sample, in time order."""

    def __init__(self, settings: AlarmSettings, name: str = "") -> None:
        self.name = name
        self.settings = settings
        self._warn = _Threshold()
        self._trip = _Threshold()
        self._latched = False
        self.level = AlarmLevel.OK
        self.since_t = math.nan
        self.trips = 0
        self.state = AlarmState(AlarmLevel.OK, math.nan, False, False, False, math.nan, 0)

    def reconfigure(self, settings: AlarmSettings) -> None:
        """New thresholds keep the current level (re-evaluated from the next sample); off clears."""
        self.settings = settings
        if not settings.enabled:
            self.reset(force=True)

    def reset(self, force: bool = False) -> None:
        """Release the latch (the level then follows the value); ``force`` also clears every level."""
        self._latched = False
        if force:
            self._warn, self._trip = _Threshold(), _Threshold()
            self.level = AlarmLevel.OK

    def update(self, t: float, value: float) -> AlarmState:
        s = self.settings
        if not s.enabled:
            self.state = AlarmState(AlarmLevel.OK, value, False, False, False, self.since_t, self.trips)
            return self.state
        v = abs(value) if s.direction == "abs" else value
        fault = not math.isfinite(v)
        if fault:
            self._warn.hold()
            self._trip.hold()
            if s.fail_safe:
                self._warn.active = self._trip.active = True
        else:
            below = s.direction == "below"
            self._warn.update(t, v, s.warn, s.hysteresis, below, s.activation_delay_s, s.release_delay_s)
            self._trip.update(t, v, s.trip, s.hysteresis, below, s.activation_delay_s, s.release_delay_s)
        if self._trip.active and s.latched:
            self._latched = True
        level = (
            AlarmLevel.TRIP
            if (self._trip.active or self._latched)
            else AlarmLevel.WARN
            if self._warn.active
            else AlarmLevel.OK
        )
        if level != self.level:
            if level == AlarmLevel.TRIP:
                self.trips += 1
            self.level, self.since_t = level, t
        held = self._latched and not self._trip.active
        self.state = AlarmState(
            level, v, self._warn.pending or self._trip.pending, held, fault, self.since_t, self.trips
        )
        return self.state

