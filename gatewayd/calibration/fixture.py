"""A calibration fixture for the emulator: a pose that can be commanded step by step.

The production form of `gatewayd calibrate tumble` moves the part to each position and records it;
on the emulator this scenario plays the fixture: `move_to` schedules a smooth move (keyframes on the
rotation group, `PoseTrajectory.from_keyframes`) from the current instant on. It lives beside the
physics, not in the chip model: the register-level chip, bus and driver run unchanged. The physics
is built with ``lookahead_s = 0`` so no sample is precomputed before a move is commanded.
"""

from __future__ import annotations

import numpy as np

from gatewayd.emulator.kinematics import PoseScenario
from gatewayd.emulator.scenarios import PoseTrajectory
from gatewayd.emulator.temperature import as_profile
from gatewayd.geometry import plane_matrix, pose_matrix

# emulator poses of the tumble positions (pose_matrix pitch, roll): the reading is +1 g on the up axis
POSES_3AXIS = {"x_up": (90.0, 0.0), "x_down": (-90.0, 0.0), "y_up": (0.0, 90.0), "y_down": (0.0, -90.0),
               "z_up": (0.0, 0.0), "z_down": (0.0, 180.0)}
PLANE_ANGLE = {"0": 0.0, "90": 90.0, "180": 180.0, "270": 270.0}


def pose_rotation(name: str, accel_axes: int) -> np.ndarray:
    """World-to-sensor rotation (3, 3) of a tumble position (2-axis: upright in the plane)."""
    from gatewayd.calibration.tumble import canonical

    n = canonical(name, accel_axes)
    if accel_axes == 2:
        return plane_matrix(PLANE_ANGLE[n])[0]
    p, r = POSES_3AXIS[n]
    return pose_matrix(p, r)[0]


class Fixture(PoseScenario):
    """Holds a pose; `move_to(t, R, duration)` turns smoothly to R, arriving at t + duration."""

    def __init__(self, rotation: np.ndarray | None = None, temperature_c: float = 25.0) -> None:
        r0 = np.eye(3) if rotation is None else np.asarray(rotation, float)
        self._times: list[float] = [0.0]
        self._rots: list[np.ndarray] = [r0]
        self._traj = PoseTrajectory.from_keyframes([0.0], r0[None])
        self.temperature = as_profile(temperature_c)

    def move_to(self, t_now: float, rotation: np.ndarray, duration_s: float = 2.0) -> None:
        cur = self.rotation(np.array([t_now]))[0]
        self._times = [*(x for x in self._times if x < t_now), t_now, t_now + max(duration_s, 1e-3)]
        self._rots = [*self._rots[: len(self._times) - 2], cur, np.asarray(rotation, float)]
        self._traj = PoseTrajectory.from_keyframes(self._times, np.asarray(self._rots))

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return self._traj.rotation(t)

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        return self.temperature(t)
