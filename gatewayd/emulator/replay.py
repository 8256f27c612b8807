"""True motion replayed from a CSV trace (``scenario = "replay"``): a recorded or designed pose history."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

from gatewayd.emulator.kinematics import PoseScenario, times
from gatewayd.emulator.source import MotionTruth
from gatewayd.geometry import pose_matrix

REPLAY_REQUIRED = ("t", "pitch_deg", "roll_deg")
REPLAY_OPTIONAL = ("ax", "ay", "az", "gx", "gy", "gz", "temp")


class Replay(PoseScenario):
    """True motion from a CSV file, linearly interpolated (held before the first / after the last row).

    Columns (header row required): ``t`` (s, increasing), ``pitch_deg``, ``roll_deg``; optional
    ``ax, ay, az``: *linear* (non-gravitational) acceleration in the sensor frame, g, added to the
    gravity reaction; ``gx, gy, gz``: sensor-frame rate, dps (otherwise derived from the pose
    history, yaw taken as 0); ``temp``: die temperature, degrees C. Roll is unwrapped before
    interpolation so a trace through ±180 deg does not spin the sensor.
    """

    def __init__(self, csv_path: str | Path, loop: bool = False) -> None:
        self.path = Path(csv_path)
        self.loop = loop
        cols = self._read(self.path)
        self.t = cols["t"]
        self.pitch = cols["pitch_deg"]
        self.roll = np.degrees(np.unwrap(np.radians(cols["roll_deg"])))
        self.accel = np.stack([cols[k] for k in ("ax", "ay", "az")], axis=1) if "ax" in cols else None
        self.gyro = np.stack([cols[k] for k in ("gx", "gy", "gz")], axis=1) if "gx" in cols else None
        self.temp = cols.get("temp")

    @staticmethod
    def _read(path: Path) -> dict[str, np.ndarray]:
        try:
            with path.open(newline="") as fh:
                rows = list(csv.reader(fh))
        except OSError as exc:
            raise ValueError(f"replay file {path}: cannot read ({exc.strerror})") from exc
        rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
        if not rows:
            raise ValueError(f"replay file {path}: empty (need a header row "
                             f"{', '.join(REPLAY_REQUIRED)}, ...)")
        header = [h.strip() for h in rows[0]]
        missing = [c for c in REPLAY_REQUIRED if c not in header]
        if missing:
            raise ValueError(f"replay file {path}: missing column(s) {', '.join(missing)} (header: {header})")
        unknown = [c for c in header if c not in REPLAY_REQUIRED + REPLAY_OPTIONAL]
        if unknown:
            raise ValueError(f"replay file {path}: unknown column(s) {', '.join(unknown)} "
                             f"(allowed: {', '.join(REPLAY_REQUIRED + REPLAY_OPTIONAL)})")
        for group in (("ax", "ay", "az"), ("gx", "gy", "gz")):
            present = [c for c in group if c in header]
            if present and len(present) != 3:
                raise ValueError(f"replay file {path}: columns {', '.join(group)} go together, got only "
                                 f"{', '.join(present)}")
        data = np.empty((len(rows) - 1, len(header)))
        for i, row in enumerate(rows[1:], start=2):
            if len(row) != len(header):
                raise ValueError(f"replay file {path}, line {i}: {len(row)} fields, header has {len(header)}")
            for j, cell in enumerate(row):
                try:
                    data[i - 2, j] = float(cell)
                except ValueError:
                    raise ValueError(f"replay file {path}, line {i}, column {header[j]}: "
                                     f"not a number: {cell!r}") from None
        if data.shape[0] < 1:
            raise ValueError(f"replay file {path}: no data rows")
        if not np.all(np.isfinite(data)):
            i = int(np.argwhere(~np.isfinite(data))[0, 0]) + 2
            raise ValueError(f"replay file {path}, line {i}: non-finite value")
        cols = {h: data[:, j] for j, h in enumerate(header)}
        bad = np.nonzero(np.diff(cols["t"]) <= 0)[0]
        if bad.size:
            i = int(bad[0]) + 3
            raise ValueError(f"replay file {path}, line {i}: t must increase ({cols['t'][bad[0] + 1]} after "
                             f"{cols['t'][bad[0]]})")
        if np.any(np.abs(cols["pitch_deg"]) > 90.0):
            i = int(np.argmax(np.abs(cols["pitch_deg"]) > 90.0)) + 2
            raise ValueError(f"replay file {path}, line {i}: pitch_deg outside -90..90")
        return cols

    def _tt(self, t: np.ndarray) -> np.ndarray:
        if self.loop and self.t.shape[0] > 1:
            return self.t[0] + np.mod(t - self.t[0], self.t[-1] - self.t[0])
        return t

    def _interp(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.interp(self._tt(t), self.t, y)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        return pose_matrix(self._interp(t, self.pitch), self._interp(t, self.roll))

    def angular_rate_dps(self, t: np.ndarray) -> np.ndarray:
        if self.gyro is None:
            return super().angular_rate_dps(t)
        return np.stack([self._interp(t, self.gyro[:, k]) for k in range(3)], axis=1)

    def temperature_c(self, t: np.ndarray) -> np.ndarray:
        return super().temperature_c(t) if self.temp is None else self._interp(t, self.temp)

    def truth(self, t: np.ndarray) -> MotionTruth:
        tr = super().truth(t)
        if self.accel is None:
            return tr
        t = times(t)
        lin = np.stack([self._interp(t, self.accel[:, k]) for k in range(3)], axis=1)
        return dataclasses.replace(tr, specific_force_g=tr.specific_force_g + lin)
