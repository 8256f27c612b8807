"""Shared test infrastructure by concern (daemon, config, CANopen, slcan, Modbus, web).

Test modules import from here, never from each other; pytest fixtures built on these live in
tests/conftest.py.
"""
