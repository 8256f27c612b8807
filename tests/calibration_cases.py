"""Calibration accuracy cases shared by the calibration tests and benchmarks/calibration.py.

Not a test module: test modules and the benchmark import it, never each other.

2-axis: the IIS2ICLX with AN5551 Table 2 errors pinned, stepped round the circle (`circle_errors`) and
the note's prediction for it; 3-axis: a datasheet-typical ISM330DHCX at random still orientations
(`random_pose_errors`) and the runtime ellipsoid over still poses (`runtime_run`).
"""

from __future__ import annotations

import math

import numpy as np

from gatewayd.calibration.settings import CalibrationConfig, RuntimeCalibrationSettings
from gatewayd.calibration.stage import CalibrationStage, settings_from_record
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, SensorIdentity
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.scenarios import FixedPose, PoseTrajectory
from gatewayd.geometry import plane_matrix, pose_matrix
from tests.calibration_rig import PINNED_2AXIS, concat, rig, wrap180

MODEL_2AXIS = ErrorModel.ideal("iis2iclx", **PINNED_2AXIS)


STEP_DEG, MOVE_S, DWELL_S = 5.0, 0.5, 1.5


def circle_errors(
    stage: CalibrationStage | None,
    temperature: object = 25.0,
    model: ErrorModel = MODEL_2AXIS,
    period_deg: float = 360.0,
) -> np.ndarray:
    """Static tilt error (deg) of atan2(X, Y) (AN5551 eq. 3) at every 5 deg of a full turn.

    The fixture steps the angle (0.5 s move, 1.5 s dwell) and each pose is the mean of the middle
    1.0 s of its dwell (52 samples: 13 µg, 0.0008 deg of noise; 5 sigma over 72 poses 0.004 deg). A
    continuous turn would add the chip's filter latency (~35 ms, 0.035 deg at 1 deg/s), which is not
    a calibration error.
    """
    angles = np.arange(0.0, period_deg, STEP_DEG)
    times, rots = [], []
    for i, ang in enumerate(angles):
        t0 = i * (MOVE_S + DWELL_S)
        times += [t0 + MOVE_S, t0 + MOVE_S + DWELL_S]
        rots += [ang, ang]
    scn = PoseTrajectory.from_keyframes([0.0, *times], plane_matrix([0.0, *rots])).with_temperature(
        temperature
    )
    r = rig(scn, model, seed=11, temperature_batch_hz=12.5)
    batches = r.read(times[-1] + 0.5)
    if stage is not None:
        batches = [stage.update(b) for b in batches]
    t, a, _ = concat(batches)
    errs = []
    for i, ang in enumerate(angles):
        start = i * (MOVE_S + DWELL_S) + MOVE_S
        sel = (t >= start + 0.25) & (t < start + 1.25)
        x, y = a[sel, 0].mean(), a[sel, 1].mean()
        errs.append(wrap180(math.degrees(math.atan2(x, y)) - ang))
    return np.asarray(errs)


def predicted_max_error_deg() -> float:
    """AN5551 section 4: the eq. 3 angle of the reading these errors make, G (I + X) u + b, worst over
    the circle (the note's Fig. 8 bias, Fig. 14 sensitivity and 4.4 cross-axis cases, combined)."""
    th = np.radians(np.arange(0.0, 360.0, 0.05))
    u = np.stack([np.sin(th), np.cos(th)])
    x = np.array([[1.0, 0.01], [0.0, 1.0]]) @ u
    r = np.diag([1.02, 0.98]) @ x + np.array([[0.008], [-0.008]])
    return float(np.max(np.abs(wrap180(np.degrees(np.arctan2(r[0], r[1]) - th)))))


def stage_for(record_accel: AccelCalibration) -> CalibrationStage:
    rec = CalibrationRecord(SensorIdentity("iis2iclx", "emulator", 0x6A), "test", "GOOD", accel=record_accel)
    return CalibrationStage(settings_from_record(rec))


def runtime_stage(frame: str = "triangular", **kw: object) -> CalibrationStage:
    cfg = CalibrationConfig(runtime=RuntimeCalibrationSettings(frame=frame, min_collection_s=1e4, **kw))
    r = rig(FixedPose(), MODEL_2AXIS)
    stage = CalibrationStage(info=r.info, config=cfg)
    r.close()
    return stage


# --- 3-axis

# Datasheet-typical device (a seeded draw: bias ~10 mg, sensitivity ~1 %, cross-axis, nonlinearity);
# the pinned gyro bias makes the at-rest check exact.
MODEL_3AXIS = ErrorModel.typical(
    "ism330dhcx",
    seed=4,
    gyro_bias_dps=(0.35, -0.2, 0.12),
    gyro_bias_tempco_dps_per_c=0.0,
    gyro_bias_rw_dps_per_rt_s=0.0,
)


def random_pose_errors(stage: CalibrationStage | None, n: int = 24, seed: int = 2) -> np.ndarray:
    """Tilt error (deg: angle between measured and true up) at ``n`` random orientations, 1 s means."""
    meas, true = random_pose_ups(stage, n, seed)
    cos = np.sum(meas * true, axis=1) / np.linalg.norm(meas, axis=1)
    return np.degrees(np.arccos(np.minimum(1.0, cos)))


def random_pose_ups(
    stage: CalibrationStage | None, n: int = 24, seed: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """(measured 1 s mean readings, true up unit vectors), (n, 3) each, at ``n`` random orientations."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rots = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )
    times, keys = [0.0], [rots[0]]
    for i in range(n):
        times += [2.0 * i + 0.5, 2.0 * i + 2.0]
        keys += [rots[i], rots[i]]
    scn = PoseTrajectory.from_keyframes(times, np.asarray(keys))
    r = rig(scn, MODEL_3AXIS, seed=13)
    batches = r.read(2.0 * n + 0.5)
    if stage is not None:
        batches = [stage.update(b) for b in batches]
    t, a, _ = concat(batches)
    ups = []
    for i in range(n):
        sel = (t >= 2.0 * i + 0.75) & (t < 2.0 * i + 1.75)
        ups.append(a[sel].mean(axis=0))
    return np.asarray(ups), rots[:, :, 2]


def still_poses(n: int, seed: int, hold_s: float = 2.0, one_plane: bool = False) -> PoseTrajectory:
    """``n`` orientations (random over the sphere, or all about one axis), each held ``hold_s``."""
    if one_plane:
        p, r = np.zeros(n), np.linspace(-180.0, 180.0, n, endpoint=False)
    else:
        u = np.random.default_rng(seed).normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        p, r = np.degrees(np.arcsin(u[:, 0])), np.degrees(np.arctan2(u[:, 1], u[:, 2]))
    times, pp, rr = [0.0], [p[0]], [r[0]]
    for i in range(n):
        times += [hold_s * i + 0.5, hold_s * (i + 1)]
        pp += [p[i], p[i]]
        rr += [r[i], r[i]]
    return PoseTrajectory.from_keyframes(times, pose_matrix(np.array(pp), np.array(rr)))


def runtime_run(n: int, one_plane: bool = False) -> tuple[CalibrationStage, dict[str, object]]:
    """The stage's runtime (ellipsoid) calibration on the real driver over ``n`` still poses."""
    r0 = rig(FixedPose(), MODEL_3AXIS)
    cfg = CalibrationConfig(runtime=RuntimeCalibrationSettings(min_collection_s=1e4))
    stage = CalibrationStage(info=r0.info, config=cfg)
    r0.close()
    stage.start_runtime()
    r = rig(still_poses(n, 3, one_plane=one_plane), MODEL_3AXIS, seed=8)
    for b in r.read(2.0 * n + 0.5):
        stage.update(b)
    r.close()
    return stage, stage.stop_runtime()


def best_rotation(meas: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Kabsch: the rotation Q minimising sum |Q meas_i - true_i|^2."""
    u, _, vt = np.linalg.svd(true.T @ meas)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt
