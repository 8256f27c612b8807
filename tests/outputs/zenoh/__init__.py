"""Tests of gatewayd/outputs/zenoh/."""
