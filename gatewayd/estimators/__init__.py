"""Estimators: samples in, angles out. `StaticTilt` (AN5551); the dynamic EKF lives in `.dynamic`."""

from gatewayd.estimators.result import INVALIDATING, ResultFlag, TiltBatch, TiltResult
from gatewayd.estimators.static import StaticTilt, StaticTiltInternalStates

__all__ = ["INVALIDATING", "ResultFlag", "StaticTilt", "StaticTiltInternalStates", "TiltBatch", "TiltResult"]
