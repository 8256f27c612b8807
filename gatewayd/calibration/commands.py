"""Compatibility: the calibration's named commands moved to `gatewayd.commands.calibration`
(registered whenever `gatewayd.commands` is imported).

Kept only because tests outside the command layer's area still import it to register the commands
(tests/test_calibration_daemon.py, tests/test_modbus_tcp.py); delete it once they do not.
"""

from gatewayd.commands.calibration import SPECS, TEACH_WINDOW_S, calibration_status

__all__ = ["SPECS", "TEACH_WINDOW_S", "calibration_status"]
