"""Tests of gatewayd/config/."""
