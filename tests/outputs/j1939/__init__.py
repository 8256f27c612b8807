"""Tests of gatewayd/outputs/j1939/."""
