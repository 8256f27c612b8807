"""Typical figures of the supported chips, read from the one place they are defined.

The packaged parameter files ``gatewayd/data/sensors/<chip>.toml`` carry every figure with its
source; the emulator's error model validates and uses all of them (`gatewayd.emulator.errors`),
while estimators and calibration only need a few typical values (noise densities, to predict their
own error). This reader gives them those values without depending on the emulator.
"""

from __future__ import annotations

import functools
import tomllib
from importlib import resources
from typing import Any


@functools.cache
def _figures(chip: str) -> dict[str, Any]:
    path = resources.files("gatewayd").joinpath("data", "sensors", f"{chip}.toml")
    return tomllib.loads(path.read_text(encoding="utf-8"))


def typical(chip: str, key: str) -> float:
    """The typical (1-sigma) value of ``key`` ("accel.noise_density_ug", "gyro.noise_density_mdps", ...)."""
    group, _, name = key.partition(".")
    try:
        return float(_figures(chip)[group][name]["value"])
    except (FileNotFoundError, KeyError) as exc:
        raise KeyError(f"gatewayd/data/sensors/{chip}.toml has no figure {key}") from exc


def accel_noise_density_g(chip: str) -> float:
    """White-noise density of the accelerometer, g/sqrt(Hz)."""
    return typical(chip, "accel.noise_density_ug") * 1e-6


def gyro_noise_density_dps(chip: str) -> float:
    """White-noise density of the gyroscope, dps/sqrt(Hz)."""
    return typical(chip, "gyro.noise_density_mdps") * 1e-3
