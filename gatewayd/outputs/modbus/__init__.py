"""Modbus TCP and RTU server for PLCs: the register map (`map`), the servers (`server`), the settings.

Importing this package does not import pymodbus; `gatewayd.outputs.modbus.server` does.
"""
