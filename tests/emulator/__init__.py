"""Tests of gatewayd/emulator/."""
