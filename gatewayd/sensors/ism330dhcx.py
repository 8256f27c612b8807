"""ST ISM330DHCX: 3-axis accelerometer + 3-axis gyro; gyro and accel run (and are batched) at one ODR.

The FIFO holds a gyro and an accel word per tick, sharing the tag byte's TAG_CNT; no ST source fixes
their order, so the family driver pairs them by TAG_CNT.
"""

from __future__ import annotations

from gatewayd.sensors import registers as R
from gatewayd.sensors.lsm6dsx import Lsm6dsxDriver


class Ism330dhcxDriver(Lsm6dsxDriver):
    CHIP = R.ISM330DHCX
    ACCEL_AXES = 3
    HAS_GYRO = True
