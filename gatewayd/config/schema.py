"""The configuration schema, defined once: every key with its type, default, unit, range and meaning.

Each section is a frozen dataclass; each key is a `setting(...)` whose metadata carries the unit, the
allowed range or choices and a one-line doc. The loader (`gatewayd.config.load`) validates TOML
against these classes, `gatewayd config-doc` renders docs/config.md from them, and the components
take their section object as their Fusion-style ``Settings``. Nothing else lists config keys.
"""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.calibration.settings import CalibrationConfig
from gatewayd.config.fields import section, setting
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings
from gatewayd.outputs.canopen.settings import CanOpenSettings
from gatewayd.outputs.j1939 import J1939Settings
from gatewayd.outputs.modbus.settings import ModbusSettings
from gatewayd.outputs.zenoh_settings import ZenohSettings
from gatewayd.profiles.settings import ProfileSettings
from gatewayd.sensors import registers as regs

ALL_ODRS = tuple(sorted({*regs.supported_odrs(regs.IIS2ICLX), *regs.supported_odrs(regs.ISM330DHCX)}))
ALL_ACCEL_FS = tuple(sorted({fs for table in regs.ACCEL_FS.values() for fs, _ in table.values()}))


@dataclass(frozen=True, slots=True)
class GatewaySettings:
    """Identity of this gateway and where it keeps its state."""

    id: str = setting("gw1", doc="Gateway id, used in zenoh keys and logs (letters, digits, '-', '_').")
    state_dir: str = setting("/var/lib/gatewayd", doc="Directory for calibration and saved parameters.")
    log_level: str = setting("info", doc="Log level.", choices=("debug", "info", "warning", "error"))


@dataclass(frozen=True, slots=True)
class BusSettings:
    """How the driver reaches the chip: a real I2C adapter, the built-in emulator, or your own factory."""

    kind: str = setting("emulator", doc="Bus implementation.", choices=("i2c", "emulator", "factory"))
    number: int = setting(1, doc="I2C adapter number N of /dev/i2c-N (kind = \"i2c\").", min=0, max=255)
    factory: str = setting("", doc="\"module:callable\" returning an object with the smbus2 subset "
                           "(kind = \"factory\").", example="mypkg.bridge:open_bus")


@dataclass(frozen=True, slots=True)
class EmulatorSettings:
    """The register-level chip emulator (bus kind = "emulator"): motion scenario, error model, clock."""

    scenario: str = setting("sweep", doc="True motion fed to the emulated chip.",
                            choices=("fixed", "sweep", "solar_day", "vehicle", "vibration", "replay"))
    seed: int = setting(1, doc="Random seed: the same seed gives the same samples.", min=0, max=2**32 - 1)
    speed: float = setting(1.0, doc="Emulated seconds per wall-clock second (tests run faster).",
                           min=0.01, max=1000.0)
    pitch_deg: float = setting(0.0, doc="Pose for `fixed` (and the centre of `sweep`).", unit="deg",
                               min=-90.0, max=90.0)
    roll_deg: float = setting(0.0, doc="Pose for `fixed` (and the centre of `sweep`).", unit="deg",
                              min=-180.0, max=180.0)
    sweep_amplitude_deg: float = setting(10.0, doc="Amplitude of the slow sweep on both axes.", unit="deg",
                                         min=0.0, max=90.0)
    sweep_period_s: float = setting(120.0, doc="Period of the slow sweep.", unit="s", min=1.0, max=86400.0)
    replay_file: str = setting("", doc="CSV of true motion for `replay` (columns t, pitch_deg, roll_deg, "
                               "optional ax, ay, az in g and gx, gy, gz in dps, temp).")
    temperature_c: float = setting(25.0, doc="Die temperature (start value for scenarios that vary it).",
                                   unit="degC", min=-40.0, max=105.0)
    errors: str = setting("typical", doc="Error model: `typical` (AN5551 Table 2 / datasheet typical, "
                          "a seeded draw per device), `ideal` (no errors but noise and quantisation), "
                          "`none` (not even noise).", choices=("typical", "ideal", "none"))
    freq_fine: int = setting(0, doc="INTERNAL_FREQ_FINE trim the emulated chip reports (signed).",
                             min=-128, max=127)


@dataclass(frozen=True, slots=True)
class SensorSettings:
    """The sensor: which chip, where, and how it is configured."""

    id: str = setting("tilt0", doc="Sensor id, used in zenoh keys and logs.")
    chip: str = setting("iis2iclx", doc="Chip kind (both answer WHO_AM_I 0x6B, so it is configured).",
                        choices=regs.CHIPS)
    address: int = setting(0x6A, doc="7-bit I2C address (0x6A with SA0 low, 0x6B with SA0 high).",
                           choices=regs.I2C_ADDRESSES)
    odr_hz: float = setting(52.0, doc="Output data rate (IIS2ICLX up to 833 Hz; ISM330DHCX up to 6667 Hz); "
                            "gyro and accelerometer run at the same rate.", unit="Hz", choices=ALL_ODRS)
    accel_full_scale_g: float = setting(2.0, doc="Accelerometer full scale (IIS2ICLX 0.5/1/2/3 g; "
                                        "ISM330DHCX 2/4/8/16 g).", unit="g", choices=ALL_ACCEL_FS)
    gyro_full_scale_dps: float = setting(500.0, doc="Gyro full scale (ISM330DHCX only).", unit="dps",
                                         choices=tuple(regs.GYRO_FS))
    lpf2_divisor: int = setting(0, doc="Accelerometer LPF2 cut-off as ODR/divisor; 0 = LPF2 off "
                                "(bandwidth ODR/2).", choices=(0, *regs.LPF2_DIVISORS))
    fifo_watermark: int = setting(16, doc="FIFO watermark in samples (the sensor task reads a batch when "
                                  "this many are waiting).", min=1, max=200)
    temperature_batch_hz: float = setting(1.6, doc="Temperature words batched in the FIFO.", unit="Hz",
                                          choices=(1.6, 12.5, 52.0))
    read_timeout_s: float = setting(0.5, doc="No new sample for this long marks outputs stale and "
                                    "triggers recovery.", unit="s", min=0.01, max=60.0)
    bus: BusSettings = section(BusSettings, "Sensor bus.")
    emulator: EmulatorSettings = section(EmulatorSettings, "Emulated chip (bus kind = \"emulator\").")


@dataclass(frozen=True, slots=True)
class EstimatorSettings:
    """How samples become angles."""

    mode: str = setting("static", doc="`static`: accelerometer only (AN5551 sections 1-2); `dynamic`: "
                        "gyro and accelerometer fusion (ISM330DHCX).", choices=("static", "dynamic"))
    average_samples: int = setting(1, doc="Moving average over n samples before the angles (AN5551 eq. 10): "
                                   "noise falls by sqrt(n), latency grows by (n-1)/2 samples.",
                                   min=1, max=4096)
    lowpass_hz: float = setting(0.0, doc="First-order low-pass on the accelerometer before the angles; "
                                "0 = off.", unit="Hz", min=0.0, max=1000.0)
    rest_tolerance_g: float = setting(0.05, doc="|a| further than this from 1 g flags NOT_AT_REST "
                                      "(static mode; on a 2-axis sensor only |(x, y)| > 1 g + this is "
                                      "visible).", unit="g", min=0.001, max=1.0)
    dynamic: DynamicTiltSettings = section(DynamicTiltSettings, "Dynamic tilt (mode = \"dynamic\").")


@dataclass(frozen=True, slots=True)
class SlopeAxisSettings:
    """One CiA 410 slope axis: output = sign * source angle + offset + differential offset.

    ``invert`` is the operating parameter's inversion bit (6011h/6021h bit 0); ``offset_deg`` is the
    slope offset (6013h/6023h) that a preset (6012h/6022h) computes as preset - current angle;
    ``differential_offset_deg`` (6014h/6024h) is the user's own additional shift.
    """

    invert: bool = setting(False, doc="Invert the sign of the source angle (CiA 410 operating parameter "
                           "bit 0).")
    offset_deg: float = setting(0.0, doc="Slope offset; a preset or zero-set writes it.", unit="deg",
                                min=-360.0, max=360.0)
    differential_offset_deg: float = setting(0.0, doc="Differential offset added after the offset.",
                                             unit="deg", min=-360.0, max=360.0)


@dataclass(frozen=True, slots=True)
class SlopeSettings:
    """The two slope axes every output reports (CiA 410 longitudinal and lateral, J1939, Modbus, zenoh)."""

    source: str = setting("dual_plane", doc="Which AN5551 angles feed the axes: `dual_plane` = theta "
                          "(eq. 4) and psi (eq. 5); `pitch_roll` = pitch and roll (eq. 8).",
                          choices=("dual_plane", "pitch_roll"))
    longitudinal: SlopeAxisSettings = section(SlopeAxisSettings, "Longitudinal slope (theta or pitch).")
    lateral: SlopeAxisSettings = section(SlopeAxisSettings, "Lateral slope (psi or roll).")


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
