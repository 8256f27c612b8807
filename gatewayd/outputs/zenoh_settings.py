"""Compatibility: ``[outputs.zenoh]`` moved to `gatewayd.outputs.zenoh.settings`.

Kept only because gatewayd/config/schema.py and config/rules.py still import it here; delete it
once they import `gatewayd.outputs.zenoh.settings`.
"""

from gatewayd.outputs.zenoh.settings import ZenohSettings, rules

__all__ = ["ZenohSettings", "rules"]
