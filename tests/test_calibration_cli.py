"""`gatewayd calibrate`: the fixture form of the tumble on the emulator, show/export/import/reset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gatewayd.calibration import store
from gatewayd.cli import main


def config(tmp_path: Path) -> str:
    p = tmp_path / "g.toml"
    p.write_text(f'[gateway]\nstate_dir = "{tmp_path / "state"}"\n[sensor.emulator]\nerrors = "typical"\n')
    return str(p)


def test_fixture_tumble_step_by_step_then_show_export_import_reset(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = config(tmp_path)
    assert main(["calibrate", "--config", cfg, "tumble", "--position", "0", "--dwell", "2"]) == 0
    # a step in the wrong pose is refused and the session keeps what was done
    assert (
        main(
            [
                "calibrate",
                "--config",
                cfg,
                "tumble",
                "--position",
                "180",
                "--emulate-pose",
                "90",
                "--dwell",
                "2",
            ]
        )
        == 1
    )
    out = capsys.readouterr().out
    assert "REFUSED: position 180" in out and "looks like 90" in out and "still to do: 90, 180, 270" in out
    script = tmp_path / "rest.txt"
    script.write_text("90\n180  # Y down\n270\n")
    assert main(["calibrate", "--config", cfg, "tumble", "--script", str(script), "--dwell", "2"]) == 0
    out = capsys.readouterr().out
    assert "quality GOOD" in out and "residuals (mg): 0 " in out
    rec = store.load(tmp_path / "state")
    assert rec is not None and rec.method == "tumble4" and rec.sensor.chip == "iis2iclx"
    assert not (tmp_path / "state" / "tumble-session.json").exists()
    exported = tmp_path / "cal.json"
    assert main(["calibrate", "--config", cfg, "export", str(exported)]) == 0
    assert main(["calibrate", "--config", cfg, "reset"]) == 0
    assert store.load(tmp_path / "state") is None
    bad = json.loads(exported.read_text())
    bad["accel"]["bias_g"][0] += 0.001
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main(["calibrate", "--config", cfg, "import", str(tmp_path / "bad.json")]) == 1
    assert "checksum" in capsys.readouterr().err
    assert main(["calibrate", "--config", cfg, "import", str(exported)]) == 0
    assert main(["calibrate", "--config", cfg, "show"]) == 0
    assert '"method": "tumble4"' in capsys.readouterr().out
