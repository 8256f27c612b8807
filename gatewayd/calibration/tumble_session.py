"""The guided tumble inside the running daemon: `gatewayd calibrate tumble`'s procedure without stopping it.

The commands `tumble_start`, `tumble_step {position}` and `tumble_cancel` (gatewayd.commands.calibration)
drive a `TumbleSession` the calibration stage feeds with every raw (uncalibrated, unmounted) batch, as
it feeds a runtime calibration: the tumble positions are gravity directions in the sensor frame, so
the step means must be taken before the correction they are about to replace.

A step is the mean of the newest ``dwell_s`` seconds of raw samples once every axis' standard
deviation over them is below `STILL_STD_G` (the CLI's threshold): the operator places the part, the
page shows it still, the click records at once; while the part still moves, the step waits (up to the
command's timeout) for a still window. The pose check, the solve and the quality are `Tumble`'s. The
last step fits; a result of OK or better becomes a `CalibrationRecord` (method ``tumble4`` /
``tumble6``, as the CLI stores it) and the caller applies it through the stage (store and all).

Threads: `feed` runs on the daemon's sensor thread (inside the stage's lock), the rest on the event
loop; a lock keeps the window consistent.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from gatewayd.calibration.params import mat33, vec3
from gatewayd.calibration.runtime2d import FitResult
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, GyroCalibration, SensorIdentity
from gatewayd.calibration.tumble import Tumble, TumbleError, canonical
from gatewayd.calibration.windows import accel_noise_sigma_g
from gatewayd.sensors.base import SampleBatch, SensorInfo

STILL_STD_G = 0.002  # per-axis standard deviation below which a window is still (= calibrate tumble)
DWELL_S = 2.0  # seconds of still samples averaged per position (the CLI's --dwell defaults to 4 s
#                 with no live view; here the operator has watched stillness before clicking)


@dataclass(frozen=True, slots=True)
class StillWindow:
    """The newest ``dwell_s`` of raw samples: mean, standard deviation, count, die temperature."""

    mean_g: np.ndarray
    std_g: np.ndarray
    samples: int
    temperature_c: float


class TumbleSession:
    """One daemon-side tumble: the raw window, the recorded steps, the result."""

    def __init__(self, info: SensorInfo, *, dwell_s: float = DWELL_S) -> None:
        self.info = info
        self.dwell_s = dwell_s
        self.samples_needed = max(2, round(dwell_s * info.odr_hz))
        noise = accel_noise_sigma_g(info.chip, info.bandwidth_hz) / math.sqrt(self.samples_needed)
        self.tumble = Tumble(info.accel_axes, noise_g=noise)
        self.active = True
        self.result: FitResult | None = None
        self.residuals_mg: dict[str, float] = {}
        self.message = ""
        self.applied = False  # the result was applied and stored (set by the command that finished it)
        self._lock = threading.Lock()
        self._chunks: deque[tuple[np.ndarray, float]] = deque()  # (accel rows, die temperature)
        self._count = 0

    # --- the stream (sensor thread) ------------------------------------------------------------------

    def feed(self, batch: SampleBatch) -> None:
        """Keep the newest ``samples_needed`` raw samples (whole batches; the oldest dropped)."""
        if not self.active or len(batch) == 0:
            return
        rows = np.array(batch.accel_g, dtype=float, copy=True)
        with self._lock:
            self._chunks.append((rows, float(batch.temperature_c)))
            self._count += rows.shape[0]
            while self._chunks and self._count - self._chunks[0][0].shape[0] >= self.samples_needed:
                self._count -= self._chunks.popleft()[0].shape[0]

    def window(self) -> StillWindow | None:
        """The newest dwell, or None while fewer samples than that arrived since the start."""
        with self._lock:
            if self._count < self.samples_needed:
                return None
            a = np.concatenate([c[0] for c in self._chunks])[-self.samples_needed:]
            temps = [t for _, t in self._chunks if math.isfinite(t)]
        return StillWindow(a.mean(axis=0), a.std(axis=0), a.shape[0],
                           float(np.mean(temps)) if temps else math.nan)

    def still(self, w: StillWindow) -> bool:
        return bool(np.all(w.std_g[: self.info.accel_axes] < STILL_STD_G))

    # --- the procedure (event loop) ------------------------------------------------------------------

    @property
    def done(self) -> list[str]:
        return [p for p in self.tumble.required if p in self.tumble.steps]

    @property
    def next(self) -> str | None:
        missing = self.tumble.missing
        return missing[0] if missing else None

    def canonical(self, name: str) -> str:
        """The position's canonical name; TumbleError naming the chip's positions otherwise."""
        return canonical(name, self.info.accel_axes)

    def record(self, name: str, w: StillWindow) -> None:
        """Record a still window as ``name`` (TumbleError on a wrong pose); the last step fits."""
        self.tumble.record(name, w.mean_g, w.std_g, w.samples, w.temperature_c)
        with self._lock:  # the next position starts from a fresh window
            self._chunks.clear()
            self._count = 0
        if not self.tumble.missing:
            self.result, self.residuals_mg = self.tumble.fit()
            self.active = False

    def to_record(self, sensor: SensorIdentity, gyro: GyroCalibration | None) -> CalibrationRecord:
        """The fitted correction as the CLI tumble stores it (the learnt gyro model kept)."""
        fit = self.result
        assert fit is not None
        return CalibrationRecord(
            sensor,
            f"tumble{len(self.tumble.required)}",
            fit.quality,
            fit.residual_mg,
            accel=AccelCalibration(
                bias_g=vec3(fit.bias_g),
                matrix=mat33(fit.matrix),
                reference_temp_c=fit.temperature_c if math.isfinite(fit.temperature_c) else 25.0,
            ),
            gyro=gyro,
            notes={"residuals_mg": self.residuals_mg, "samples_per_step": self.samples_needed,
                   "source": "daemon"},
        )

    def result_doc(self) -> dict[str, Any] | None:
        fit = self.result
        if fit is None:
            return None
        return {"quality": fit.quality, "residual_mg": fit.residual_mg, "reason": fit.reason,
                "residuals_mg": {k: round(v, 4) for k, v in self.residuals_mg.items()},
                "applied": self.applied}

    def status(self) -> dict[str, Any]:
        """GatewayStatus.calibration["tumble"]: active, done, next, result (and the live window)."""
        out: dict[str, Any] = {"active": self.active, "done": self.done, "next": self.next,
                               "result": self.result_doc(), "message": self.message,
                               "positions": self.tumble.required, "samples_per_step": self.samples_needed}
        if self.active:
            w = self.window()
            out["still_std_mg"] = (None if w is None else
                                   round(float(np.max(w.std_g[: self.info.accel_axes])) * 1e3, 3))
        return out


def idle_status(accel_axes: int) -> dict[str, Any]:
    """The tumble block while none was started since the stage was built."""
    from gatewayd.calibration.tumble import positions

    required = list(positions(accel_axes))
    return {"active": False, "done": [], "next": required[0], "result": None, "message": "",
            "positions": required}


__all__ = ["DWELL_S", "STILL_STD_G", "StillWindow", "TumbleError", "TumbleSession", "idle_status"]
