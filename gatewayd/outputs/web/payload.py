"""What the page is sent: the live event, the status document, the command list, the tumble guide.

Everything is plain JSON made from the daemon's own records (`TiltResult.as_dict`, `GatewayStatus`
through `gatewayd.status.jsonable`, the command layer's `COMMANDS`), so the page shows the same
numbers and names as every protocol. Flags are also spelt out in words (`FLAG_WORDS`) for installers.
"""

from __future__ import annotations

import json
import math
from typing import Any

from gatewayd.calibration.tumble_session import STILL_STD_G  # the tumble's stillness threshold
from gatewayd.commands import COMMANDS
from gatewayd.estimators.result import FLAG_DESCRIPTIONS, INVALIDATING, ResultFlag, TiltResult, flag_items

# The page spells every flag out in words: from the one flag table (estimators/result.py).
FLAG_WORDS: dict[str, str] = {f.name: FLAG_DESCRIPTIONS[f] for f in flag_items()}
TUMBLE_COMMANDS = ("tumble_start", "tumble_step", "tumble_cancel")  # daemon side: see docs/web.md


def _num(x: Any) -> float | None:
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def live(result: TiltResult | None, status: Any, wall_s: float) -> dict[str, Any]:
    """The live event: the newest result (as every protocol sees it) and the fault state."""
    doc: dict[str, Any] = {"wall_s": wall_s}
    if result is not None:
        d = result.as_dict()
        d["profile"] = d.get("profile")
        doc["result"] = d
        doc["invalidating"] = [f.name for f in ResultFlag if f and f & INVALIDATING and f in result.flags]
    else:
        doc["result"] = None
    if status is not None:
        doc["fault"] = status.fault
        doc["ready"] = bool(status.ready)
        doc["stale"] = bool(getattr(status, "stale", False))
        doc["samples"] = int(status.samples)
    return doc


def status_doc(status: Any) -> dict[str, Any] | None:
    """The status block: outputs, counters, calibration (the newest result travels in `live`)."""
    if status is None:
        return None
    from gatewayd.outputs.snapshot import jsonable

    d = jsonable(status)
    d.pop("last_result", None)
    return d


def commands_doc() -> list[dict[str, Any]]:
    """Every named command with its typed arguments, for the page's forms."""
    out = []
    for spec in COMMANDS.values():
        args = [{"name": a.name, "type": a.type.__name__, "doc": a.doc, "unit": a.unit,
                 "min": _num(a.min), "max": _num(a.max),
                 "choices": list(a.choices) if a.choices is not None else None,
                 "default": a.default} for a in spec.args]
        out.append({"name": spec.name, "doc": spec.doc, "writes": spec.writes, "args": args})
    return sorted(out, key=lambda c: c["name"])


def tumble_doc(chip: str) -> dict[str, Any]:
    """The guided tumble's positions for this chip: name, gravity direction (the reading), words."""
    from gatewayd.calibration.tumble import DESCRIPTIONS, positions
    from gatewayd.sensors.datasheet import accel_axes

    axes = accel_axes(chip)
    return {
        "accel_axes": axes,
        "positions": [{"name": n, "up": list(u), "description": DESCRIPTIONS[n]}
                      for n, u in positions(axes).items()],
        "still_std_g": STILL_STD_G,
        "available": all(c in COMMANDS for c in TUMBLE_COMMANDS),
        "commands": list(TUMBLE_COMMANDS),
    }


def sse(event: str, data: Any) -> bytes:
    """One Server-Sent Event (a single data line: JSON has no raw newlines)."""
    from gatewayd.outputs.snapshot import jsonable

    text = json.dumps(jsonable(data), separators=(",", ":"), allow_nan=False)
    return f"event: {event}\ndata: {text}\n\n".encode()

