"""Calibration quality, defined once: the grade a fit earns, its code on every protocol, its meaning.

The fitters (2-axis runtime, tumble) grade a fit by name (``"GOOD"``); the calibration status carries
that name; Modbus input register 9 and CANopen 2200h.3 carry the code (the enum value), and the docs
of both are generated from `CalibrationQuality`. A name this table does not know reads as UNKNOWN (0),
so a protocol never fails on a new grade.
"""

from __future__ import annotations

import enum


class CalibrationQuality(enum.IntEnum):
    """The grade of a calibration fit; the value is the protocol code (ordered: higher is better)."""

    UNKNOWN = 0
    POOR = 1
    OK = 2
    GOOD = 3

    @property
    def description(self) -> str:
        return DESCRIPTIONS[self]

    @classmethod
    def parse(cls, name: object) -> CalibrationQuality:
        """The grade of a status value (case-insensitive name; anything else is UNKNOWN)."""
        return cls.__members__.get(str(name).upper(), cls.UNKNOWN)

    @property
    def usable(self) -> bool:
        """Good enough to store and apply (OK or GOOD)."""
        return self >= CalibrationQuality.OK


DESCRIPTIONS: dict[CalibrationQuality, str] = {
    CalibrationQuality.UNKNOWN: "not enough data to grade (or no calibration)",
    CalibrationQuality.POOR: "fit rejected: residuals, coverage or plausibility below OK (not applied)",
    CalibrationQuality.OK: "usable: within a few mg of the model",
    CalibrationQuality.GOOD: "residuals near the noise floor",
}

NAMES: tuple[str, ...] = tuple(q.name for q in CalibrationQuality)  # code -> name (the index)


def quality_code(name: object) -> int:
    """The protocol code of a status quality name (0 = UNKNOWN for anything unknown)."""
    return int(CalibrationQuality.parse(name))


def codes_text(lower: bool = True) -> str:
    """``"0 unknown, 1 poor, 2 ok, 3 good"``: the code list the protocol docs show."""
    return ", ".join(f"{int(q)} {q.name.lower() if lower else q.name}" for q in CalibrationQuality)


__all__ = ["DESCRIPTIONS", "NAMES", "CalibrationQuality", "codes_text", "quality_code"]
