"""ST IIS2ICLX: 2-axis (X, Y) high-accuracy inclinometer accelerometer, no gyro, max ODR 833 Hz.

Its full-scale codes are not monotonic (00 = 0.5 g, 01 = 3 g, 10 = 1 g, 11 = 2 g); the table in
`gatewayd.sensors.registers` holds them, the shared family driver does the rest.
"""

from __future__ import annotations

from gatewayd.sensors import registers as R
from gatewayd.sensors.lsm6dsx import Lsm6dsxDriver


class Iis2iclxDriver(Lsm6dsxDriver):
    CHIP = R.IIS2ICLX
    ACCEL_AXES = 2
    HAS_GYRO = False
