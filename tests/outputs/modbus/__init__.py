"""Tests of gatewayd/outputs/modbus/."""
