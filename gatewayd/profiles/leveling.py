"""Platform leveling: set-point and deadband per axis, level reached, windows per machine state,
and the height correction per support point that levels the platform.

Heights: a point (x, y) of the platform (metres in the sensor's frame: x along the longitudinal
slope axis, y along the lateral one) sits ``h = x sin(long) + y sin(lat)`` above the sensor's
origin (exact for the dual-plane angles theta = asin(up_x), psi = asin(up_y), because the height is
the projection of the point on the up vector). Positive slope = the +x (+y) end is higher. The
correction a support needs is its height at the set-point minus its height now; with
``height_reference = "lift"`` the lowest correction is 0 (jacks only extend), with ``"origin"``
the sensor's own point stays where it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gatewayd.config.fields import section, setting
from gatewayd.profiles.alarms import Alarm, AlarmSettings, AlarmState, _Threshold

MACHINE_STATES = ("deployed", "stowed")


@dataclass(frozen=True, slots=True)
class LevelWindow:
    """Set-point, deadband and tilt limits that apply in one machine state."""

    setpoint_long_deg: float = setting(0.0, doc="Longitudinal set-point.", unit="deg", min=-90.0, max=90.0)
    setpoint_lat_deg: float = setting(0.0, doc="Lateral set-point.", unit="deg", min=-90.0, max=90.0)
    deadband_long_deg: float = setting(
        0.1,
        doc="Level reached when |longitudinal - set-point| is at most this.",
        unit="deg",
        min=0.0,
        max=90.0,
    )
    deadband_lat_deg: float = setting(
        0.1, doc="Level reached when |lateral - set-point| is at most this.", unit="deg", min=0.0, max=90.0
    )
    warn_deg: float = setting(
        3.0, doc="Warning when the larger axis error reaches this.", unit="deg", min=0.0, max=90.0
    )
    trip_deg: float = setting(
        5.0,
        doc="Trip (out of the safe window) when the larger axis error reaches this.",
        unit="deg",
        min=0.0,
        max=90.0,
    )


@dataclass(frozen=True, slots=True)
class StowedWindow(LevelWindow):
    """The stowed (travel) window: wider deadband and limits than deployed by default."""

    deadband_long_deg: float = setting(1.0, doc="Level reached when |longitudinal - set-point| is at most "
                                       "this.", unit="deg", min=0.0, max=90.0)
    deadband_lat_deg: float = setting(1.0, doc="Level reached when |lateral - set-point| is at most this.",
                                      unit="deg", min=0.0, max=90.0)
    warn_deg: float = setting(8.0, doc="Warning when the larger axis error reaches this.", unit="deg",
                              min=0.0, max=90.0)
    trip_deg: float = setting(10.0, doc="Trip when the larger axis error reaches this.", unit="deg",
                              min=0.0, max=90.0)


@dataclass(frozen=True, slots=True)
class SupportPoint:
    """One support (jack, outrigger, leg) of the platform."""

    name: str = setting("", doc="Name shown on every output (letters, digits, '-', '_').")
    x_m: float = setting(
        0.0, doc="Position along the longitudinal axis from the sensor.", unit="m", min=-1000.0, max=1000.0
    )
    y_m: float = setting(
        0.0, doc="Position along the lateral axis from the sensor.", unit="m", min=-1000.0, max=1000.0
    )


@dataclass(frozen=True, slots=True)
class LevelingSettings:
    """Platform leveling (aerial platforms, cranes, outriggers): docs/profiles.md."""

    enabled: bool = setting(False, doc="Run the leveling profile.")
    state: str = setting(
        "deployed",
        doc="Machine state selecting the window; a PLC writes it over Modbus/CANopen/zenoh (set_config).",
        choices=MACHINE_STATES,
    )
    deployed: LevelWindow = section(LevelWindow, "Window while deployed (outriggers down, working).")
    stowed: StowedWindow = section(StowedWindow, "Window while stowed (travel).")
    hysteresis_deg: float = setting(
        0.05,
        doc="Level reached clears only this far outside the deadband; "
        "also the hysteresis of the window alarm.",
        unit="deg",
        min=0.0,
        max=10.0,
    )
    settle_s: float = setting(
        0.5, doc="Inside the deadband this long before level reached sets.", unit="s", min=0.0, max=600.0
    )
    activation_delay_s: float = setting(
        0.2, doc="Activation delay of the window alarm.", unit="s", min=0.0, max=600.0
    )
    release_delay_s: float = setting(
        0.5, doc="Release delay of the window alarm.", unit="s", min=0.0, max=600.0
    )
    height_reference: str = setting(
        "lift",
        doc="`lift`: the lowest correction is 0 (supports only "
        "extend); `origin`: corrections keep the sensor's point in place.",
        choices=("lift", "origin"),
    )
    supports: tuple[SupportPoint, ...] = setting(
        default_factory=tuple, doc="Support points ([[profiles.leveling.supports]]: name, x_m, y_m)."
    )

    def window(self) -> LevelWindow:
        return self.stowed if self.state == "stowed" else self.deployed


def support_names_problem(s: LevelingSettings) -> str | None:
    names = [p.name for p in s.supports if p.name]
    if len(set(names)) != len(names):
        return f"unique support names, got {', '.join(names)}"
    return None


@dataclass(frozen=True, slots=True)
class LevelingReport:
    state: str
    error_long_deg: float
    error_lat_deg: float
    level_reached: bool
    alarm: AlarmState
    corrections_m: tuple[tuple[str, float], ...]  # (support name, height to add), in config order

    def as_dict(self) -> dict[str, object]:
        return {
            "state": self.state,
            "error_long_deg": _j(self.error_long_deg),
            "error_lat_deg": _j(self.error_lat_deg),
            "level_reached": self.level_reached,
            "alarm": self.alarm.as_dict(),
            "corrections_m": {n: _j(v) for n, v in self.corrections_m},
        }


def _j(v: float) -> float | None:
    return v if math.isfinite(v) else None


def height_corrections(s: LevelingSettings, long_deg: float, lat_deg: float) -> tuple[tuple[str, float], ...]:
    """Height each support must move (m, + = raise) to bring the slopes to the window's set-point."""
    if not s.supports:
        return ()
    w = s.window()
    sl, sa = math.sin(math.radians(long_deg)), math.sin(math.radians(lat_deg))
    tl, ta = math.sin(math.radians(w.setpoint_long_deg)), math.sin(math.radians(w.setpoint_lat_deg))
    corr = [p.x_m * (tl - sl) + p.y_m * (ta - sa) for p in s.supports]
    if s.height_reference == "lift" and all(math.isfinite(c) for c in corr):
        lo = min(corr)
        corr = [c - lo for c in corr]
    return tuple((p.name or f"s{i + 1}", c) for i, (p, c) in enumerate(zip(s.supports, corr, strict=True)))


class Leveling:
    """Per-sample leveling state (level reached timer, window alarm)."""

    def __init__(self, settings: LevelingSettings) -> None:
        self.settings = settings
        self._reached = _Threshold()
        self.alarm = Alarm(self._alarm_settings(), "leveling")

    def _alarm_settings(self) -> AlarmSettings:
        s, w = self.settings, self.settings.window()
        return AlarmSettings(
            enabled=True,
            direction="above",
            warn=w.warn_deg,
            trip=w.trip_deg,
            hysteresis=s.hysteresis_deg,
            activation_delay_s=s.activation_delay_s,
            release_delay_s=s.release_delay_s,
        )

    def reconfigure(self, settings: LevelingSettings) -> None:
        changed_state = settings.state != self.settings.state
        self.settings = settings
        self.alarm.reconfigure(self._alarm_settings())
        if changed_state:  # a new window: level reached must be earned again
            self._reached = _Threshold()

    def update(self, t: float, long_deg: float, lat_deg: float, corrections: bool = True) -> LevelingReport:
        s, w = self.settings, self.settings.window()
        el, ea = long_deg - w.setpoint_long_deg, lat_deg - w.setpoint_lat_deg
        outside = max(abs(el) - w.deadband_long_deg, abs(ea) - w.deadband_lat_deg)
        if math.isfinite(outside):
            reached = self._reached.update(t, outside, 0.0, s.hysteresis_deg, True, s.settle_s, 0.0)
        else:
            self._reached = _Threshold()
            reached = False
        alarm = self.alarm.update(t, max(abs(el), abs(ea)) if math.isfinite(el + ea) else math.nan)
        corr = height_corrections(s, long_deg, lat_deg) if corrections else ()
        return LevelingReport(s.state, el, ea, reached, alarm, corr)


__all__ = [
    "LevelWindow",
    "Leveling",
    "LevelingReport",
    "LevelingSettings",
    "StowedWindow",
    "SupportPoint",
    "height_corrections",
    "support_names_problem",
]
