"""Tests of gatewayd/budget/."""
