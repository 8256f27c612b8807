"""The 2-axis reference: the frame rotation a runtime turn cannot see, from a pose of known angle.

A turn in the sensing plane fits offset, scale and the visible part of the cross-axis, but not a
rotation of the frame (`gatewayd.calibration.runtime2d`: up to atan(cross-axis max), ~1.7 deg on the
IIS2ICLX). One still pose at a known eq. 3 angle atan2(X, Y) shows it; a known 0/180 deg reversal
(the same pose turned half round) shows it with any offset the fit left cancelled.

Why a rotation in the record, after M(T), rather than the slope offset or the mounting yaw: the
error left is a rotation of the corrected vector, so only a rotation composes with the runtime fit
at every angle; a slope offset shifts the asin slopes, which is a rotation only at one angle. Kept
in the calibration record (``accel.frame_rotation_deg``) rather than ``[calibration.mounting]
yaw_deg`` because it belongs to the fit it corrects: saved, checksummed and replaced with it (a new
runtime calibration starts from 0 again and asks for a new reference), and it is applied after the
temperature terms, so the learnt tempcos stay exact. It is measured in the machine frame (through
the mounting), so it also takes out a small yaw misalignment of the mounting.

`RecentStill` keeps the last second of raw readings the stage saw; `take_reference` finds the
rotation; `ReferencePose` is a taken reference, kept for the reversal that may follow.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gatewayd.calibration.params import FRAME_ROTATION_MAX_DEG
from gatewayd.calibration.runtime2d import reference_rotation_deg

RECENT_S = 1.0  # raw readings averaged for a reference: 52 samples -> ~13 µg, 0.0008 deg of noise


class ReferenceError(RuntimeError):
    """A reference that cannot be taken now; the message says why and what to do."""


@dataclass(frozen=True, slots=True)
class ReferencePose:
    """One reference taken: the raw still mean at a known angle and the rotation before it."""

    angle_deg: float
    reading_g: np.ndarray  # raw (2,) still mean
    temperature_c: float
    rotation_before_deg: float


class RecentStill:
    """The last ``RECENT_S`` seconds of raw 2-axis readings, and their mean if they are still."""

    def __init__(self, odr_hz: float) -> None:
        self._need = max(4, round(RECENT_S * odr_hz))
        self._xy: deque[np.ndarray] = deque()
        self._temps: deque[float] = deque()
        self._n = 0

    def feed(self, accel_g: np.ndarray, temperature_c: float) -> None:
        xy = np.array(accel_g[:, :2], dtype=float)
        self._xy.append(xy)
        self._temps.append(float(temperature_c))
        self._n += xy.shape[0]
        while self._xy and self._n - self._xy[0].shape[0] >= self._need:
            self._n -= self._xy.popleft().shape[0]
            self._temps.popleft()

    def clear(self) -> None:
        self._xy.clear()
        self._temps.clear()
        self._n = 0

    def mean(self, still_std_g: float) -> tuple[np.ndarray, float]:
        """(raw mean (2,), temperature): ReferenceError when there is too little or it is moving."""
        if self._n < self._need:
            raise ReferenceError(f"{self._n} samples of the last {RECENT_S:g} s: need {self._need} "
                                 "(sensor just started or restarted?)")
        xy = np.concatenate(list(self._xy))[-self._need:]
        if not np.isfinite(xy).all():
            raise ReferenceError("a reading in the last second is not finite (sensor fault?)")
        std = xy.std(axis=0)
        if np.any(std > still_std_g):
            raise ReferenceError(f"not still: std {[round(float(v) * 1e3, 3) for v in std]} mg over the last "
                                 f"{RECENT_S:g} s, needs < {still_std_g * 1e3:.3g} mg")
        temps = [t for t in self._temps if math.isfinite(t)]
        return xy.mean(axis=0), (float(np.mean(temps)) if temps else math.nan)


def rotation_after_reference(mount: np.ndarray, matrix: np.ndarray, bias_g: np.ndarray, rotation_deg: float,
                             pose: ReferencePose, reversed_pose: ReferencePose | None = None) -> float:
    """The frame rotation (deg) that makes ``pose`` read its known angle.

    The correction is x_machine = mount Rz(rotation) M(T) (x_raw - b(T)) (``mount``, ``matrix`` = M(T):
    the 2x2 parts, ``bias_g`` = b(T)); ``rotation_deg`` is the rotation in use when ``pose`` was
    taken: the error is measured through it and added to it (Rz(r) turns the eq. 3 angle by -r).
    ``reversed_pose``: the same pose turned by 180 deg; the half-difference cancels the offset.
    """
    c, s = math.cos(math.radians(rotation_deg)), math.sin(math.radians(rotation_deg))
    m = np.asarray(mount, float)[:2, :2] @ np.array([[c, -s], [s, c]]) @ np.asarray(matrix, float)[:2, :2]
    rev = None if reversed_pose is None else reversed_pose.reading_g
    err = reference_rotation_deg(np.asarray(bias_g, float)[:2], m, pose.reading_g, pose.angle_deg, rev)
    return (rotation_deg + err + 180.0) % 360.0 - 180.0


def take_reference(recent: RecentStill, still_std_g: float, previous: ReferencePose | None, angle_deg: float,
                   reversal: bool, at_temperature: Callable[[float], tuple[np.ndarray, np.ndarray]],
                   mount: np.ndarray, rotation_deg: float) -> tuple[float, ReferencePose, dict[str, Any]]:
    """(new frame rotation, the pose taken, the record's note) for a reference at ``angle_deg`` now.

    ``at_temperature(T)``: the correction's b(T), M(T); ``rotation_deg``: the frame rotation in use;
    ``previous``: the last reference taken (the first pose of a reversal). ReferenceError: too few
    or moving samples, a reversal without its first pose or at the wrong angle, or a rotation larger
    than a frame rotation can be (the wrong angle given)."""
    reading, temp = recent.mean(still_std_g)
    pose = ReferencePose(float(angle_deg), reading, temp, rotation_deg)
    first, second = pose, None
    if reversal:
        if previous is None:
            raise ReferenceError("reversal: take the reference at the first angle first "
                                 "(calibration_reference without reversal)")
        if abs((angle_deg - previous.angle_deg) % 360.0 - 180.0) > 1e-6:
            raise ReferenceError(f"reversal: angle_deg = {angle_deg:g} must be the previous reference's "
                                 f"{previous.angle_deg:g} + 180 deg")
        first, second = previous, pose
    bias, m = at_temperature(temp)
    rot = rotation_after_reference(mount, m, bias, first.rotation_before_deg, first, second)
    if abs(rot) > FRAME_ROTATION_MAX_DEG:
        raise ReferenceError(f"the reading is {rot - first.rotation_before_deg:+.2f} deg from angle "
                             f"{first.angle_deg:g}: more than a frame rotation (<= "
                             f"{FRAME_ROTATION_MAX_DEG:g} deg); is the device at the angle given?")
    note = {"angle_deg": float(angle_deg), "reversal": bool(reversal), "rotation_deg": round(rot, 6),
            "temperature_c": None if not math.isfinite(temp) else round(temp, 2)}
    return rot, pose, note
