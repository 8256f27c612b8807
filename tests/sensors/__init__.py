"""Tests of gatewayd/sensors/."""
