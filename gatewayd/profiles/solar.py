"""Single-axis solar tracker: measured rotation, target angle with backtracking, tracking error, stow.

Sign convention (pvlib's ``tracker_theta``): the rotation about the torque tube is right-handed
about the tube axis pointing *toward* ``axis_azimuth``; 0 = modules flat; for the usual north-south
tube (axis_azimuth = 180, pointing south) **positive = modules face west** (afternoon, east edge
up), **negative = face east** (morning). Mount the sensor with x along the tube toward
axis_azimuth: then the rotation is the lateral slope (``rotation_axis = "lateral"``); otherwise pick
the axis and ``invert`` so that the afternoon reads positive.

The sun position is NOAA's solar-position algorithm (Meeus; about 0.01 deg) with SPA's refraction
model at 1013.25 hPa / 12 degC; the tracker geometry is the true-tracking angle projected onto the
tracker's rotation plane and the backtracking correction of Anderson and Mikofski (2020), as in
pvlib's ``singleaxis``. ``engine = "pvlib"`` uses pvlib itself instead (optional extra
``gatewayd[solar]``); tests compare the built-in engine with pvlib over a full day.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np

from gatewayd.config.fields import section, setting
from gatewayd.profiles.alarms import Alarm, AlarmSettings, AlarmState

MODES = ("night", "tracking", "backtracking", "wind_stow")


@dataclass(frozen=True, slots=True)
class TrackingErrorAlarmSettings(AlarmSettings):
    """Alarm on |tracking error| in deg (rotation - target)."""

    enabled: bool = setting(True, doc="Evaluate this alarm.")
    warn: float = setting(2.0, doc="Warning threshold, deg.", min=-1e6, max=1e6)
    trip: float = setting(5.0, doc="Trip threshold, deg.", min=-1e6, max=1e6)
    activation_delay_s: float = setting(10.0, doc="Beyond the threshold this long before the level sets "
                                        "(the drive needs time to follow a target step).", unit="s",
                                        min=0.0, max=3600.0)
    release_delay_s: float = setting(5.0, doc="Clear this long before the level clears.", unit="s",
                                     min=0.0, max=3600.0)


@dataclass(frozen=True, slots=True)
class SolarSettings:
    """Single-axis solar tracker: docs/profiles.md."""

    enabled: bool = setting(False, doc="Run the solar tracker profile.")
    engine: str = setting(
        "builtin",
        doc="Sun position and tracker geometry: `builtin` (NOAA + backtracking, "
        "no dependency) or `pvlib` (needs pip install 'gatewayd[solar]').",
        choices=("builtin", "pvlib"),
    )
    latitude_deg: float = setting(
        39.742,
        doc="Site latitude, north positive (default: NREL, Golden CO).",
        unit="deg",
        min=-90.0,
        max=90.0,
    )
    longitude_deg: float = setting(
        -105.18, doc="Site longitude, east positive.", unit="deg", min=-180.0, max=180.0
    )
    axis_tilt_deg: float = setting(
        0.0, doc="Tilt of the torque tube from horizontal.", unit="deg", min=0.0, max=90.0
    )
    axis_azimuth_deg: float = setting(
        180.0,
        doc="Compass direction the tube axis points to (180 = south: positive rotation faces west).",
        unit="deg",
        min=0.0,
        max=360.0,
    )
    max_angle_deg: float = setting(
        55.0, doc="Mechanical rotation limit (both ways).", unit="deg", min=0.0, max=90.0
    )
    backtrack: bool = setting(True, doc="Backtrack to avoid row-to-row shading.")
    gcr: float = setting(0.35, doc="Ground coverage ratio: module width / row pitch.", min=0.01, max=1.0)
    cross_axis_tilt_deg: float = setting(
        0.0, doc="Slope of the ground across the rows.", unit="deg", min=-45.0, max=45.0
    )
    rotation_axis: str = setting(
        "lateral",
        doc="Slope axis that measures the rotation about the tube.",
        choices=("lateral", "longitudinal"),
    )
    invert: bool = setting(False, doc="Invert the measured rotation (so that west-facing reads positive).")
    night_angle_deg: float = setting(
        0.0, doc="Target while the sun is down.", unit="deg", min=-90.0, max=90.0
    )
    stow_angle_deg: float = setting(0.0, doc="Target while wind stow is on.", unit="deg", min=-90.0, max=90.0)
    wind_stow: bool = setting(
        False,
        doc="Wind-stow input: a PLC or wind sensor sets it over Modbus, "
        "CANopen or zenoh; the target becomes stow_angle_deg.",
    )
    clock: str = setting(
        "system",
        doc="Time for the sun: `system` (UTC wall clock) or `sensor` "
        "(clock_start_utc + sensor time x clock_scale: replays and emulated days).",
        choices=("system", "sensor"),
    )
    clock_start_utc: str = setting(
        "2026-06-21T00:00:00Z",
        doc='UTC date-time at sensor time 0 (clock = "sensor").',
        example="2026-06-21T04:00:00Z",
    )
    clock_scale: float = setting(
        1.0, doc='Solar seconds per sensor second (clock = "sensor").', min=0.001, max=1e6
    )
    target_interval_s: float = setting(
        1.0,
        doc="Recompute the sun and target at most this often (solar-clock seconds).",
        unit="s",
        min=0.0,
        max=3600.0,
    )
    error: TrackingErrorAlarmSettings = section(TrackingErrorAlarmSettings, "Alarm on |tracking error|, deg.")


def parse_utc(text: str) -> float:
    """Unix time of an ISO 8601 UTC date-time ("2026-06-21T04:00:00Z"); ValueError names the value."""
    try:
        dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"{text!r} is not an ISO 8601 date-time such as 2026-06-21T04:00:00Z") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return dt.timestamp()


def clock_problem(s: SolarSettings) -> str | None:
    try:
        parse_utc(s.clock_start_utc)
    except ValueError as exc:
        return str(exc)
    if s.engine == "pvlib":
        import importlib.util

        if importlib.util.find_spec("pvlib") is None:
            return 'engine = "pvlib" needs pvlib: pip install \'gatewayd[solar]\' (or use "builtin")'
    return None


# --- sun position (NOAA) -----------------------------------------------------------------------


def sun_position(
    unix_time: np.ndarray | float,
    lat_deg: float,
    lon_deg: float,
    pressure_hpa: float = 1013.25,
    temperature_c: float = 12.0,
) -> tuple[np.ndarray, np.ndarray]:
    """(apparent zenith, azimuth from north, east positive), degrees, for UTC unix times."""
    ut = np.asarray(unix_time, dtype=float)
    jd = ut / 86400.0 + 2440587.5
    jc = (jd - 2451545.0) / 36525.0
    l0 = np.mod(280.46646 + jc * (36000.76983 + jc * 0.0003032), 360.0)
    m = 357.52911 + jc * (35999.05029 - 0.0001537 * jc)
    e = 0.016708634 - jc * (0.000042037 + 0.0000001267 * jc)
    mr = np.radians(m)
    c = (
        np.sin(mr) * (1.914602 - jc * (0.004817 + 0.000014 * jc))
        + np.sin(2 * mr) * (0.019993 - 0.000101 * jc)
        + np.sin(3 * mr) * 0.000289
    )
    omega = np.radians(125.04 - 1934.136 * jc)
    app_long = np.radians(l0 + c - 0.00569 - 0.00478 * np.sin(omega))
    obliq0 = 23.0 + (26.0 + (21.448 - jc * (46.815 + jc * (0.00059 - jc * 0.001813))) / 60.0) / 60.0
    obliq = np.radians(obliq0 + 0.00256 * np.cos(omega))
    decl = np.arcsin(np.sin(obliq) * np.sin(app_long))
    y = np.tan(obliq / 2.0) ** 2
    l0r = np.radians(l0)
    eot_min = 4.0 * np.degrees(
        y * np.sin(2 * l0r)
        - 2 * e * np.sin(mr)
        + 4 * e * y * np.sin(mr) * np.cos(2 * l0r)
        - 0.5 * y * y * np.sin(4 * l0r)
        - 1.25 * e * e * np.sin(2 * mr)
    )
    minutes = np.mod(ut, 86400.0) / 60.0
    tst = np.mod(minutes + eot_min + 4.0 * lon_deg, 1440.0)
    ha = np.radians(tst / 4.0 - 180.0)
    lat = np.radians(lat_deg)
    cos_zen = np.clip(np.sin(lat) * np.sin(decl) + np.cos(lat) * np.cos(decl) * np.cos(ha), -1.0, 1.0)
    zen = np.degrees(np.arccos(cos_zen))
    az = np.mod(
        np.degrees(np.arctan2(np.sin(ha), np.cos(ha) * np.sin(lat) - np.tan(decl) * np.cos(lat))) + 180.0,
        360.0,
    )
    # SPA's atmospheric refraction (Reda and Andreas 2004, eq. 42), as pvlib's spa_python defaults
    elev = 90.0 - zen
    with np.errstate(divide="ignore", invalid="ignore"):
        refr = (
            (pressure_hpa / 1010.0)
            * (283.0 / (273.0 + temperature_c))
            * 1.02
            / (60.0 * np.tan(np.radians(elev + 10.3 / (elev + 5.11))))
        )
    refr = np.where(elev >= -(0.26667 + 0.5667), refr, 0.0)
    return 90.0 - (elev + refr), az


def tracker_angles(
    zenith: np.ndarray, azimuth: np.ndarray, s: SolarSettings
) -> tuple[np.ndarray, np.ndarray]:
    """(target with backtracking and limits, ideal true-tracking angle), NaN when the sun is down."""
    zr, ar = np.radians(zenith), np.radians(azimuth)
    tilt, axaz = math.radians(s.axis_tilt_deg), math.radians(s.axis_azimuth_deg)
    sx, sy, sz = np.sin(zr) * np.sin(ar), np.sin(zr) * np.cos(ar), np.cos(zr)
    xp = sx * math.cos(axaz) - sy * math.sin(axaz)
    zp = sx * math.sin(axaz) * math.sin(tilt) + sy * math.sin(tilt) * math.cos(axaz) + sz * math.cos(tilt)
    ideal = np.degrees(np.arctan2(xp, zp))
    ideal = np.where(np.asarray(zenith) > 90.0, np.nan, ideal)
    theta = ideal
    if s.backtrack:
        cat = math.radians(s.cross_axis_tilt_deg)
        temp = np.abs(np.cos(np.radians(ideal) - cat) / (s.gcr * math.cos(cat)))
        with np.errstate(invalid="ignore"):
            corr = np.degrees(-np.sign(ideal) * np.arccos(np.minimum(temp, 1.0)))
        theta = ideal + np.where(temp < 1.0, corr, 0.0)
    return np.clip(theta, -s.max_angle_deg, s.max_angle_deg), ideal


def pvlib_angles(
    unix_time: np.ndarray, s: SolarSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(target, ideal, apparent zenith, azimuth) from pvlib itself (engine = "pvlib")."""
    import pandas as pd
    import pvlib

    times = pd.DatetimeIndex(pd.to_datetime(np.atleast_1d(unix_time), unit="s", utc=True))
    pos = pvlib.solarposition.get_solarposition(times, s.latitude_deg, s.longitude_deg)
    zen, az = pos["apparent_zenith"].to_numpy(), pos["azimuth"].to_numpy()
    kw = dict(
        axis_tilt=s.axis_tilt_deg,
        axis_azimuth=s.axis_azimuth_deg,
        max_angle=s.max_angle_deg,
        gcr=s.gcr,
        cross_axis_tilt=s.cross_axis_tilt_deg,
    )
    tr = pvlib.tracking.singleaxis(zen, az, backtrack=s.backtrack, **kw)
    ideal = pvlib.tracking.singleaxis(zen, az, backtrack=False, **{**kw, "max_angle": 180.0})
    return (np.asarray(tr["tracker_theta"], float), np.asarray(ideal["tracker_theta"], float), zen, az)


@dataclass(frozen=True, slots=True)
class SolarReport:
    rotation_deg: float  # measured, sign convention above
    target_deg: float
    ideal_deg: float  # true-tracking angle (no backtracking, no limit); NaN at night
    tracking_error_deg: float  # rotation - target
    mode: str  # night | tracking | backtracking | wind_stow
    sun_zenith_deg: float
    sun_azimuth_deg: float
    solar_time_unix: float
    alarm: AlarmState

    @property
    def mode_code(self) -> int:
        return MODES.index(self.mode)

    def as_dict(self) -> dict[str, object]:
        out: dict[str, object] = {}
        for k in (
            "rotation_deg",
            "target_deg",
            "ideal_deg",
            "tracking_error_deg",
            "sun_zenith_deg",
            "sun_azimuth_deg",
            "solar_time_unix",
        ):
            v = getattr(self, k)
            out[k] = v if math.isfinite(v) else None
        out.update(mode=self.mode, alarm=self.alarm.as_dict())
        return out


class SolarTracker:
    """Per-sample tracker state: the cached sun/target (recomputed every target_interval_s) and the alarm."""

    def __init__(self, settings: SolarSettings) -> None:
        self.settings = settings
        self.alarm = Alarm(settings.error, "tracking_error")
        self._start = parse_utc(settings.clock_start_utc)
        self._cache: tuple[float, float, float, float, float] | None = None  # (time, target, ideal, zen, az)

    def reconfigure(self, settings: SolarSettings) -> None:
        self.settings = settings
        self._start = parse_utc(settings.clock_start_utc)
        self._cache = None
        self.alarm.reconfigure(settings.error)

    def solar_time(self, t: float) -> float:
        s = self.settings
        return self._start + t * s.clock_scale if s.clock == "sensor" else time.time()

    def target(self, when: float) -> tuple[float, float, float, float]:
        s = self.settings
        c = self._cache
        if c is not None and abs(when - c[0]) < s.target_interval_s:
            return c[1:]
        if s.engine == "pvlib":
            tg, idl, zen, az = (float(v[0]) for v in pvlib_angles(np.array([when]), s))
        else:
            zen_a, az_a = sun_position(when, s.latitude_deg, s.longitude_deg)
            tg_a, idl_a = tracker_angles(zen_a, az_a, s)
            tg, idl, zen, az = float(tg_a), float(idl_a), float(zen_a), float(az_a)
        self._cache = (when, tg, idl, zen, az)
        return tg, idl, zen, az

    def update(self, t: float, long_deg: float, lat_deg: float) -> SolarReport:
        s = self.settings
        rot = lat_deg if s.rotation_axis == "lateral" else long_deg
        if s.invert:
            rot = -rot
        when = self.solar_time(t)
        tg, ideal, zen, az = self.target(when)
        if s.wind_stow:
            mode, target = "wind_stow", s.stow_angle_deg
        elif not math.isfinite(tg):
            mode, target = "night", s.night_angle_deg
        else:
            lim = max(-s.max_angle_deg, min(s.max_angle_deg, ideal))
            mode = "backtracking" if s.backtrack and abs(tg - lim) > 1e-6 else "tracking"
            target = tg
        err = rot - target
        return SolarReport(rot, target, ideal, err, mode, zen, az, when, self.alarm.update(t, err))
