"""The config check's copy of the PDO-mappable objects equals the object dictionary's own table.

`outputs/canopen/settings.py` keeps `PDO_BITS` so validating a config imports no CAN stack (issue 18);
od.py stays the one source of truth and this test fails (printing the literal to paste) when they part.
"""

from __future__ import annotations

from gatewayd.outputs.canopen.od import OBJECTS
from gatewayd.outputs.canopen.settings import PDO_BITS, TpdoSettings, derive_pdo_bits, tpdo_settings_problem


def test_pdo_bits_is_od_py_s_table() -> None:
    derived = derive_pdo_bits()
    literal = "\n".join(f"    (0x{i:04X}, {s}): {b}," for (i, s), b in derived.items())
    assert derived == PDO_BITS, f"re-derive PDO_BITS in outputs/canopen/settings.py:\n{literal}"
    assert len(derived) >= 4  # the table is not empty: slopes 6010h/6020h/6110h/6120h at least


def test_every_mappable_object_passes_and_the_rest_get_od_py_s_message() -> None:
    for (index, sub), bits in PDO_BITS.items():
        text = f"{index:04X}" if sub == 0 else f"{index:04X}.{sub:X}"
        assert tpdo_settings_problem(TpdoSettings(mapping=(text,))) is None, text
        assert bits in (8, 16, 32)
    unmappable = next(f"{o.index:04X}" for o in OBJECTS if o.kind == "VAR" and not o.entries[0].pdo)
    assert "cannot be mapped" in (tpdo_settings_problem(TpdoSettings(mapping=(unmappable,))) or "")
    assert "does not exist" in (tpdo_settings_problem(TpdoSettings(mapping=("7000",))) or "")
    assert "expected hex" in (tpdo_settings_problem(TpdoSettings(mapping=("60x1",))) or "")
    # 3 x 32 bits: over one frame
    too_long = tpdo_settings_problem(TpdoSettings(mapping=("6110", "6120", "2100.2")))
    assert too_long is not None and "96 bits" in too_long
