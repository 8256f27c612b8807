"""Tests of gatewayd/outputs/web/."""
