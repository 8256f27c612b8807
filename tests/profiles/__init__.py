"""Tests of gatewayd/profiles/."""
