"""The object dictionary is defined once: the committed EDS and docs/canopen.md are what the code
generates, the EDS loads in canopen's own parser with the same objects, and the config rules
refuse TPDO mappings the device could not send."""

from __future__ import annotations

from pathlib import Path

import canopen
import pytest

from gatewayd.config.load import ConfigError, loads_config
from gatewayd.outputs.canopen.eds import generate_eds, generate_markdown
from gatewayd.outputs.canopen.od import OBJECTS, build_od
from tests.helpers import REPO_ROOT

DOCS = REPO_ROOT / "docs"


def test_committed_eds_and_object_table_are_current() -> None:
    assert (DOCS / "gatewayd.eds").read_text(encoding="utf-8") == generate_eds(), \
        "docs/gatewayd.eds is stale: run `gatewayd canopen-docs`"
    assert (DOCS / "canopen.md").read_text(encoding="utf-8") == generate_markdown(), \
        "docs/canopen.md is stale: run `gatewayd canopen-docs`"


@pytest.mark.parametrize("node_id", [1, 10, 127])
def test_eds_loads_in_canopen_with_the_same_objects(node_id: int) -> None:
    od = canopen.import_od(str(DOCS / "gatewayd.eds"), node_id=node_id)
    ours = build_od(node_id)
    assert sorted(od) == sorted(ours) == sorted(o.index for o in OBJECTS)
    for obj in OBJECTS:
        for e in obj.entries:
            a = od[obj.index] if obj.kind == "VAR" else od[obj.index][e.sub]
            b = ours[obj.index] if obj.kind == "VAR" else ours[obj.index][e.sub]
            assert (a.data_type, a.access_type, a.pdo_mappable, a.default) == \
                (b.data_type, b.access_type, b.pdo_mappable, b.default), (hex(obj.index), e.sub)
    assert od[0x1800][1].default == 0x180 + node_id  # $NODEID resolved by the parser
    assert od[0x1801][1].default == 0x80000280 + node_id  # TPDO2 not valid by default
    assert od[0x1000].default == 0x0004019A
    assert od["Slope long16"].data_type == canopen.objectdictionary.INTEGER16


@pytest.mark.parametrize(("mapping", "why"), [
    ('["6010", "6110", "6120"]', "at most 64 bits"),
    ('["6011"]', "cannot be mapped"),
    ('["7000"]', "does not exist"),
    ('["zz"]', "expected hex"),
])
def test_bad_tpdo_mapping_is_refused_naming_the_key(mapping: str, why: str) -> None:
    with pytest.raises(ConfigError) as err:
        loads_config(f"[outputs.canopen.tpdo2]\nmapping = {mapping}\n", "x.toml")
    text = str(err.value)
    assert "x.toml: outputs.canopen.tpdo2.mapping" in text and why in text, text


def test_shared_bus_needs_one_bitrate() -> None:
    with pytest.raises(ConfigError) as err:
        loads_config("[outputs.canopen]\nenabled = true\n[outputs.j1939]\nenabled = true\n"
                     "bitrate = 500000\n", "x.toml")
    assert "outputs.j1939.bitrate = 500000" in str(err.value)


def test_shared_tables_feed_the_object_dictionary() -> None:
    """2200h.1 command codes, 2200h.3 quality codes, enum codes and the 2100h.6 flag list each come
    from their one table (gatewayd.codes, calibration.quality, estimators.result)."""
    from gatewayd.calibration.quality import CalibrationQuality
    from gatewayd.codes import CANOPEN_COMMANDS, ENUM_CODES
    from gatewayd.estimators.result import ResultFlag
    from gatewayd.outputs.canopen.od import BY_INDEX, ENUM_KEYS

    command = BY_INDEX[0x2200].entry(1)
    assert command is not None and command.high == max(CANOPEN_COMMANDS) == 6
    for code, c in CANOPEN_COMMANDS.items():
        assert f"{code} {c.canopen_doc}" in command.doc
    quality = BY_INDEX[0x2200].entry(3)
    assert quality is not None
    assert quality.doc == ", ".join(f"{int(q)} {q.name.lower()}" for q in CalibrationQuality)
    assert ENUM_KEYS is ENUM_CODES
    text = " ".join(generate_markdown().split())
    for f in ResultFlag:
        if f:
            assert f"0x{int(f):04X} " in text, f.name


def test_eds_validate_passes_without_a_message() -> None:
    """eds-utils' `eds-validate` (an independent CiA 306 reader) finds nothing to fix or warn about:
    FileInfo stamps, full-width mapping values, limits, sections."""
    import shutil
    import subprocess
    import sys

    tool = shutil.which("eds-validate") or str(Path(sys.executable).with_name("eds-validate"))
    assert Path(tool).exists(), "eds-validate missing: pip install eds-utils (the test extra)"
    out = subprocess.run([tool, str(DOCS / "gatewayd.eds")], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout == "" and out.stderr == "", out.stdout + out.stderr
    text = (DOCS / "gatewayd.eds").read_text(encoding="utf-8")
    for key in ("CreationTime=", "CreationDate=", "ModificationTime=", "ModificationDate=",
                "LSS_Supported=1"):
        assert key in text, key
    od = canopen.import_od(str(DOCS / "gatewayd.eds"), node_id=10)
    assert od[0x1003][0].max == 8 and od[0x1A00][3].default == 0x21000808  # 2100h.8 in TPDO1
