"""Mounting through the real path: emulated chip -> driver -> Pipeline (calibration stage, estimator).

The emulated part is mounted in the machine by a rotation R (x_machine = R x_sensor): the chip sees
the machine's pose turned by R^T. With the same R in ``[calibration.mounting]`` the pipeline must
report the machine's pitch and roll; without it, it reports the sensor's (a check that can fail).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gatewayd.calibration.mounting import mounting_matrix
from gatewayd.calibration.settings import MountingSettings
from gatewayd.config.load import ConfigError, loads_config
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.scenarios import PoseTrajectory
from gatewayd.geometry import pose_matrix
from gatewayd.pipeline import Pipeline
from tests.calibration_rig import rig
from tests.support.daemon import start, stop

MACHINE_POSES = [(10.0, -20.0), (-25.0, 5.0), (3.0, 40.0)]  # (pitch, roll) of the machine, deg
HOLD_S = 3.0


def config(state: Path, chip: str, mounting: dict[str, object], mode: str = "static") -> object:
    lines = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in mounting.items())
    text = f"""
[gateway]
state_dir = "{state}"
[sensor]
chip = "{chip}"
odr_hz = 104
[sensor.bus]
kind = "emulator"
[estimator]
mode = "{mode}"
[calibration.mounting]
{lines}
"""
    return loads_config(text, "<test>")


def machine_readings(chip: str, mounting: dict[str, object], applied: bool, tmp_path: Path) -> np.ndarray:
    """(pitch, roll) means the pipeline reports, per machine pose, for a part mounted by ``mounting``."""
    axes = 2 if chip == "iis2iclx" else 3
    r_mount = mounting_matrix(MountingSettings(**mounting), axes)  # type: ignore[arg-type]
    times, rots = [], []
    for i, (p, r) in enumerate(MACHINE_POSES):
        rot = r_mount.T @ pose_matrix(p, r)[0]  # world -> machine -> sensor
        times += [i * HOLD_S + 0.5, (i + 1) * HOLD_S]
        rots += [rot, rot]
    scn = PoseTrajectory.from_keyframes([0.0, *times], np.asarray([rots[0], *rots]))
    rg = rig(scn, ErrorModel.ideal(chip), seed=21, odr_hz=104.0)
    cfg = config(tmp_path, chip, mounting if applied else {})
    pipe = Pipeline(cfg, rg.info)  # type: ignore[arg-type]
    results = [pipe.update(b) for b in rg.read(len(MACHINE_POSES) * HOLD_S + 0.5)]
    rg.close()
    t = np.concatenate([res.t for res in results])
    pitch = np.concatenate([res.pitch_deg for res in results])
    roll = np.concatenate([res.roll_deg for res in results])
    out = []
    for i in range(len(MACHINE_POSES)):
        sel = (t >= i * HOLD_S + 1.0) & (t < (i + 1) * HOLD_S)
        out.append((pitch[sel].mean(), roll[sel].mean()))
    return np.asarray(out)


# Bound: ideal chip, white noise only. 2.0 s of 104 Hz means: IIS2ICLX 15 µg/√Hz * sqrt(1.6 * 52 Hz)
# = 137 µg per sample (ISM330DHCX 60 µg/√Hz: 0.55 mg), / sqrt(208) -> 38 µg, 0.002 deg (1 sigma) on
# pitch and < 0.006 deg on a roll at cos(pitch) cos(roll) >= 0.65; plus 16-bit quantisation (61 µg
# at 2 g, averaged). 0.03 deg is > 5 sigma. A missing or wrong mounting is off by degrees.
TOL_DEG = 0.03

MOUNTINGS = {
    "iis2iclx upside down": ("iis2iclx", {"x": "x", "y": "-y", "z": "-z"}),
    "iis2iclx 90 deg about Z + 4 deg yaw": ("iis2iclx", {"x": "y", "y": "-x", "z": "z", "yaw_deg": 4.0}),
    "ism330dhcx upside down": ("ism330dhcx", {"x": "x", "y": "-y", "z": "-z"}),
    "ism330dhcx 90 deg about Z": ("ism330dhcx", {"x": "-y", "y": "x", "z": "z"}),
    "ism330dhcx on its side + alignment": (
        "ism330dhcx",
        {"x": "z", "y": "y", "z": "-x", "roll_deg": 3.0, "pitch_deg": -2.0, "yaw_deg": 5.0},
    ),
}


@pytest.mark.parametrize("name", list(MOUNTINGS))
def test_the_machine_reads_its_own_pitch_and_roll(name: str, tmp_path: Path) -> None:
    chip, mounting = MOUNTINGS[name]
    truth = np.asarray(MACHINE_POSES)
    got = machine_readings(chip, mounting, True, tmp_path)
    np.testing.assert_allclose(got, truth, atol=TOL_DEG)
    raw = machine_readings(chip, mounting, False, tmp_path)
    assert np.max(np.abs(raw - truth)) > 3.0  # without the mounting the sensor's own pose shows


def test_a_2_axis_sensor_refuses_a_mounting_that_needs_its_missing_z(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"calibration\.mounting.*2-axis sensor has no z axis"):
        config(tmp_path, "iis2iclx", {"x": "z", "y": "y", "z": "-x"})
    with pytest.raises(ConfigError, match=r"not a right-handed"):
        config(tmp_path, "ism330dhcx", {"x": "x", "y": "x", "z": "z"})


async def test_daemon_upside_down_part_reads_the_machine_pose(tmp_path: Path) -> None:
    """Daemon + emulator: the part is emulated at roll + 180 deg (upside down about x) and the config
    says so; every published result reads the machine's pitch 10 / roll -20 (single results: IIS2ICLX
    137 µg noise -> 0.008 deg pitch, 0.009 deg roll at 1 sigma; 0.06 deg is 6 sigma)."""
    extra = '[calibration.mounting]\ny = "-y"\nz = "-z"\n'
    d, task, out = await start(tmp_path, roll=160.0, extra=extra)
    try:
        import asyncio

        await asyncio.sleep(0.5)
        rs = [r for r in out.results[-5:] if r.valid]
        assert rs
        for r in rs:
            assert r.pitch_deg == pytest.approx(10.0, abs=0.06)
            assert r.roll_deg == pytest.approx(-20.0, abs=0.06)
            assert math.isfinite(r.slope_long_deg)
    finally:
        await stop(d, task)
