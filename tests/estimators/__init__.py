"""Tests of gatewayd/estimators/."""
