"""Tests of the shared CAN transport (gatewayd/outputs/can_bus.py): reopening after a loss."""
