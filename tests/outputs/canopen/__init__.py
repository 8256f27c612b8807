"""Tests of gatewayd/outputs/canopen/."""
