"""BROAD trials (../shared/data/imu/broad) in gatewayd units, and the inclination-error metric.

Shared by `benchmarks/fusion.py` and the tests so that both measure exactly the same thing. The
metric is BROAD's `calculateInclinationError`: the angle between the estimated and the reference up
vector in the sensor frame, evaluated only where ``movement`` is True and the reference is finite
(see ../shared/data/imu/README.md). No misalignment is removed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

G_BROAD = 9.81  # m/s^2 per g used for the unit conversion (the README's "+9.81*up at rest")

#: BROAD trial groups (by trial number), as in ../shared/reference/fusion.md section 5.
GROUPS: dict[str, tuple[int, ...]] = {
    "rotation": (1, 2, 4, 5, 6, 8, 9),
    "slow translation": (10, 11, 14),
    "fast translation": (15, 18),
    "tapping": (24,),
    "vibration": (26,),
    "magnet (6D: motion)": (28, 29, 31, 32, 33, 35, 36),
}


def broad_dir() -> Path:
    """`$GATEWAYD_BROAD_DIR`, else ``<repo>/../shared/data/imu/broad`` (CI puts shared/ beside the clone)."""
    env = os.environ.get("GATEWAYD_BROAD_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "imu" / "broad"


def trial_paths(directory: Path | None = None) -> list[Path]:
    d = directory or broad_dir()
    return sorted(d.glob("*.npz")) if d.is_dir() else []


def group_of(name: str) -> str:
    num = int(name.split("_", 1)[0])
    for g, nums in GROUPS.items():
        if num in nums:
            return g
    return "other"


@dataclass(frozen=True)
class Trial:
    """One trial in gatewayd units: accel in g, gyro in dps (bias left in), time in s."""

    name: str
    fs: float
    t: np.ndarray
    accel_g: np.ndarray  # (N, 3)
    gyro_dps: np.ndarray  # (N, 3)
    up_ref: np.ndarray  # (N, 3), NaN where the markers were lost
    mask: np.ndarray  # (N,) bool: movement phase and finite reference

    @property
    def group(self) -> str:
        return group_of(self.name)

    def segment(self, start_s: float, stop_s: float) -> Trial:
        """A time slice (for fast tests); the filter then starts wherever the slice starts."""
        i0, i1 = (round(v * self.fs) for v in (start_s, stop_s))
        return Trial(self.name, self.fs, self.t[i0:i1] - self.t[i0], self.accel_g[i0:i1],
                     self.gyro_dps[i0:i1], self.up_ref[i0:i1], self.mask[i0:i1])


def up_from_quat(q: np.ndarray) -> np.ndarray:
    """Up (earth z) in the sensor frame for sensor->earth quaternions w,x,y,z: R(q)^T e_z."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)


def load_trial(path: Path | str) -> Trial:
    path = Path(path)
    d = np.load(path)
    up_ref = up_from_quat(d["quat_ref"])
    mask = d["movement"].astype(bool) & np.isfinite(up_ref).all(axis=1)
    return Trial(
        name=path.stem,
        fs=float(d["fs"]),
        t=d["t"].astype(float),
        accel_g=d["acc"].astype(float) / G_BROAD,
        gyro_dps=np.degrees(d["gyr"].astype(float)),
        up_ref=up_ref,
        mask=mask,
    )


def find_trial(prefix: str, directory: Path | None = None) -> Path | None:
    """The trial file whose name starts with ``prefix`` (e.g. "15_"), or None."""
    for p in trial_paths(directory):
        if p.name.startswith(prefix):
            return p
    return None


def inclination_error_deg(up_est: np.ndarray, up_ref: np.ndarray) -> np.ndarray:
    """Angle between two up vectors per row (degrees); the estimate is normalised first."""
    u = np.asarray(up_est, dtype=float)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    c = np.clip(np.sum(u * up_ref, axis=1), -1.0, 1.0)
    return np.degrees(np.arccos(c))


def error_stats(err: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """RMSE, p95 and max of the inclination error over the evaluated samples (degrees)."""
    e = err[mask]
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"rmse": float("nan"), "p95": float("nan"), "max": float("nan"), "n": 0}
    return {"rmse": float(np.sqrt(np.mean(e * e))), "p95": float(np.percentile(e, 95)),
            "max": float(np.max(e)), "n": int(e.size)}
