"""The calibration store: one versioned JSON record per gateway, keyed by sensor identity.

``state_dir/calibration.json`` holds what the procedures found (accelerometer bias, matrix and
temperature coefficients; gyro bias and its temperature model), for which sensor (chip, bus,
address), how (method, quality, residual) and a SHA-256 checksum of the content. It is written
atomically (temp file, fsync, rename, `gatewayd.persist`), so a power cut leaves the old record or
the new one. On load, a truncated file, a hand edit (checksum), an unknown version, a record for
another sensor or an implausible value raises `StoreError` naming the file and what is wrong: the
daemon logs it, marks the calibration invalid on every output and keeps running.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from gatewayd.calibration.params import CalibrationSettings, validate
from gatewayd.persist import atomic_write_text

STORE_FILE = "calibration.json"
FORMAT = "gatewayd-calibration"
VERSION = 1

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
_I3: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_Z3: Vec3 = (0.0, 0.0, 0.0)


class StoreError(Exception):
    """A calibration file that cannot be used; the message names the file and the problem."""


class StoreConflict(StoreError):
    """The file changed on disk since this process read it: not overwritten."""


class StoreWriteError(OSError):
    """Writing the record failed (ENOSPC, EROFS, EACCES...): a storage fault, not a sensor fault."""


class SaveHook(Protocol):
    """What the daemon installs (`set_save_hook`): called from whatever thread saves."""

    def save_failed(self, state_dir: str, record: CalibrationRecord, exc: OSError) -> None: ...

    def save_conflict(self, state_dir: str) -> None: ...

    def saved(self, state_dir: str) -> None: ...


_HOOK: SaveHook | None = None
_SEEN: dict[str, str | None] = {}  # store path -> sha256 of the content last read/written (None: absent)
_SEEN_LOCK = threading.Lock()


def set_save_hook(hook: SaveHook | None) -> None:
    """Install (or remove, with None) the daemon's handler for failed and conflicting saves."""
    global _HOOK
    _HOOK = hook


def _digest(data: bytes | None) -> str | None:
    return None if data is None else hashlib.sha256(data).hexdigest()


def _disk_digest(path: Path) -> str | None:
    try:
        return _digest(path.read_bytes())
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"unreadable: {exc.errno}"


def changed_on_disk(state_dir: str | os.PathLike[str]) -> bool:
    """The file differs from what this process last read or wrote (True if it never looked)."""
    path = store_path(state_dir)
    with _SEEN_LOCK:
        if str(path) not in _SEEN:
            return True
        return _SEEN[str(path)] != _disk_digest(path)


@dataclass(frozen=True, slots=True)
class SensorIdentity:
    """Which physical sensor a calibration belongs to: where it is (chip, bus, address) and which part.

    The IIS2ICLX and ISM330DHCX have no unique-ID register (ST's iis2iclx_reg.h / ism330dhcx_reg.h
    map WHO_AM_I, a fixed 0x6B, and no serial number or lot/wafer data). What each part does carry is
    its factory oscillator trim, INTERNAL_FREQ_FINE (0x63, signed 8 bit): not unique (parts share
    values), but a different trim proves a different part. ``freq_fine`` records it; ``serial`` is
    the serial number the installer configured for the board (empty when none). Either one, when
    both the record and the running part have it, must match (`same_part`).
    """

    chip: str
    bus: str
    address: int
    serial: str = ""
    freq_fine: int | None = None

    def __str__(self) -> str:
        part = []
        if self.serial:
            part.append(f"serial {self.serial}")
        if self.freq_fine is not None:
            part.append(f"FREQ_FINE {self.freq_fine}")
        where = f"{self.chip} at 0x{self.address:02X} on {self.bus}"
        return where + (f" ({', '.join(part)})" if part else "")

    @property
    def place(self) -> tuple[str, str, int]:
        return (self.chip, self.bus, self.address)

    def same_part(self, other: SensorIdentity) -> bool:
        """Same place, and no part datum that both know differs."""
        if self.place != other.place:
            return False
        if self.serial and other.serial and self.serial != other.serial:
            return False
        return self.freq_fine is None or other.freq_fine is None or self.freq_fine == other.freq_fine


_PARTS: dict[tuple[str, str, int], SensorIdentity] = {}  # place -> the running part (set by the daemon)


def set_part(identity: SensorIdentity) -> None:
    """The part now at ``identity.place`` (the daemon after each open): `load` refuses a record for
    another part there and `save` stamps the part data into what it writes."""
    _PARTS[identity.place] = identity


def with_part(identity: SensorIdentity) -> SensorIdentity:
    """``identity`` completed with what is known of the part at its place."""
    known = _PARTS.get(identity.place)
    if known is None:
        return identity
    ff = identity.freq_fine if identity.freq_fine is not None else known.freq_fine
    return dataclasses.replace(identity, serial=identity.serial or known.serial, freq_fine=ff)


@dataclass(frozen=True, slots=True)
class AccelCalibration:
    """x_cal = Rz M(T) (x_raw - b(T)), b(T) = b + kb (T - T0), M(T) = M / (1 + ks (T - T0)) per row;
    Rz the ``frame_rotation_deg`` a 2-axis reference found (a rotation in the x-y plane, after M(T)
    so it composes with the runtime fit and its temperature terms exactly; 0 for other methods)."""

    bias_g: Vec3 = _Z3
    matrix: Mat3 = _I3
    reference_temp_c: float = 25.0
    bias_tempco_g_per_c: Vec3 = _Z3
    sensitivity_tempco_per_c: Vec3 = _Z3
    frame_rotation_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class GyroCalibration:
    """Zero-rate bias b(T) = b + k (T - T0); ``table``: learnt (T, bx, by, bz, weight_s) bins (MotionGT)."""

    bias_dps: Vec3 = _Z3
    reference_temp_c: float = 25.0
    tempco_dps_per_c: Vec3 = _Z3
    sigma_dps: float = 1.0  # 1-sigma uncertainty of bias_dps (seeds the dynamic estimator)
    table: tuple[tuple[float, float, float, float, float], ...] = ()


@dataclass(frozen=True, slots=True)
class CalibrationRecord:
    sensor: SensorIdentity
    method: str = "none"  # tumble4, tumble6, runtime2d, ellipsoid, import, ...
    quality: str = "UNKNOWN"
    residual_mg: float = math.nan
    created: str = ""
    accel: AccelCalibration = field(default_factory=AccelCalibration)
    gyro: GyroCalibration | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d = {"format": FORMAT, "version": VERSION, **d}
        return _jsonable(d)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = STORE_FILE) -> CalibrationRecord:
        try:
            s = d["sensor"]
            ff = s.get("freq_fine")
            sensor = SensorIdentity(str(s["chip"]), str(s["bus"]), int(s["address"]),
                                    str(s.get("serial") or ""), None if ff is None else int(ff))
            a = d.get("accel") or {}
            accel = AccelCalibration(
                bias_g=_vec(a.get("bias_g", _Z3)),
                matrix=_mat(a.get("matrix", _I3)),
                reference_temp_c=float(a.get("reference_temp_c", 25.0)),
                bias_tempco_g_per_c=_vec(a.get("bias_tempco_g_per_c", _Z3)),
                sensitivity_tempco_per_c=_vec(a.get("sensitivity_tempco_per_c", _Z3)),
                frame_rotation_deg=float(a.get("frame_rotation_deg", 0.0)),
            )
            g = d.get("gyro")
            gyro = None
            if g is not None:
                gyro = GyroCalibration(
                    bias_dps=_vec(g.get("bias_dps", _Z3)),
                    reference_temp_c=float(g.get("reference_temp_c", 25.0)),
                    tempco_dps_per_c=_vec(g.get("tempco_dps_per_c", _Z3)),
                    sigma_dps=float(g.get("sigma_dps", 1.0)),
                    table=tuple(tuple(float(v) for v in row) for row in g.get("table", ())),
                )  # type: ignore[misc]
                if any(len(row) != 5 for row in gyro.table):
                    raise ValueError("gyro.table rows need 5 values (T, bx, by, bz, weight_s)")
            rec = cls(
                sensor=sensor,
                method=str(d.get("method", "none")),
                quality=str(d.get("quality", "UNKNOWN")),
                residual_mg=float(d.get("residual_mg", math.nan))
                if d.get("residual_mg") is not None
                else math.nan,
                created=str(d.get("created", "")),
                accel=accel,
                gyro=gyro,
                notes=dict(d.get("notes") or {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{where}: malformed calibration record: {exc!r}") from None
        return rec


def _vec(v: Any) -> Vec3:
    t = tuple(float(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"expected 3 values, got {list(v)!r}")
    return t  # type: ignore[return-value]


def _mat(v: Any) -> Mat3:
    rows = tuple(_vec(r) for r in v)
    if len(rows) != 3:
        raise ValueError(f"expected a 3x3 matrix, got {v!r}")
    return rows  # type: ignore[return-value]


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):  # numpy scalars
        return x.item()
    return x


def _canonical(d: Mapping[str, Any]) -> str:
    return json.dumps({k: v for k, v in d.items() if k != "checksum"}, sort_keys=True, separators=(",", ":"))


def checksum(d: Mapping[str, Any]) -> str:
    return "sha256:" + hashlib.sha256(_canonical(d).encode("utf-8")).hexdigest()


def dumps(record: CalibrationRecord) -> str:
    d = record.to_dict()
    if not d.get("created"):
        d["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    d["checksum"] = checksum(d)
    return json.dumps(d, indent=2, sort_keys=True) + "\n"


def loads(text: str, where: str = STORE_FILE, expect: SensorIdentity | None = None) -> CalibrationRecord:
    """Parse and check a record (format, version, checksum, identity, plausibility)."""
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise StoreError(f"{where}: not valid JSON (truncated or corrupt?): {exc}") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        fmt = d.get("format") if isinstance(d, dict) else None
        raise StoreError(f"{where}: not a gatewayd calibration file (format = {fmt!r}, expected {FORMAT!r})")
    if d.get("version") != VERSION:
        raise StoreError(f"{where}: version = {d.get('version')!r}: this gatewayd reads version {VERSION}")
    stored = d.get("checksum")
    if stored != checksum(d):
        raise StoreError(
            f"{where}: checksum = {stored!r} does not match the content (edited by hand or "
            "damaged); re-run the calibration or `gatewayd calibrate import` a good file"
        )
    rec = CalibrationRecord.from_dict(d, where)
    if expect is not None:
        expect = with_part(expect)
        if not rec.sensor.same_part(expect):
            other = "another part at the same place" if rec.sensor.place == expect.place else "another sensor"
            raise StoreError(
                f"{where}: calibration is for {rec.sensor}, but the sensor is {expect} ({other}); "
                "re-calibrate (or `gatewayd calibrate reset`)"
            )
    check(rec, where)
    return rec


def check(rec: CalibrationRecord, where: str = STORE_FILE) -> None:
    """Plausibility of the numbers (same limits as the stage applies)."""
    try:
        validate(
            CalibrationSettings(
                accel_bias_g=rec.accel.bias_g,
                accel_matrix=rec.accel.matrix,
                gyro_bias_dps=rec.gyro.bias_dps if rec.gyro else _Z3,
                accel_frame_rotation_deg=rec.accel.frame_rotation_deg,
            ),
            where,
        )
    except ValueError as exc:
        raise StoreError(str(exc)) from None
    tc = rec.accel.bias_tempco_g_per_c + rec.accel.sensitivity_tempco_per_c
    if any(not math.isfinite(v) or abs(v) > 0.01 for v in tc):
        raise StoreError(
            f"{where}: accel temperature coefficients {tc!r}: need finite values within "
            "+-0.01 per degC (10 mg/degC, 1 %/degC)"
        )


def store_path(state_dir: str | os.PathLike[str]) -> Path:
    return Path(state_dir) / STORE_FILE


def save(state_dir: str | os.PathLike[str], record: CalibrationRecord) -> Path:
    """Write ``record`` atomically, unless the file changed since this process read it (see the module
    docstring: `StoreConflict`, `StoreWriteError`, or the hook's save_conflict / save_failed)."""
    path = store_path(state_dir)
    key = str(path)
    record = dataclasses.replace(record, sensor=with_part(record.sensor))  # part data into the file
    text = dumps(record)
    with _SEEN_LOCK:
        if key in _SEEN and _disk_digest(path) != _SEEN[key]:
            conflict = True
        else:
            conflict = False
            try:
                atomic_write_text(path, text)
            except OSError as exc:
                failure: OSError | None = exc
            else:
                failure = None
                _SEEN[key] = _digest(text.encode("utf-8"))
    hook = _HOOK
    if conflict:
        if hook is not None:
            hook.save_conflict(os.fspath(state_dir))
            return path
        raise StoreConflict(f"{path}: changed on disk since this process read it (another writer, e.g. "
                            "`gatewayd calibrate import`): not overwritten")
    if failure is not None:
        if hook is not None:
            hook.save_failed(os.fspath(state_dir), record, failure)
            return path
        why = failure.strerror or failure
        raise StoreWriteError(failure.errno, f"cannot write {path}: {why}") from failure
    if hook is not None:
        hook.saved(os.fspath(state_dir))
    return path


def forget(state_dir: str | os.PathLike[str]) -> None:
    """Drop what this process knew of the file (the next save writes unconditionally)."""
    with _SEEN_LOCK:
        _SEEN.pop(str(store_path(state_dir)), None)


def load(state_dir: str | os.PathLike[str], expect: SensorIdentity | None = None) -> CalibrationRecord | None:
    """The stored record, None when there is none; StoreError when there is one that cannot be used."""
    path = store_path(state_dir)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        with _SEEN_LOCK:
            _SEEN[str(path)] = None
        return None
    except OSError as exc:
        raise StoreError(f"{path}: cannot read: {exc}") from None
    with _SEEN_LOCK:
        _SEEN[str(path)] = _digest(raw)  # seen, even if refused below: a refused file is not overwritten
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StoreError(f"{path}: cannot read: {exc}") from None
    return loads(text, str(path), expect)


def remove(state_dir: str | os.PathLike[str]) -> bool:
    path = store_path(state_dir)
    try:
        path.unlink()
    except FileNotFoundError:
        return False
    finally:
        with _SEEN_LOCK:
            if str(path) in _SEEN:
                _SEEN[str(path)] = None
    return True
