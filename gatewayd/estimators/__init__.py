"""Estimators: samples in, angles out. `static.StaticTilt` (AN5551) and `dynamic.DynamicTilt` (the EKF);
`result` holds the records they return."""
