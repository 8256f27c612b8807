"""The ``[calibration]`` config section: knobs of the calibration procedures and the mounting.

Kept free of numpy and of the algorithms so the schema can import it cheaply. The knobs follow ST's
libraries (../shared/reference/features.md 1.2-1.4): MotionAC2's collection duration and noise
scale, MotionDI's AccThr / GyroThr still thresholds, MotionGT's bias-against-temperature learning.
"""

from __future__ import annotations

from dataclasses import dataclass

from gatewayd.config.fields import section, setting

AXIS_NAMES = ("x", "-x", "y", "-y", "z", "-z")


@dataclass(frozen=True, slots=True)
class RuntimeCalibrationSettings:
    """Runtime accelerometer calibration (MotionAC2-like): learn bias, scale and cross-axis while moving."""

    collection_s: float = setting(
        600.0,
        doc="Longest collection after `calibration_start`; it ends "
        "earlier once the quality is GOOD and min_collection_s has passed.",
        unit="s",
        min=10.0,
        max=86400.0,
    )
    min_collection_s: float = setting(
        30.0, doc="Shortest collection before a GOOD result ends it.", unit="s", min=1.0, max=86400.0
    )
    window_s: float = setting(
        0.5,
        doc="Still-window length: samples are averaged per window and a "
        "window is kept only if it is still (noise_scale).",
        unit="s",
        min=0.05,
        max=10.0,
    )
    noise_scale: float = setting(
        4.0,
        doc="A window is still when each axis' standard deviation is below "
        "noise_scale times the noise the chip's noise density predicts "
        "(AN5551 eq. 13) plus motion_tolerance_g.",
        min=1.0,
        max=100.0,
    )
    motion_tolerance_g: float = setting(
        0.005,
        doc="Allowed per-window spread from slow motion (a "
        "turn at 1 deg/s spreads a 0.5 s window by 2.5 mg RMS; "
        "window per 0.1 deg/s).",
        unit="g",
        min=0.0,
        max=0.1,
    )
    sector_deg: float = setting(
        15.0,
        doc="Pose diversity unit: the circle (2-axis) or sphere (3-axis) "
        "is divided in sectors of this size; quality grows with sectors covered.",
        unit="deg",
        min=2.0,
        max=45.0,
    )
    frame: str = setting(
        "triangular",
        doc="Which correction the fit returns, since gravity alone cannot "
        "see a rotation of the sensor frame: `triangular` (the y axis, and on 3 axes "
        "also z, defines the frame; cross-axis is x seeing y, MotionAC2-style) or "
        "`symmetric` (the smallest correction). The remaining rotation is a mounting "
        "angle: zero-set removes it.",
        choices=("triangular", "symmetric"),
    )
    learn_temperature: bool = setting(
        True,
        doc="Keep the points per temperature bin and fit bias against "
        "temperature when bins at least temperature_span_c apart are OK.",
    )
    temperature_bin_c: float = setting(
        10.0, doc="Width of a temperature bin for runtime learning.", unit="degC", min=1.0, max=50.0
    )
    temperature_span_c: float = setting(
        20.0, doc="Least temperature span before a learnt tempco is used.", unit="degC", min=2.0, max=145.0
    )
    accuracy_deg: float = setting(
        0.05,
        doc="Tilt accuracy the runtime calibration is held to. A 2-axis turn cannot see the frame "
        "rotation (part of the cross-axis); where the bound it states for it (from the chip's data "
        "file) exceeds this, the result says so and proposes `calibration_reference` (a known angle "
        "or a known 0/180 deg reversal), a zero-set or the tumble. `gatewayd budget --accuracy` "
        "takes the same figure.",
        unit="deg",
        min=0.001,
        max=10.0,
    )


@dataclass(frozen=True, slots=True)
class GyroCalibrationSettings:
    """Gyro bias at rest (MotionDI gyro calibration) and bias against temperature (MotionGT)."""

    enabled: bool = setting(True, doc="Estimate the gyro zero-rate bias whenever the device is still.")
    acc_thr_g: float = setting(
        0.004,
        doc="Still when each accelerometer axis' standard deviation in the "
        "window is below this (MotionDI AccThr).",
        unit="g",
        min=0.0001,
        max=1.0,
    )
    gyro_thr_dps: float = setting(
        0.3,
        doc="Still when each gyro axis' standard deviation in the window is below this (MotionDI GyroThr).",
        unit="dps",
        min=0.001,
        max=50.0,
    )
    window_s: float = setting(0.5, doc="Still-detection window.", unit="s", min=0.05, max=10.0)
    time_constant_s: float = setting(
        120.0,
        doc="Memory of the at-rest estimate: a longer one averages "
        "more noise away, a shorter one follows drift faster.",
        unit="s",
        min=1.0,
        max=86400.0,
    )
    learn_temperature: bool = setting(
        True, doc="Learn bias against temperature at rest (MotionGT) and use it while the device moves."
    )
    temperature_bin_c: float = setting(
        5.0, doc="Temperature bin of the bias-against-temperature table.", unit="degC", min=0.5, max=50.0
    )
    save_interval_s: float = setting(
        600.0,
        doc="Longest time between writes of the learnt gyro model to "
        "the calibration store (0 = never write it).",
        unit="s",
        min=0.0,
        max=86400.0,
    )


@dataclass(frozen=True, slots=True)
class MountingSettings:
    """How the sensor sits in the machine: an axis remap, then a small alignment rotation."""

    x: str = setting(
        "x", doc="Which sensor axis becomes the machine's x (x, -x, y, -y, z, -z).", choices=AXIS_NAMES
    )
    y: str = setting("y", doc="Which sensor axis becomes the machine's y.", choices=AXIS_NAMES)
    z: str = setting(
        "z", doc="Which sensor axis becomes the machine's z (2-axis sensors: keep z).", choices=AXIS_NAMES
    )
    roll_deg: float = setting(
        0.0,
        doc="Alignment rotation about machine x, after the remap (3-axis).",
        unit="deg",
        min=-45.0,
        max=45.0,
    )
    pitch_deg: float = setting(
        0.0,
        doc="Alignment rotation about machine y, after the remap (3-axis).",
        unit="deg",
        min=-45.0,
        max=45.0,
    )
    yaw_deg: float = setting(
        0.0,
        doc="Alignment rotation about machine z (the sensing plane of a 2-axis sensor).",
        unit="deg",
        min=-45.0,
        max=45.0,
    )


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """Calibration: the stored result (state_dir/calibration.json) and the procedures that make it."""

    enabled: bool = setting(True, doc="Apply the stored calibration (false: raw readings, for diagnosis).")
    temperature_compensation: bool = setting(
        True, doc="Apply the stored bias/sensitivity temperature coefficients."
    )
    min_apply_quality: str = setting(
        "OK", doc="Least quality of a runtime result that is applied.", choices=("OK", "GOOD")
    )
    runtime: RuntimeCalibrationSettings = section(
        RuntimeCalibrationSettings, "Runtime accelerometer calibration."
    )
    gyro: GyroCalibrationSettings = section(
        GyroCalibrationSettings, "Gyro bias at rest and against temperature."
    )
    mounting: MountingSettings = section(MountingSettings, "Mounting: axis remap and alignment.")
