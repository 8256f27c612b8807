"""The ``[outputs.modbus]`` table: TCP and RTU transports, word order, write protection.

Kept in the output's own package (the schema nests it as one section) so the Modbus keys are
declared next to the code that reads them. Defaults give the embedded default: TCP on loopback
127.0.0.1:5020, RTU off (there is no serial port by default), writes off.
"""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.config.fields import Rule, section, setting

BAUD_RATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200)
PARITIES = ("none", "even", "odd")
PARITY_CODE = {"none": "N", "even": "E", "odd": "O"}  # pyserial's letters


@dataclass(frozen=True, slots=True)
class ModbusTcpSettings:
    """Modbus TCP server: any number of clients, one live register map shared with RTU."""

    enabled: bool = setting(True, doc="Serve Modbus TCP.")
    host: str = setting("127.0.0.1", doc="Address to bind (0.0.0.0 for every interface).",
                        example="0.0.0.0")
    port: int = setting(5020, doc="TCP port (502 is the standard port and needs privileges).",
                        min=1, max=65535)
    unit_id: int = setting(1, doc="Unit id answered (0 and 255, the Modbus/TCP 'direct' ids, are "
                           "answered too); another id gets exception 0x0B.", min=1, max=247)
    max_connections: int = setting(32, doc="Connections served at once. At the cap a new one replaces "
                                   "the connection idle the longest (idle 2 s or more), else it is closed "
                                   "at once.", min=1, max=1000)
    max_connections_per_peer: int = setting(8, doc="Connections served at once from one address; more "
                                            "are closed at once.", min=1, max=1000)
    idle_timeout_s: float = setting(60.0, doc="A connection without a request for this long is closed.",
                                    unit="s", min=1.0, max=86400.0)


@dataclass(frozen=True, slots=True)
class ModbusRtuSettings:
    """Modbus RTU slave on a serial port (RS-485 or RS-232), at the same time as TCP."""

    enabled: bool = setting(False, doc="Serve Modbus RTU on `port`.")
    port: str = setting("", doc="Serial device (required when enabled).", example="/dev/ttyUSB0")
    baudrate: int = setting(19200, doc="Bit rate.", unit="bit/s", choices=BAUD_RATES)
    parity: str = setting("even", doc="Parity (the Modbus default is even; with `none` the spec asks "
                          "for 2 stop bits).", choices=PARITIES)
    stop_bits: int = setting(1, doc="Stop bits.", choices=(1, 2))
    unit_id: int = setting(1, doc="Slave address on the line; requests for any other address get "
                           "no answer, as on a multi-drop line; broadcast writes (address 0) are "
                           "executed without an answer.", min=1, max=247)
    rs485: str = setting("off", doc="RS-485 driver direction control: `off` (auto-direction "
                         "transceiver, RS-232, a pty) or `kernel` (the serial driver toggles RTS, "
                         "TIOCSRS485).", choices=("off", "kernel"))
    rts_level_for_tx: bool = setting(True, doc="RTS level while sending (rs485 = \"kernel\").")
    delay_before_tx_s: float = setting(0.0, doc="RTS set to first bit (rs485 = \"kernel\").", unit="s",
                                       min=0.0, max=0.1)
    delay_before_rx_s: float = setting(0.0, doc="Last bit to RTS released (rs485 = \"kernel\").",
                                       unit="s", min=0.0, max=0.1)


@dataclass(frozen=True, slots=True)
class ModbusSettings:
    """Modbus server for PLCs (TCP and RTU at once); the register map is in docs/modbus.md."""

    enabled: bool = setting(True, doc="Serve Modbus.")
    rate_hz: float = setting(0.0, doc="Results taken per second of sensor time; 0 = every sample "
                             "(the newest is always served).", unit="Hz", min=0.0, max=10000.0)
    word_order: str = setting("big", doc="Order of the two registers of every 32-bit value: `big` = "
                              "high word first, `little` = low word first. Bytes inside a register "
                              "are always big-endian (Modbus).", choices=("big", "little"))
    writes_enabled: bool = setting(False, doc="Allow holding-register writes (configuration, zero-set, "
                                   "preset, save). Off: every write gets exception 01.")
    unlock_window_s: float = setting(10.0, doc="After the unlock key is written, writes on the same TCP "
                                     "connection (or the RTU line) are accepted for this long.", unit="s",
                                     min=1.0, max=3600.0)
    tcp: ModbusTcpSettings = section(ModbusTcpSettings, "Modbus TCP.")
    rtu: ModbusRtuSettings = section(ModbusRtuSettings, "Modbus RTU.")


def rtu_port_problem(m: ModbusSettings) -> str | None:
    """Cross-key rule (`rules` below): an enabled RTU server needs its serial port."""
    if m.enabled and m.rtu.enabled and not m.rtu.port.strip():
        return 'a serial device such as "/dev/ttyUSB0" when outputs.modbus.rtu.enabled = true'
    return None


def rules() -> list[Rule]:
    """Cross-key rules of [outputs.modbus] (collected by gatewayd.config.rules)."""
    return [Rule("outputs.modbus.rtu.port", ("outputs.modbus.rtu.enabled", "outputs.modbus.enabled"),
                 "Required when outputs.modbus.rtu.enabled = true.",
                 lambda c: rtu_port_problem(c.outputs.modbus))]
