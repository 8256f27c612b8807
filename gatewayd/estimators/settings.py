"""Settings of the angle estimators and of the slope axes, with the rules that tie them to the sensor.

`EstimatorSettings` chooses static (AN5551) or dynamic (gyro fusion) tilt; `SlopeSettings` is the CiA
410 slope arithmetic every output reports. The schema nests them as [estimator] and [slope].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gatewayd.config.fields import Rule, section, setting
from gatewayd.config.toml import format_number, toml_string
from gatewayd.estimators.dynamic_settings import DynamicTiltSettings
from gatewayd.sensors.datasheet import GYRO_CHIPS, has_gyro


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


def _mode_rule(c: Any) -> str | None:
    if c.estimator.mode != "dynamic" or has_gyro(c.sensor.chip):
        return None
    return (f'"static" for chip {c.sensor.chip}: dynamic tilt fuses the gyro '
            f"(sensor.chip = {', '.join(toml_string(g) for g in GYRO_CHIPS)})")


def _lowpass_rule(c: Any) -> str | None:
    lp, odr = c.estimator.lowpass_hz, c.sensor.odr_hz
    if lp == 0.0 or lp < odr / 2:
        return None
    return (f"0 (off) or below {format_number(odr / 2)} Hz, half of sensor.odr_hz = {format_number(odr)} "
            "(a low-pass above the Nyquist frequency does nothing)")


def rules() -> list[Rule]:
    """Cross-key rules of [estimator]: the mode the chip allows, a low-pass below Nyquist."""
    return [
        Rule("estimator.mode", ("sensor.chip",), f'"dynamic" needs a gyro: sensor.chip = '
             f'{", ".join(toml_string(g) for g in GYRO_CHIPS)}.', _mode_rule),
        Rule("estimator.lowpass_hz", ("sensor.odr_hz",), "0 (off) or below half of sensor.odr_hz.",
             _lowpass_rule),
    ]
