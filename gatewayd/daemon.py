"""Compatibility: the daemon moved to `gatewayd.runtime.daemon`.

Kept only because tests and benchmarks outside the runtime's area still import it here
(tests/test_modbus_tcp.py, test_canopen_device.py, test_fuzz.py, test_calibration_daemon.py,
benchmarks/{soak,modbus,pipeline}.py); delete it once they import `gatewayd.runtime.daemon`.
"""

from gatewayd.runtime.daemon import Daemon, check_state_dir, run_daemon

__all__ = ["Daemon", "check_state_dir", "run_daemon"]
