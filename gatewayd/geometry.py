"""Rotations and quaternions: the one home of the frame conventions (emulator, calibration, estimators).

Vectorised over a leading axis. Conventions (they match `gatewayd.estimators.result`):

- An attitude is a rotation matrix ``C`` mapping world vectors (world z up) into the sensor frame:
  ``v_sensor = C @ v_world``. The up-vector is ``C @ [0, 0, 1]``, the third column of ``C``.
- ``pose_matrix(pitch, roll, yaw) = Rx(roll) @ Ry(pitch) @ Rz(yaw)`` gives
  ``up = [sin(pitch), cos(pitch)·sin(roll), cos(pitch)·cos(roll)]``, so ``pitch = asin(up_x)`` and
  ``roll = atan2(up_y, up_z)``.
- The sensor-frame angular rate follows from ``dC/dt = -[w x] C``: `rate_from_rotations` takes it
  from two attitudes a short time apart.
- A 2-axis sensor mounted upright (gravity in its x-y plane) at in-plane angle θ has
  ``up = [sin θ, cos θ, 0]`` (`plane_matrix`).
"""

from __future__ import annotations

import numpy as np

Z_UP = np.array([0.0, 0.0, 1.0])  # world up
UPRIGHT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # world z -> sensor +y


def rot_x(a: np.ndarray) -> np.ndarray:
    """Frame rotation about x by ``a`` rad, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0] = 1.0
    out[:, 1, 1], out[:, 1, 2] = c, s
    out[:, 2, 1], out[:, 2, 2] = -s, c
    return out


def rot_y(a: np.ndarray) -> np.ndarray:
    """Frame rotation about y such that ``rot_y(p) @ z = [sin p, 0, cos p]``, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 2] = c, s
    out[:, 1, 1] = 1.0
    out[:, 2, 0], out[:, 2, 2] = -s, c
    return out


def rot_z(a: np.ndarray) -> np.ndarray:
    """Frame rotation about z by ``a`` rad, shape (N, 3, 3)."""
    a = np.atleast_1d(a)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((a.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 1] = c, s
    out[:, 1, 0], out[:, 1, 1] = -s, c
    out[:, 2, 2] = 1.0
    return out


def pose_matrix(pitch_deg: np.ndarray | float, roll_deg: np.ndarray | float,
                yaw_deg: np.ndarray | float = 0.0) -> np.ndarray:
    """World-to-sensor rotation(s) for pitch/roll/yaw in degrees, shape (N, 3, 3)."""
    p, r, y = np.broadcast_arrays(np.atleast_1d(np.radians(pitch_deg)), np.atleast_1d(np.radians(roll_deg)),
                                  np.atleast_1d(np.radians(yaw_deg)))
    return rot_x(r) @ rot_y(p) @ rot_z(y)


def up_from_angles(pitch_deg: np.ndarray | float, roll_deg: np.ndarray | float) -> np.ndarray:
    """Unit up-vector(s) for pitch/roll in degrees, (N, 3)."""
    p, r = np.radians(np.atleast_1d(pitch_deg)), np.radians(np.atleast_1d(roll_deg))
    return np.stack([np.sin(p), np.cos(p) * np.sin(r), np.cos(p) * np.cos(r)], axis=-1)


def angles_from_up(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pitch_deg, roll_deg) of (N, 3) up-vectors: pitch = asin(up_x), roll = atan2(up_y, up_z)."""
    u = up / np.linalg.norm(up, axis=-1, keepdims=True)
    return np.degrees(np.arcsin(np.clip(u[..., 0], -1.0, 1.0))), np.degrees(np.arctan2(u[..., 1], u[..., 2]))


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) unit quaternions (w, x, y, z), w >= 0 (Shepperd)."""
    n = m.shape[0]
    q = np.empty((n, 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    i = k == 0
    if i.any():
        s = np.sqrt(1.0 + tr[i]) * 2.0
        q[i] = np.stack([0.25 * s, (m[i, 2, 1] - m[i, 1, 2]) / s, (m[i, 0, 2] - m[i, 2, 0]) / s,
                         (m[i, 1, 0] - m[i, 0, 1]) / s], axis=1)
    i = k == 1
    if i.any():
        s = np.sqrt(1.0 + m[i, 0, 0] - m[i, 1, 1] - m[i, 2, 2]) * 2.0
        q[i] = np.stack([(m[i, 2, 1] - m[i, 1, 2]) / s, 0.25 * s, (m[i, 0, 1] + m[i, 1, 0]) / s,
                         (m[i, 0, 2] + m[i, 2, 0]) / s], axis=1)
    i = k == 2
    if i.any():
        s = np.sqrt(1.0 + m[i, 1, 1] - m[i, 0, 0] - m[i, 2, 2]) * 2.0
        q[i] = np.stack([(m[i, 0, 2] - m[i, 2, 0]) / s, (m[i, 0, 1] + m[i, 1, 0]) / s, 0.25 * s,
                         (m[i, 1, 2] + m[i, 2, 1]) / s], axis=1)
    i = k == 3
    if i.any():
        s = np.sqrt(1.0 + m[i, 2, 2] - m[i, 0, 0] - m[i, 1, 1]) * 2.0
        q[i] = np.stack([(m[i, 1, 0] - m[i, 0, 1]) / s, (m[i, 0, 2] + m[i, 2, 0]) / s,
                         (m[i, 1, 2] + m[i, 2, 1]) / s, 0.25 * s], axis=1)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotvec_from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis * angle, rad) of (N, 3, 3) matrices (active rotation convention)."""
    q = quat_from_matrix(m)
    v = q[:, 1:]
    sin_half = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(sin_half, q[:, 0])
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-300), 2.0)
    return v * scale[:, None]


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors -> (N, 3, 3) matrices (Rodrigues)."""
    v = np.atleast_2d(v)
    th = np.linalg.norm(v, axis=1)
    k = v / np.where(th > 1e-300, th, 1.0)[:, None]
    kx = np.zeros((v.shape[0], 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    return np.eye(3)[None] + s * kx + c * (kx @ kx)


def rate_from_rotations(c_plus: np.ndarray, c_minus: np.ndarray, h: float) -> np.ndarray:
    """Sensor-frame rate (dps) from C(t+h) and C(t-h): ``dC/dt = -[w x] C`` -> ``w = -log(C+ C-^T) / 2h``.

    The rotation between the two is small, so the log is taken from the skew part with an exact
    angle (atan2 of sin and cos), valid up to 180 degrees.
    """
    d = c_plus @ np.swapaxes(c_minus, 1, 2)
    v = 0.5 * np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], axis=1)
    s = np.linalg.norm(v, axis=1)
    ang = np.arctan2(s, 0.5 * (d[:, 0, 0] + d[:, 1, 1] + d[:, 2, 2] - 1.0))
    scale = np.where(s > 1e-15, ang / np.maximum(s, 1e-300), 1.0)
    return np.degrees(-v * scale[:, None] / (2.0 * h))


def plane_matrix(angle_deg: np.ndarray | float, plane_tilt_deg: float = 0.0) -> np.ndarray:
    """Attitude of an upright-mounted sensor at in-plane angle θ (``up = [sin θ, cos θ, 0]``), (N, 3, 3)."""
    th = np.radians(np.atleast_1d(np.asarray(angle_deg, float)))
    return rot_z(th) @ rot_x(np.full(th.shape, -np.radians(plane_tilt_deg))) @ UPRIGHT

