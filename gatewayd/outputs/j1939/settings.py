"""``[outputs.j1939]``: the J1939 node's settings and their cross-key rules (collected by
`gatewayd.config.rules`). No python-can import: the config collector reads this module."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gatewayd.config.fields import Rule, setting
from gatewayd.outputs.can_settings import BITRATES


@dataclass(frozen=True, slots=True)
class J1939Settings:
    """SAE J1939 slope sensor messages (SSI2/SSI) with a claimed address."""

    enabled: bool = setting(True, doc="Run the J1939 node (the embedded default: on a python-can "
                            "`virtual` channel).")
    interface: str = setting("virtual", doc="python-can interface (`socketcan`, `slcan`, `pcan`, ...); "
                             "the same interface and channel as [outputs.canopen] shares one bus.",
                             example="socketcan")
    channel: str = setting("gatewayd", doc="python-can channel (`can0`, a serial port, ...).",
                           example="can0")
    bitrate: int = setting(250_000, doc="Bit rate (J1939-11: 250 kbit/s; ignored by `virtual`).",
                           unit="bit/s", choices=BITRATES)
    open_delay_s: float = setting(0.0, doc="slcan only: wait after opening the serial port.", unit="s",
                                  min=0.0, max=10.0)
    rate_hz: float = setting(200.0, doc="Results per second handed to the node (the frames have their "
                             "own periods); 0 = every sample.", unit="Hz", min=0.0, max=10000.0)
    source_address: int = setting(128, doc="Preferred source address (claimed at start).", min=0, max=253)
    arbitrary_address_capable: bool = setting(True, doc="On a lost address contention take a free address "
                                              "in address_min..address_max (NAME bit 63).")
    address_min: int = setting(128, doc="Lowest address taken after a lost contention.", min=0, max=253)
    address_max: int = setting(247, doc="Highest address taken after a lost contention.", min=0, max=253)
    identity_number: int = setting(0, doc="NAME identity number (21 bit); 0 = derived from gateway.id.",
                                   min=0, max=2**21 - 1)
    manufacturer_code: int = setting(0, doc="NAME manufacturer code (11 bit, assigned by SAE).", min=0,
                                     max=2**11 - 1)
    function: int = setting(145, doc="NAME function (145 = inertial sensor, as SICK TMS/TMM88).", min=0,
                            max=255)
    function_instance: int = setting(0, doc="NAME function instance.", min=0, max=31)
    ecu_instance: int = setting(0, doc="NAME ECU instance.", min=0, max=7)
    vehicle_system: int = setting(0, doc="NAME vehicle system.", min=0, max=127)
    vehicle_system_instance: int = setting(0, doc="NAME vehicle system instance.", min=0, max=15)
    industry_group: int = setting(0, doc="NAME industry group (0 global, 2 agriculture, 3 construction, "
                                  "...).", min=0, max=7)
    priority: int = setting(3, doc="Priority of SSI2/SSI (J1939 default 3).", min=0, max=7)
    ssi2_period_ms: int = setting(10, doc="SSI2 (PGN 61481) period; 0 = not sent.", unit="ms", min=0,
                                  max=60000)
    ssi_period_ms: int = setting(0, doc="SSI (PGN 61459, +-64 deg at 0.002 deg) period; 0 = not sent.",
                                 unit="ms", min=0, max=60000)


# --- cross-key rules of [outputs.j1939] (collected by gatewayd.config.rules) ----------------------


def _j1939_range_rule(c: Any) -> str | None:
    j = c.outputs.j1939
    return None if j.address_min <= j.address_max else \
        f"at most outputs.j1939.address_max = {j.address_max}"


def _can_bitrate_rule(c: Any) -> str | None:
    co, j = c.outputs.canopen, c.outputs.j1939
    if not (co.enabled and j.enabled) or (co.interface, co.channel) != (j.interface, j.channel) \
            or co.bitrate == j.bitrate:
        return None
    return (f"{co.bitrate} as outputs.canopen.bitrate: both use {co.interface} {co.channel!r}, "
            "one bus has one bit rate")


def rules() -> list[Rule]:
    """Cross-key rules of [outputs.j1939] (the bit rate it shares with CANopen on one bus)."""
    return [
        Rule("outputs.j1939.address_min", ("outputs.j1939.address_max",),
             "At most outputs.j1939.address_max.", _j1939_range_rule),
        Rule("outputs.j1939.bitrate", ("outputs.j1939.interface", "outputs.j1939.channel",
                                       "outputs.canopen.bitrate", "outputs.canopen.interface",
                                       "outputs.canopen.channel"),
             "The same as outputs.canopen.bitrate when both use the same interface and channel.",
             _can_bitrate_rule),
    ]
