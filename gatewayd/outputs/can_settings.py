"""Facts about a CAN link that settings, rules and the transport all need (below the protocol stacks).

Kept apart from `can_bus` so the CANopen and J1939 settings (read by the config collector) import no
python-can code.
"""

from __future__ import annotations

# The CAN bit rates (bit/s) a node may be configured for: CiA 301 / CiA 102's list (LSS maps its own
# bit-timing table onto these, outputs/canopen/lss.py).
BITRATES = (10_000, 20_000, 50_000, 83_333, 100_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)
