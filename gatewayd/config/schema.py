"""The configuration schema, defined once: every key with its type, default, unit, range and meaning.

Each section is a frozen dataclass; each key is a `setting(...)` whose metadata carries the unit, the
allowed range or choices and a one-line doc. Each component declares its own Settings class beside
its code (sensors/settings.py, estimators/settings.py, calibration/settings.py, the outputs'
settings modules, ...); this module only nests them into one `Config`, plus the few sections that
belong to the gateway as a whole. The loader (`gatewayd.config.load`) validates TOML against these
classes, `gatewayd config-doc` renders docs/config.md from them, and the components take their
section object as their Fusion-style ``Settings``. Nothing else lists config keys.
"""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.calibration.settings import CalibrationConfig
from gatewayd.config.fields import section, setting
from gatewayd.estimators.settings import EstimatorSettings, SlopeAxisSettings, SlopeSettings
from gatewayd.outputs.canopen.settings import CanOpenSettings
from gatewayd.outputs.j1939.settings import J1939Settings
from gatewayd.outputs.modbus.settings import ModbusSettings
from gatewayd.outputs.web.settings import WebSettings
from gatewayd.outputs.zenoh.settings import ZenohSettings
from gatewayd.profiles.settings import ProfileSettings
from gatewayd.sensors.settings import BusSettings, EmulatorSettings, SensorSettings

# Re-exported for importers that predate the components' own settings modules; import them from
# there (gatewayd.sensors.settings, gatewayd.estimators.settings).
__all__ = ["BusSettings", "CalibrationConfig", "Config", "DaemonSettings", "EmulatorSettings",
           "EstimatorSettings", "GatewaySettings", "JsonLinesSettings", "OutputsSettings",
           "SensorSettings", "SlopeAxisSettings", "SlopeSettings"]


@dataclass(frozen=True, slots=True)
class GatewaySettings:
    """Identity of this gateway and where it keeps its state."""

    id: str = setting("gw1", doc="Gateway id, used in zenoh keys and logs (letters, digits, '-', '_').")
    state_dir: str = setting("/var/lib/gatewayd", doc="Directory for calibration and saved parameters.")
    log_level: str = setting("info", doc="Log level.", choices=("debug", "info", "warning", "error"))


@dataclass(frozen=True, slots=True)
class JsonLinesSettings:
    """One JSON object per result (`TiltResult.as_dict`), to stdout or a file."""

    enabled: bool = setting(True, doc="Write JSON lines.")
    path: str = setting("-", doc="File to append to; `-` is standard output.")
    rate_hz: float = setting(10.0, doc="Results per second written (the latest at each tick); 0 = every "
                             "sample.", unit="Hz", min=0.0, max=10000.0)


@dataclass(frozen=True, slots=True)
class OutputsSettings:
    """Where results go. Each protocol has its own table."""

    jsonlines: JsonLinesSettings = section(JsonLinesSettings, "JSON-lines output.")
    zenoh: ZenohSettings = section(ZenohSettings, "zenoh publishing, queryables and liveliness.")
    modbus: ModbusSettings = section(ModbusSettings, "Modbus TCP/RTU server for PLCs (map: docs/modbus.md).")
    canopen: CanOpenSettings = section(CanOpenSettings, "CANopen CiA 410 inclinometer (docs/canopen.md).")
    j1939: J1939Settings = section(J1939Settings, "SAE J1939 slope sensor messages SSI2/SSI.")
    web: WebSettings = section(WebSettings, "Commissioning page and Prometheus /metrics (docs/web.md).")


@dataclass(frozen=True, slots=True)
class DaemonSettings:
    """Supervision: fault recovery and systemd."""

    recovery_backoff_s: float = setting(0.5, doc="First wait before re-opening a failed sensor; doubles "
                                        "up to recovery_backoff_max_s.", unit="s", min=0.01, max=60.0)
    recovery_backoff_max_s: float = setting(10.0, doc="Longest wait between sensor recovery attempts.",
                                            unit="s", min=0.1, max=600.0)
    status_interval_s: float = setting(5.0, doc="Interval of the systemd STATUS line and the status log.",
                                       unit="s", min=0.5, max=3600.0)


@dataclass(frozen=True, slots=True)
class Config:
    """The whole configuration file."""

    gateway: GatewaySettings = section(GatewaySettings, "Gateway identity and state.")
    sensor: SensorSettings = section(SensorSettings, "The sensor.")
    estimator: EstimatorSettings = section(EstimatorSettings, "Angle estimation.")
    slope: SlopeSettings = section(SlopeSettings, "Slope axes (CiA 410 arithmetic) shared by every output.")
    calibration: CalibrationConfig = section(CalibrationConfig, "Calibration and mounting.")
    profiles: ProfileSettings = section(ProfileSettings, "Alarms and profiles (docs/profiles.md).")
    outputs: OutputsSettings = section(OutputsSettings, "Outputs.")
    daemon: DaemonSettings = section(DaemonSettings, "Supervision.")
