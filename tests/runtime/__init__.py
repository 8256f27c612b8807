"""Tests of gatewayd/runtime/."""
