"""Compatibility: systemd notify moved to `gatewayd.runtime.systemd`.

Kept only because tests and benchmarks outside the runtime's area still import `Notifier` here
(tests/test_modbus_tcp.py, test_canopen_device.py, test_fuzz.py, test_calibration_daemon.py,
benchmarks/{soak,modbus,pipeline}.py); delete it once they import `gatewayd.runtime.systemd`.
"""

from gatewayd.runtime.systemd import Notifier

__all__ = ["Notifier"]
