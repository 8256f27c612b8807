"""The [profiles] section: generic angle limits and the three application profiles, combinable."""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.config.fields import section
from gatewayd.profiles.alarms import AlarmSettings
from gatewayd.profiles.leveling import LevelingSettings
from gatewayd.profiles.rollover import RolloverSettings
from gatewayd.profiles.solar import SolarSettings

# (name, TiltResult attribute): the quantities a generic limit can watch, in alarm-bit order
ALARM_SOURCES: tuple[tuple[str, str], ...] = (
    ("slope_long", "slope_long_deg"),
    ("slope_lat", "slope_lat_deg"),
    ("pitch", "pitch_deg"),
    ("roll", "roll_deg"),
    ("inclination", "inclination_deg"),
)


@dataclass(frozen=True, slots=True)
class AngleAlarms:
    """Warn/trip limits per axis and per angle (degrees), each with hysteresis, delays and latching."""

    slope_long: AlarmSettings = section(AlarmSettings, "Longitudinal slope (CiA 410 axis, after [slope]).")
    slope_lat: AlarmSettings = section(AlarmSettings, "Lateral slope (CiA 410 axis, after [slope]).")
    pitch: AlarmSettings = section(AlarmSettings, "AN5551 pitch (eq. 8).")
    roll: AlarmSettings = section(AlarmSettings, "AN5551 roll (eq. 8).")
    inclination: AlarmSettings = section(AlarmSettings, "Inclination from vertical (eq. 8).")


@dataclass(frozen=True, slots=True)
class ProfileSettings:
    """Alarms and application profiles (docs/profiles.md); each is enabled on its own, any combination."""

    alarms: AngleAlarms = section(AngleAlarms, "Angle limits.")
    leveling: LevelingSettings = section(LevelingSettings, "Platform leveling.")
    rollover: RolloverSettings = section(RolloverSettings, "Rollover protection.")
    solar: SolarSettings = section(SolarSettings, "Single-axis solar tracker.")
