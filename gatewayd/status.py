"""Compatibility: the status socket moved to `gatewayd.runtime.status`, `jsonable` to
`gatewayd.outputs.snapshot`.

Kept only because gatewayd/outputs/web/payload.py imports `jsonable` here; delete it once that
imports `gatewayd.outputs.snapshot.jsonable` (an output must not import the runtime).
"""

from gatewayd.outputs.snapshot import jsonable

__all__ = ["jsonable"]
