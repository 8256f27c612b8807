"""Cross-key rules of [sensor]: rates and full scales the chip has, gyro keys, bus, emulator, FIFO timing.

Above the drivers on purpose: the FIFO rule asks the driver's own register arithmetic (words per
sample differ by chip), so there is one definition of it. `gatewayd.config.rules` collects `rules()`.
"""

from __future__ import annotations

import re
from typing import Any

from gatewayd.config.fields import Rule, get_value, identifier_problem
from gatewayd.config.toml import format_choices, format_number, format_value
from gatewayd.sensors import registers as regs
from gatewayd.sensors.datasheet import GYRO_CHIPS, has_gyro
from gatewayd.sensors.open import driver_class
from gatewayd.sensors.settings import SensorSettings

GYRO_KEYS = ("sensor.gyro_full_scale_dps",)  # settings with no effect on a chip without a gyro

_FACTORY = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*")


def _odr_rule(c: Any) -> str | None:
    allowed = regs.supported_odrs(c.sensor.chip)
    if c.sensor.odr_hz in allowed:
        return None
    return f"one of {format_choices(allowed)} for chip {c.sensor.chip}"


def _accel_fs_rule(c: Any) -> str | None:
    allowed = tuple(sorted(fs for fs, _ in regs.ACCEL_FS[c.sensor.chip].values()))
    if c.sensor.accel_full_scale_g in allowed:
        return None
    return f"one of {format_choices(allowed)} for chip {c.sensor.chip}"


def _gyro_rule(key: str) -> Any:
    default = get_value(SensorSettings(), key.removeprefix("sensor."))

    def check(c: Any) -> str | None:
        if has_gyro(c.sensor.chip) or get_value(c, key) == default:
            return None
        return (f"no gyro setting (leave it out or at {format_value(default, key)}): chip {c.sensor.chip} "
                f"has no gyro; gyro settings apply to {', '.join(GYRO_CHIPS)} only")
    return check


def _factory_rule(c: Any) -> str | None:
    f = c.sensor.bus.factory
    if _FACTORY.fullmatch(f) or (f == "" and c.sensor.bus.kind != "factory"):
        return None
    return '"module:callable" (e.g. "mypkg.bridge:open_bus")' + (
        ' for sensor.bus.kind = "factory"' if c.sensor.bus.kind == "factory" else "")


def _replay_rule(c: Any) -> str | None:
    if c.sensor.emulator.scenario != "replay" or c.sensor.emulator.replay_file.strip():
        return None
    return 'the path of a motion CSV for sensor.emulator.scenario = "replay"'


def _timeout_rule(c: Any) -> str | None:
    try:
        samples = c.sensor.batch_samples
    except ValueError:
        return None  # the latency target itself is refused by its own rule
    period = samples / c.sensor.odr_hz
    if c.sensor.read_timeout_s > period:
        return None
    return (f"more than {format_number(round(period, 3))} s = FIFO batch / sensor.odr_hz "
            f"({samples} / {format_number(c.sensor.odr_hz)} Hz, the time one FIFO batch "
            "takes to fill); 2 to 3 times that leaves room for jitter")


def _watermark_rule(c: Any) -> str | None:
    """The driver's own register arithmetic decides (words per sample differ by chip): one definition."""
    try:
        driver_class(c.sensor.chip).build_config(c.sensor)
    except ValueError as exc:
        key, _, why = str(exc).partition(": ")
        if key.startswith("sensor.fifo_watermark"):
            return why
    return None


def chip_rules() -> list[Rule]:
    """What the configured chip has: rates, full scales, a gyro (checked first: others read these keys)."""
    return [
        Rule("sensor.odr_hz", ("sensor.chip",), "Must be a rate the chip has: IIS2ICLX 12.5-833 Hz, "
             "ISM330DHCX 12.5-6667 Hz.", _odr_rule),
        Rule("sensor.accel_full_scale_g", ("sensor.chip",), "Must be a full scale the chip has: IIS2ICLX "
             "0.5/1/2/3 g, ISM330DHCX 2/4/8/16 g.", _accel_fs_rule),
        *(Rule(k, ("sensor.chip",), f"Only for {', '.join(GYRO_CHIPS)}; must stay at its default on a chip "
               "without a gyro.", _gyro_rule(k)) for k in GYRO_KEYS),
    ]


def rules() -> list[Rule]:
    """The other [sensor] rules: bus factory, replay file, FIFO timing, id."""
    return [
        Rule("sensor.bus.factory", ("sensor.bus.kind",), 'Required as "module:callable" when '
             'sensor.bus.kind = "factory".', _factory_rule),
        Rule("sensor.emulator.replay_file", ("sensor.emulator.scenario",), 'Required when '
             'sensor.emulator.scenario = "replay".', _replay_rule),
        Rule("sensor.read_timeout_s", ("sensor.fifo_watermark", "sensor.max_latency_ms", "sensor.odr_hz"),
             "More than one FIFO batch (sensor.fifo_watermark, or the batch derived from "
             "sensor.max_latency_ms) / sensor.odr_hz, or every batch would look late.",
             _timeout_rule),
        Rule("sensor.fifo_watermark", ("sensor.chip", "sensor.odr_hz", "sensor.max_latency_ms"),
             "The FIFO words it takes must fit in half the FIFO (IIS2ICLX at most 184 samples, "
             "ISM330DHCX 97).", _watermark_rule),
        Rule("sensor.id", (), "Letters, digits, '-' and '_' only.",
             lambda c: identifier_problem(c.sensor.id)),
    ]
