"""Tests of gatewayd/calibration/."""
