"""Calibration over a drawn population of IIS2ICLX devices (issue 15), for the tests and the benchmark.

Not a test module. Each device is ``ErrorModel.typical("iis2iclx", seed)``: every AN5551 Table 2 / §4
term drawn from gatewayd/data/sensors/iis2iclx.toml (offset, offset tempco, sensitivity, sensitivity
tempco, nonlinearity, a random full cross-axis matrix, noise; the changes over life with ``age``).

Procedures run two ways:

- ``path="driver"``: through the register-level emulator and the real driver (`calibration_rig`):
  the tumble's 4 still means, the temperature points, the runtime turn fed to the CalibrationStage;
- ``path="direct"``: the same procedure fed the device model's own still means (`AccelErrors.apply`
  plus the mean's noise, N(0, sigma / sqrt(n))): cheap, for populations in the tests. The tests check
  the two agree on a few devices.

The error is always measured the same way, independent of the estimate: the device model's reading at
every 5 deg of a full turn (truth: the pose) at each temperature, through the stage's correction, the
eq. 3 angle atan2(X, Y) against the pose, worst |error| over angle x temperature.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gatewayd.calibration.params import mat33, vec3
from gatewayd.calibration.runtime2d import FitResult, Runtime2D, cross_axis_max
from gatewayd.calibration.settings import CalibrationConfig, RuntimeCalibrationSettings
from gatewayd.calibration.stage import CalibrationStage, settings_from_record
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, SensorIdentity
from gatewayd.calibration.temperature import TemperatureCalibration, TemperatureFit
from gatewayd.calibration.tumble import Tumble, positions
from gatewayd.calibration.windows import accel_noise_sigma_g
from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.scenarios import FixedPose, PoseTrajectory
from gatewayd.geometry import plane_matrix
from gatewayd.sensors.base import SampleBatch
from gatewayd.sensors.datasheet import accel_axes
from tests.calibration_rig import concat, rig, tumble

CHIP = "iis2iclx"
ODR_HZ = 52.0
BANDWIDTH_HZ = ODR_HZ / 2.0
ANGLES_DEG = np.arange(0.0, 360.0, 5.0)
RANGE_C = (-40.0, 105.0)  # AN5551 Table 2 operating range
TEMPS_C = (-40.0, 25.0, 105.0)
TUMBLE_DWELL_S = 4.0
POINT_DWELL_S = 4.0
# 2-axis poses of the temperature procedure: the chamber's fixed pose (Y up) and the second pose
POSE_ROT = {"0": (0.0, 90.0), "90": (90.0, 0.0)}  # FixedPose(pitch, roll): Y up / X up


def device(seed: int, chip: str = CHIP, **overrides: object) -> ErrorModel:
    return ErrorModel.typical(chip, seed, **overrides)


def stage_for(accel: AccelCalibration, chip: str = CHIP) -> CalibrationStage:
    rec = CalibrationRecord(SensorIdentity(chip, "emulator", 0x6A), "test", "GOOD", accel=accel)
    return CalibrationStage(settings_from_record(rec))


def worst_tilt_error_3d_deg(model: ErrorModel, stage: CalibrationStage | None, n: int = 500,
                            temperature_c: float = 25.0) -> float:
    """3-axis: worst angle between the corrected reading and the true up (the pose) over ``n`` random
    orientations (a fixed draw, the same for every device), at ``temperature_c``."""
    u = np.random.default_rng(0x3D).normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    a = model.accel.apply(u, np.full(n, temperature_c))
    b = SampleBatch(t=np.arange(n) / ODR_HZ, accel_g=a, temperature_c=float(temperature_c), accel_axes=3)
    out = stage.update(b).accel_g if stage is not None else a
    cos = np.sum(out * u, axis=1) / np.linalg.norm(out, axis=1)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def worst_error_deg(model: ErrorModel, stage: CalibrationStage | None, temps: Sequence[float] = TEMPS_C,
                    zero_at_deg: float | None = None) -> float:
    """Worst |eq. 3 error| over a full turn x ``temps`` (the truth is the pose). ``zero_at_deg``: first
    subtract the error at that angle and 25 degC (a zero-set at a known angle)."""
    th = np.radians(ANGLES_DEG)
    f = np.stack([np.sin(th), np.cos(th), np.zeros_like(th)], axis=1)
    errs = []
    for temp in temps:
        a = model.accel.apply(f, np.full(th.size, temp))
        a[:, 2] = math.nan
        b = SampleBatch(t=np.arange(th.size) / ODR_HZ, accel_g=a, temperature_c=float(temp), accel_axes=2)
        out = stage.update(b).accel_g if stage is not None else a
        e = np.degrees(np.arctan2(out[:, 0], out[:, 1])) - ANGLES_DEG
        errs.append((e + 180.0) % 360.0 - 180.0)
    err = np.array(errs)
    if zero_at_deg is not None:
        i = int(np.argmin(np.abs(ANGLES_DEG - zero_at_deg)))
        j = int(np.argmin(np.abs(np.asarray(temps) - 25.0)))
        err = err - err[j, i]
    return float(np.max(np.abs(err)))


# --- the procedures ------------------------------------------------------------------------------

def tumble_calibration(model: ErrorModel, path: str, seed: int) -> AccelCalibration:
    """Multi-position tumble at 25 degC (4 positions on the IIS2ICLX, 6 on the ISM330DHCX): bias and
    matrix."""
    n = round(TUMBLE_DWELL_S * ODR_HZ)
    axes = accel_axes(model.chip)
    noise = accel_noise_sigma_g(model.chip, BANDWIDTH_HZ) / math.sqrt(n)
    if path == "driver":
        tb, r = tumble(model, dwell_s=TUMBLE_DWELL_S, seed=seed)
        r.close()
    else:
        rng = np.random.default_rng([seed, 0x7B])
        tb = Tumble(axes, noise_g=noise)
        for name, u in positions(axes).items():
            mean = model.accel.apply(np.array([u]), np.array([25.0]))[0]
            mean[:axes] += rng.normal(0.0, noise, axes)
            tb.record(name, mean, samples=n, temperature_c=25.0)
    fit, _ = tb.fit()
    return AccelCalibration(bias_g=tuple(fit.bias_g), matrix=tuple(map(tuple, fit.matrix)))


def temperature_fit(model: ErrorModel, poses: Sequence[str], path: str, seed: int) -> TemperatureFit:
    """AN5551 4.2 2-point run at the ends of the range in ``poses`` (raw still means)."""
    tc = TemperatureCalibration(reference_temp_c=25.0)
    n = round(POINT_DWELL_S * ODR_HZ)
    noise = accel_noise_sigma_g(CHIP, BANDWIDTH_HZ) / math.sqrt(n)
    rng = np.random.default_rng([seed, 0x7C])
    for pose in poses:
        pitch, roll = POSE_ROT[pose]
        for temp in RANGE_C:
            if path == "driver":
                rr = rig(FixedPose(pitch, roll).with_temperature(temp), model, seed=seed,
                         temperature_batch_hz=12.5)
                rr.read(1.0)
                _, a, _ = concat(rr.read(POINT_DWELL_S))
                rr.close()
                mean = a.mean(axis=0)
            else:
                u = np.array([[math.sin(math.radians(pitch)), math.cos(math.radians(pitch))
                               * math.sin(math.radians(roll)), 0.0]])
                mean = model.accel.apply(u, np.array([temp]))[0]
                mean[:2] += rng.normal(0.0, noise, 2)
                mean[2] = math.nan
            tc.add(temp, mean, pose)
    return tc.report()


def with_tempcos(base: AccelCalibration, fit: TemperatureFit) -> AccelCalibration:
    return AccelCalibration(bias_g=base.bias_g, matrix=base.matrix,
                            bias_tempco_g_per_c=tuple(fit.bias_tempco_g_per_c),
                            sensitivity_tempco_per_c=tuple(fit.sensitivity_tempco_per_c))


STEP_DEG, MOVE_S, DWELL_S = 15.0, 0.5, 1.5


def runtime_calibration(model: ErrorModel, seed: int, frame: str = "triangular",
                        temps: Sequence[float] = (25.0,)) -> CalibrationStage:
    """The stage's 2-axis runtime fit over a stepped turn (24 stops of 15 deg, 1.5 s still each: a boom
    or tracker moving in steps) at each of ``temps`` in turn (more than one: the stage learns the drift
    against temperature), through the driver; the stage holds the applied result."""
    r0 = rig(FixedPose(), model)
    cfg = CalibrationConfig(runtime=RuntimeCalibrationSettings(frame=frame, min_collection_s=1e4,
                                                               learn_temperature=len(temps) > 1))
    stage = CalibrationStage(info=r0.info, config=cfg)
    r0.close()
    stage.start_runtime()
    angles = np.arange(0.0, 360.0, STEP_DEG)
    times, rots = [0.0], [angles[0]]
    for i, ang in enumerate(angles):
        t0 = i * (MOVE_S + DWELL_S)
        times += [t0 + MOVE_S, t0 + MOVE_S + DWELL_S]
        rots += [ang, ang]
    for k, temp in enumerate(temps):
        scn = PoseTrajectory.from_keyframes(times, plane_matrix(np.asarray(rots))).with_temperature(temp)
        r = rig(scn, model, seed=seed + 7919 * k, temperature_batch_hz=12.5)
        for b in r.read(times[-1] + 0.5):
            stage.update(b)
        r.close()
    stage.stop_runtime()
    return stage


def runtime_fit_direct(model: ErrorModel, seed: int, turns: Sequence[tuple[float, Sequence[float]]],
                       windows: int = 3, accuracy_deg: float = 0.05) -> FitResult:
    """`Runtime2D` (as the stage builds it, learning temperature) fed the device model's own window
    means: ``turns`` = (temperature, stop angles) per turn, ``windows`` still 0.5 s windows per stop."""
    rng = np.random.default_rng([seed, 0x7D])
    n = round(0.5 * ODR_HZ)
    noise = accel_noise_sigma_g(CHIP, BANDWIDTH_HZ) / math.sqrt(n)
    rt = Runtime2D(noise_g=noise, cross_axis_max=cross_axis_max(CHIP), learn_temperature=True,
                   accuracy_deg=accuracy_deg)
    for temp, stops in turns:
        th = np.radians(np.asarray(stops, float))
        f = np.stack([np.sin(th), np.cos(th), np.zeros_like(th)], axis=1)
        a = model.accel.apply(f, np.full(th.size, temp))
        for j in range(th.size):
            for _ in range(windows):
                rt.add(a[j, :2] + rng.normal(0.0, noise, 2), temp)
    return rt.fit()


def accel_of(fit: FitResult, tempcos: bool = True) -> AccelCalibration:
    """The record's accel part of a runtime fit, with or without its learnt temperature terms."""
    zero = (0.0, 0.0, 0.0)
    return AccelCalibration(
        bias_g=vec3(fit.bias_g), matrix=mat33(fit.matrix),
        reference_temp_c=fit.temperature_c if math.isfinite(fit.temperature_c) else 25.0,
        bias_tempco_g_per_c=vec3(fit.bias_tempco_g_per_c) if tempcos else zero,
        sensitivity_tempco_per_c=vec3(fit.sensitivity_tempco_per_c) if tempcos else zero)


def reference_at(stage: CalibrationStage, model: ErrorModel, seed: int, angle_deg: float = 0.0) -> float:
    """`CalibrationStage.reference` after 2 s still at the plane angle ``angle_deg``, through the driver;
    the frame rotation it applied."""
    r = rig(PoseTrajectory.from_keyframes([0.0, 1.0], plane_matrix(np.array([angle_deg, angle_deg]))), model,
            seed=seed + 1)
    for b in r.read(2.0):
        stage.update(b)
    r.close()
    return float(stage.reference(angle_deg)["rotation_deg"])


@dataclass(frozen=True, slots=True)
class Stats:
    median: float
    p95: float
    worst: float
    n: int

    @classmethod
    def of(cls, x: Sequence[float]) -> Stats:
        a = np.asarray(x, float)
        return cls(float(np.median(a)), float(np.percentile(a, 95)), float(np.max(a)), int(a.size))
