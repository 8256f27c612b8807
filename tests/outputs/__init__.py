"""Tests of gatewayd/outputs/."""
