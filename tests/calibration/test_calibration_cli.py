"""`gatewayd calibrate`: the fixture form of the tumble on the emulator, show/export/import/reset."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from gatewayd.calibration import store
from gatewayd.cli import main
from tests.helpers import REPO_ROOT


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
    assert main(["calibrate", "--config", cfg, "import", str(tmp_path / "bad.json")]) == 2  # bad input
    assert "checksum" in capsys.readouterr().err
    assert main(["calibrate", "--config", cfg, "import", str(exported)]) == 0
    assert main(["calibrate", "--config", cfg, "show"]) == 0
    assert '"method": "tumble4"' in capsys.readouterr().out


def test_factory_temperature_run_two_point_and_n_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The chamber form on an emulated IIS2ICLX (typical draw): after the tumble at 25 degC, points
    at the die temperatures the chamber holds, then the fit into the stored calibration."""
    cfg = config(tmp_path)
    base = ["calibrate", "--config", cfg]
    script = tmp_path / "all.txt"
    script.write_text("0\n90\n180\n270\n")
    assert main([*base, "tumble", "--script", str(script), "--dwell", "2"]) == 0
    before = store.load(tmp_path / "state")
    assert before is not None and before.method == "tumble4"
    assert main([*base, "temperature", "--fit"]) == 1  # no points yet
    assert "need two or more" in capsys.readouterr().err
    for temp in (-20.0, 85.0):
        argv = [*base, "temperature", "--point", "--pose", "90", "--dwell", "5"]
        assert main([*argv, "--emulate-temperature", str(temp)]) == 0
    # one pose: x reads 1 g (offset and sensitivity drift mixed), y's "0 g" carries its cross-axis
    # share: refused, and the CLI names the 2-pose procedure
    assert main([*base, "temperature", "--fit"]) == 1
    err = capsys.readouterr().err
    assert "need 2 poses 90 deg apart" in err and "--pose 0 and --pose 90" in err
    for temp in (-20.0, 85.0):
        argv = [*base, "temperature", "--point", "--pose", "0", "--dwell", "5"]
        assert main([*argv, "--emulate-temperature", str(temp)]) == 0
    assert main([*base, "temperature", "--fit"]) == 0
    out = capsys.readouterr().out
    assert "4-point least-squares line" in out and "x offset+sensitivity, y offset+sensitivity" in out
    two = store.load(tmp_path / "state")
    assert two is not None and two.method == "tumble4"  # the tumble's bias and matrix are kept
    assert two.accel.bias_g == before.accel.bias_g and two.accel.matrix == before.accel.matrix
    # the emulated device's drift: ErrorModel.typical("iis2iclx", 1) (the config's seed)
    from gatewayd.emulator.errors import ErrorModel

    dev = ErrorModel.typical("iis2iclx", 1).accel
    kb_true = np.asarray(dev.bias_tempco_mg_per_c[:2]) * 1e-3
    # poses 90 (X up) and 0 (Y up): each axis reads ~1 g in one and ~0 g in the other, so offset and
    # sensitivity drift separate. 5 s means of 137 µg noise (8.5 µg) over 105 degC: 0.1 µg/degC
    np.testing.assert_allclose(two.accel.bias_tempco_g_per_c[:2], kb_true, atol=1e-6)
    np.testing.assert_allclose(two.accel.sensitivity_tempco_per_c[:2], dev.sensitivity_tempco_per_c[:2],
                               atol=2e-6)
    assert two.notes["temperature"]["fitted"][:2] == ["offset+sensitivity", "offset+sensitivity"]
    assert not (tmp_path / "state" / "temperature-session.json").exists()
    # N-point, two poses (Y up and Y down) at three temperatures: bias and sensitivity apart
    for temp in (-30.0, 25.0, 90.0):
        for pose in ("0", "180"):
            argv = [*base, "temperature", "--point", "--pose", pose, "--dwell", "5"]
            assert main([*argv, "--emulate-temperature", str(temp)]) == 0
    assert main([*base, "temperature", "--fit"]) == 0
    assert "6-point least-squares line" in capsys.readouterr().out
    n = store.load(tmp_path / "state")
    assert n is not None
    # y sees +1 g and -1 g: the even part is the bias drift, the odd part the sensitivity drift
    # (2 poses x 3 temperatures of 8.5 µg means: ~0.1 µg/degC and ~0.1 ppm/degC; bounds 10x)
    assert n.accel.bias_tempco_g_per_c[1] == pytest.approx(kb_true[1], abs=1e-6)
    assert n.accel.bias_tempco_g_per_c[0] == pytest.approx(kb_true[0], abs=1e-6)  # x ~0 g: offset only
    assert n.accel.sensitivity_tempco_per_c[1] == pytest.approx(dev.sensitivity_tempco_per_c[1], abs=2e-6)


# --- not root (issue 17) ---------------------------------------------------------------------------

NOBODY = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups",
          # only to reach the venv under /root (0700): search/read, never write; access(2) and every
          # write are still checked as nobody
          "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search"]


@pytest.mark.skipif(os.geteuid() != 0, reason="becoming user nobody needs root (setpriv)")
def test_non_root_user_reads_and_writes_the_per_user_store(request: pytest.FixtureRequest) -> None:
    """As the daemon does (runtime.storage.resolve_state_dir): with the default state directory not
    usable by this user (/var/lib/gatewayd root-only, or not creatable under /var/lib), `calibrate`
    uses the per-user store. Old code: a bare ``[Errno 13]``, or a directory the daemon never reads."""
    from gatewayd.config.statedir import DEFAULT_STATE_DIR

    top = Path(tempfile.mkdtemp(prefix="gatewayd-nobody-cal-", dir="/tmp"))  # nobody can search /tmp
    request.addfinalizer(lambda: shutil.rmtree(top, ignore_errors=True))
    top.chmod(0o755)
    home = top / "home"
    home.mkdir()
    home.chmod(0o777)
    cfg = top / "g.toml"  # the default gateway.state_dir: not configured
    cfg.write_text("[sensor.emulator]\n")
    record = store.CalibrationRecord(store.SensorIdentity("iis2iclx", "emulator", 0x6A), method="import",
                                     quality="GOOD", residual_mg=0.2)
    exported = top / "cal.json"
    exported.write_text(store.dumps(record))
    for p in (cfg, exported):
        p.chmod(0o644)
    env = {k: v for k, v in os.environ.items() if k != "XDG_STATE_HOME"}
    env.update(HOME=str(home), PYTHONPATH=str(REPO_ROOT), GATEWAYD_CONFIG=str(top / "missing.toml"))

    def calibrate(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*NOBODY, sys.executable, "-m", "gatewayd", "calibrate", *argv, "--config",
                               str(cfg)], capture_output=True, text=True, timeout=60, cwd=top, env=env,
                              check=False)

    user_store = home / ".local" / "state" / "gatewayd" / "calibration.json"
    probe = subprocess.run([*NOBODY, "test", "-w", DEFAULT_STATE_DIR], check=False)
    assert probe.returncode != 0, f"{DEFAULT_STATE_DIR} is writable by nobody: nothing to fall back from"
    r = calibrate("show")
    assert r.returncode == 0 and f"no calibration stored ({user_store})" in r.stdout, r
    r = calibrate("import", str(exported))
    assert r.returncode == 0 and str(user_store) in r.stdout, r
    r = calibrate("show")
    assert r.returncode == 0 and '"method": "import"' in r.stdout and "Traceback" not in r.stderr, r
    assert user_store.stat().st_uid == 65534  # written by nobody, in nobody's HOME
