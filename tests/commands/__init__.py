"""Tests of gatewayd/commands/."""
