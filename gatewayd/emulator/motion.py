"""The emulator's true motion, by its old name: re-exports for importers outside the emulator's owner.

The code lives by concern: rotations and quaternions in `gatewayd.geometry`, the scenario interface
in `gatewayd.emulator.kinematics`, temperature profiles in `gatewayd.emulator.temperature`, the
scenario library and `make_scenario` in `gatewayd.emulator.scenarios`, the CSV trace in
`gatewayd.emulator.replay`. New code imports from those; this module goes once its last importers
(tests of the estimators and profiles) have moved.
"""

from __future__ import annotations

from gatewayd.emulator.kinematics import G0, PoseScenario, Scenario, WithTemperature, times, with_temperature
from gatewayd.emulator.replay import REPLAY_OPTIONAL, REPLAY_REQUIRED, Replay
from gatewayd.emulator.scenarios import (
    FixedPose,
    PlaneRotation,
    PoseTrajectory,
    Shocks,
    SlowSweep,
    SolarTrackerDay,
    Vehicle,
    Vibration,
    make_scenario,
)
from gatewayd.emulator.temperature import (
    ConstantTemperature,
    DiurnalTemperature,
    PiecewiseTemperature,
    TemperatureProfile,
    TemperatureRamp,
    TemperatureSweep,
    as_profile,
)
from gatewayd.geometry import (
    angles_from_up,
    matrix_from_rotvec,
    plane_matrix,
    pose_matrix,
    rot_x,
    rot_y,
    rot_z,
    rotvec_from_matrix,
    up_from_angles,
)

__all__ = [
    "G0", "REPLAY_OPTIONAL", "REPLAY_REQUIRED", "ConstantTemperature", "DiurnalTemperature", "FixedPose",
    "PiecewiseTemperature", "PlaneRotation", "PoseScenario", "PoseTrajectory", "Replay", "Scenario",
    "Shocks", "SlowSweep", "SolarTrackerDay", "TemperatureProfile", "TemperatureRamp", "TemperatureSweep",
    "Vehicle", "Vibration", "WithTemperature", "angles_from_up", "as_profile", "make_scenario",
    "matrix_from_rotvec", "plane_matrix", "pose_matrix", "rot_x", "rot_y", "rot_z", "rotvec_from_matrix",
    "times", "up_from_angles", "with_temperature",
]
