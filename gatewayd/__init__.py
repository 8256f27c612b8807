"""gatewayd: an industrial tilt gateway (IIS2ICLX / ISM330DHCX to CANopen, J1939, Modbus, zenoh)."""

__version__ = "0.1.0"
