"""ST ISM330DHCX: 3-axis accelerometer + 3-axis gyro; gyro and accel run (and are batched) at one ODR.

The FIFO holds a gyro word then an accel word per tick; the family driver pairs them.
"""

from __future__ import annotations

from gatewayd.sensors import registers as R
from gatewayd.sensors.lsm6dsx import Lsm6dsxDriver


class Ism330dhcxDriver(Lsm6dsxDriver):
    CHIP = R.ISM330DHCX
    ACCEL_AXES = 3
    HAS_GYRO = True
