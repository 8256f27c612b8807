"""`CalibrationStage`: the calibration step between the driver and the estimator, Fusion-shaped.

Per sample: x_cal = R M(T) (x_raw - b(T)) on the accelerometer (the MotionAC2 / MotionDI form: b the
zero-g bias, M the sensitivity and cross-axis matrix, both following the die temperature T through
the stored coefficients, AN5551 eq. 12; R the mounting) and g_cal = R (g_raw - d(T)) on the gyro.

The gyro bias belongs to the dynamic estimator's state (DynamicTilt estimates it while it runs), so
the stage does not subtract it; it hands it over: at the first batch `gyro_seed` holds R b_g(T_0)
with its uncertainty, b_g the stored bias or the learnt bias-against-temperature model (MotionGT) at
the die temperature of that moment, and the pipeline passes it to `DynamicTilt.set_gyro_bias`.
Until the seed is taken the stage subtracts b_g itself (so no sample runs uncorrected), after that
only d(T) = b_g(T) - b_g(T_0), the change the temperature model predicts since the seed: the EKF's
bias state stays the bias at T_0 however the die warms while the machine moves. The at-rest
estimator keeps learning the model whenever the device is still and writes it to the store (every
``gyro.save_interval_s`` of sensor time), so the next start seeds from it. The stage also runs the
procedures that find the parameters from the same stream: runtime calibration (2-axis circle or
3-axis ellipsoid, started by the `calibration_start` command) and the gyro bias at rest.

Its parameters come from the calibration store (`from_config`); a store that cannot be used leaves
the identity correction and CALIBRATION_INVALID on every result until a new calibration or a reset.
On a 2-axis sensor only the upper-left 2x2 of M and the x, y biases apply, and z stays NaN.
Thread use: `update` runs on the daemon's sensor thread, the command methods on the event loop; a
lock keeps them apart.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from gatewayd.calibration import store
from gatewayd.calibration.ellipsoid import Ellipsoid3D
from gatewayd.calibration.gyro import GyroBias
from gatewayd.calibration.mounting import is_identity, mounting_matrix
from gatewayd.calibration.params import (  # noqa: F401  (re-exported: importers of the stage's record)
    _IDENTITY,
    ACCEL_BIAS_MAX_G,
    GYRO_BIAS_MAX_DPS,
    MATRIX_DIAGONAL_RANGE,
    MATRIX_OFF_DIAGONAL_MAX,
    CalibrationSettings,
    validate,
)
from gatewayd.calibration.runtime2d import FitResult, Runtime2D
from gatewayd.calibration.settings import CalibrationConfig
from gatewayd.calibration.store import AccelCalibration, CalibrationRecord, GyroCalibration, SensorIdentity
from gatewayd.calibration.windows import Windower, accel_noise_sigma_g
from gatewayd.estimators.an5551 import noise_rms_g
from gatewayd.estimators.result import ResultFlag
from gatewayd.sensors.base import SampleBatch, SensorInfo
from gatewayd.sensors.datasheet import gyro_noise_density_dps

if TYPE_CHECKING:
    from gatewayd.config.schema import Config

log = logging.getLogger("gatewayd.calibration")

QUALITY_ORDER = {"UNKNOWN": 0, "POOR": 1, "OK": 2, "GOOD": 3}
# Least uncertainty handed to the EKF with a seed: a stored bias is from another day (turn-on
# repeatability, ageing) and a learnt model is a line through bins, so never trust it below this.
GYRO_SEED_SIGMA_MIN_DPS = 0.005
_REFUSALS: dict[str, str] = {}  # store path -> the refusal already logged (log it once)


def settings_from_record(rec: CalibrationRecord) -> CalibrationSettings:
    a = rec.accel
    return CalibrationSettings(
        accel_bias_g=a.bias_g,
        accel_matrix=a.matrix,
        # the stored gyro bias is the at-rest estimator's prior and the dynamic estimator's seed,
        # not a fixed subtraction (the EKF owns the bias state: see the module docstring)
        accel_reference_temp_c=a.reference_temp_c,
        accel_bias_tempco_g_per_c=a.bias_tempco_g_per_c,
        accel_sensitivity_tempco_per_c=a.sensitivity_tempco_per_c,
    )


def identity_of(info: SensorInfo) -> SensorIdentity:

    return SensorIdentity(info.chip, info.bus, int(info.address))


class CalibrationStage:
    """Applies the correction to every batch and runs the calibration procedures on the raw stream.

    ``flags`` are ORed into the estimator's results; `status()` is GatewayStatus.calibration.
    """

    def __init__(
        self,
        settings: CalibrationSettings | None = None,
        info: SensorInfo | None = None,
        *,
        config: CalibrationConfig | None = None,
        state_dir: str | None = None,
    ) -> None:
        self.info = info
        self.config = config or CalibrationConfig()
        self.state_dir = state_dir
        self.calibrating = False  # a calibration procedure is collecting samples
        self.invalid_reason = ""  # the stored calibration failed its checks
        self.record: CalibrationRecord | None = None
        self.state = "uncalibrated"
        self.last_fit: FitResult | None = None
        self.last_message = ""
        self._lock = threading.RLock()
        self._runtime: Any = None  # Runtime2D | Ellipsoid3D while collecting
        self._runtime_t0: float | None = None
        self._runtime_t: float = 0.0
        self._windower: Any = None
        self._gyro: Any = None
        self._gyro_windower: Any = None
        self._gyro_last_save_t: float | None = None  # sensor time of the last store write
        self._gyro_dirty = False  # still windows since the last store write
        # for DynamicTilt.set_gyro_bias (machine frame, dps; sigma dps); the pipeline takes it
        self.gyro_seed: tuple[tuple[float, float, float], float] | None = None
        self._seed_armed = True  # the next batch with gyro data makes a seed
        self._seed_bias: np.ndarray | None = None  # sensor frame, what the seed carries
        self._seed_temp = math.nan
        self._mount = np.eye(3)
        self._mount_identity = True
        self._temp_comp = self.config.temperature_compensation
        self._setup_mounting()
        self._setup_gyro()
        self.set_settings(settings or CalibrationSettings())

    # --- construction from the config and the store -------------------------------------------------

    @classmethod
    def from_config(cls, config: Config, info: SensorInfo) -> CalibrationStage:
        """The stage the daemon runs: the [calibration] section and the record under gateway.state_dir."""
        cal = getattr(config, "calibration", None) or CalibrationConfig()
        stage = cls(info=info, config=cal, state_dir=config.gateway.state_dir)
        stage.load_store()
        return stage

    def _setup_mounting(self) -> None:

        m = self.config.mounting
        axes = self.info.accel_axes if self.info else 3
        self._mount = mounting_matrix(m, axes)
        self._mount_identity = is_identity(m)

    def _setup_gyro(self) -> None:
        if self.info is None or not self.info.has_gyro or not self.config.gyro.enabled:
            return

        bw = self.info.bandwidth_hz
        # the at-rest uncertainty: gyro noise density (parameter file) at the bandwidth, AN5551 eq. 13
        noise = noise_rms_g(gyro_noise_density_dps(self.info.chip), bw)  # same law, in dps
        self._gyro = GyroBias(self.config.gyro, noise_dps=noise)
        self._gyro_windower = Windower(round(self.config.gyro.window_s * self.info.odr_hz))

    def load_store(self) -> None:
        """Apply the stored record; a record that cannot be used is logged and marks results invalid."""
        if self.state_dir is None or self.info is None:
            return

        if not self.config.enabled:
            self.state = "disabled"
            return
        try:
            rec = store.load(self.state_dir, identity_of(self.info))
        except store.StoreError as exc:
            # once per file and problem: a pipeline rebuilt on a reload or a slope write loads the
            # store again, and the same refusal repeated would read as a new fault
            path = str(store.store_path(self.state_dir))
            if _REFUSALS.get(path) != str(exc):
                _REFUSALS[path] = str(exc)
                log.error("calibration refused, results flagged CALIBRATION_INVALID: %s", exc)
            else:
                log.debug("calibration still refused: %s", exc)
            self.set_settings(CalibrationSettings())
            self.mark_invalid(str(exc))
            self.state = "invalid"
            return
        _REFUSALS.pop(str(store.store_path(self.state_dir)), None)
        if rec is None:
            return
        self.apply_record(rec, save=False)
        log.info(
            "calibration loaded from %s: %s, quality %s, %s",
            store.store_path(self.state_dir),
            rec.method,
            rec.quality,
            rec.created,
        )

    def apply_record(self, rec: CalibrationRecord, *, save: bool = True) -> None:
        """Install a record (and write it to the store when ``save``)."""

        store.check(rec)
        with self._lock:
            self.set_settings(settings_from_record(rec), source="calibration record")
            self.record = rec
            # a record holding only the learnt gyro model (method "none") is no accel calibration
            self.state = "calibrated" if rec.method != "none" else "uncalibrated"
            if self._gyro is not None and rec.gyro is not None:
                g = rec.gyro
                self._gyro.set_prior(
                    np.asarray(g.bias_dps),
                    g.reference_temp_c,
                    np.asarray(g.tempco_dps_per_c),
                    g.sigma_dps,
                    g.table,
                )
        if save and self.state_dir is not None:
            path = store.save(self.state_dir, rec)
            _REFUSALS.pop(str(path), None)
            log.info("calibration saved to %s: %s, quality %s", path, rec.method, rec.quality)

    def set_settings(self, settings: CalibrationSettings, source: str = "calibration") -> None:
        """Validate and install new parameters (raises ValueError naming the bad key)."""
        validate(settings, source)
        with self._lock:
            self.settings = settings
            self._bias = np.asarray(settings.accel_bias_g, dtype=float)
            self._m = np.asarray(settings.accel_matrix, dtype=float)
            self._gbias = np.asarray(settings.gyro_bias_dps, dtype=float)
            self._t0 = float(settings.accel_reference_temp_c)
            self._kb = np.asarray(settings.accel_bias_tempco_g_per_c, dtype=float)
            self._ks = np.asarray(settings.accel_sensitivity_tempco_per_c, dtype=float)
            self._has_tc = bool(self._kb.any() or self._ks.any())
            self._identity = (
                not self._bias.any()
                and np.array_equal(self._m, np.eye(3))
                and not self._gbias.any()
                and not self._has_tc
            )
            self.invalid_reason = ""

    def mark_invalid(self, reason: str) -> None:
        """Results carry CALIBRATION_INVALID until new settings arrive."""
        self.invalid_reason = reason or "calibration invalid"

    # --- commands ----------------------------------------------------------------------------------

    def start_runtime(self, method: str = "runtime") -> dict[str, Any]:
        """Begin collecting for a runtime calibration (2-axis circle or 3-axis ellipsoid)."""
        if self.info is None:
            raise RuntimeError("no sensor information: the stage was built without a sensor")

        rs = self.config.runtime
        n_win = max(2, round(rs.window_s * self.info.odr_hz))
        noise = accel_noise_sigma_g(self.info.chip, self.info.bandwidth_hz) / math.sqrt(n_win)
        with self._lock:
            if self.info.accel_axes == 2:
                ref = self.settings.accel_reference_temp_c
                self._runtime = Runtime2D(
                    sector_deg=rs.sector_deg,
                    frame=rs.frame,
                    noise_g=noise,
                    learn_temperature=rs.learn_temperature,
                    temperature_bin_c=rs.temperature_bin_c,
                    temperature_span_c=rs.temperature_span_c,
                    reference_temp_c=ref,
                )
            else:
                self._runtime = Ellipsoid3D(sector_deg=rs.sector_deg, frame=rs.frame, noise_g=noise)
            self._windower = Windower(n_win)
            self._runtime_t0 = None
            self._runtime_t = 0.0
            self.calibrating = True
            self.state = "collecting"
            self.last_fit = None
            self.last_message = f"runtime calibration started ({method})"
        log.info("runtime calibration started: %s-axis, up to %g s", self.info.accel_axes, rs.collection_s)
        return self.status()

    def stop_runtime(self) -> dict[str, Any]:
        """End collecting: apply and store the result if it is good enough, else discard it."""
        with self._lock:
            if self._runtime is None:
                return {**self.status(), "applied": False, "message": "no calibration running"}
            applied = self._finish("stopped")
        return {**self.status(), "applied": applied}

    def reset(self) -> dict[str, Any]:
        """Forget the calibration (identity correction), delete the stored record."""

        with self._lock:
            self._runtime = None
            self.calibrating = False
            self.set_settings(CalibrationSettings())
            self.record = None
            self.last_fit = None
            self.state = "uncalibrated"
            self.last_message = "calibration reset"
            if self._gyro is not None:
                self._setup_gyro()
            removed = store.remove(self.state_dir) if self.state_dir is not None else False
            if self.state_dir is not None:
                _REFUSALS.pop(str(store.store_path(self.state_dir)), None)
        log.info("calibration reset%s", " (stored record deleted)" if removed else "")
        return {**self.status(), "removed": removed}

    def _finish(self, why: str) -> bool:
        """Fit, then apply and save when at least config.min_apply_quality; returns whether applied."""

        rt = self._runtime
        self._runtime = None
        self.calibrating = False
        fit = rt.fit()
        self.last_fit = fit
        need = QUALITY_ORDER[self.config.min_apply_quality]
        if QUALITY_ORDER[fit.quality] < need:
            self.state = (
                "calibrated"
                if self.record is not None
                else ("invalid" if self.invalid_reason else "uncalibrated")
            )
            self.last_message = (
                f"runtime calibration {why}: quality {fit.quality} ({fit.reason}), not applied"
            )
            log.warning("%s", self.last_message)
            return False
        assert self.info is not None
        t0 = fit.temperature_c if math.isfinite(fit.temperature_c) else 25.0
        prev_gyro = self.record.gyro if self.record is not None else None
        rec = CalibrationRecord(
            sensor=identity_of(self.info),
            method="runtime2d" if self.info.accel_axes == 2 else "ellipsoid",
            quality=fit.quality,
            residual_mg=fit.residual_mg,
            accel=AccelCalibration(
                bias_g=_t3(fit.bias_g),
                matrix=_t33(fit.matrix),
                reference_temp_c=t0,
                bias_tempco_g_per_c=_t3(fit.bias_tempco_g_per_c),
                sensitivity_tempco_per_c=_t3(fit.sensitivity_tempco_per_c),
            ),
            gyro=self._gyro_record() or prev_gyro or (GyroCalibration() if self.info.has_gyro else None),
            notes={"points": fit.points, "coverage": fit.coverage_deg},
        )
        self.apply_record(rec, save=True)
        self.last_message = f"runtime calibration {why}: quality {fit.quality}, applied"
        return True

    # --- the stream ---------------------------------------------------------------------------------

    @property
    def flags(self) -> ResultFlag:
        f = ResultFlag.NONE
        if self.calibrating:
            f |= ResultFlag.CALIBRATING
        if self.invalid_reason:
            f |= ResultFlag.CALIBRATION_INVALID
        return f

    @property
    def internal_states(self) -> dict[str, object]:
        return {
            "identity": self._identity,
            "calibrating": self.calibrating,
            "invalid_reason": self.invalid_reason,
            "state": self.state,
        }

    def status(self) -> dict[str, Any]:
        """GatewayStatus.calibration: state, quality, valid, method, and the procedure's progress."""
        rec = self.record
        fit = self.last_fit
        quality = rec.quality if rec is not None else "UNKNOWN"
        out: dict[str, Any] = {
            "state": self.state,
            "quality": quality,
            "valid": not self.invalid_reason,
            "method": rec.method if rec is not None else "none",
            "created": rec.created if rec is not None else "",
            "residual_mg": rec.residual_mg if rec is not None else math.nan,
            "reason": self.invalid_reason,
            "message": self.last_message,
            "temperature_compensation": self._has_tc and self._temp_comp,
        }
        rt = self._runtime
        if rt is not None:
            cur = rt.last
            out["progress"] = {
                "elapsed_s": round(self._runtime_t, 3),
                "points": rt.points,
                "quality": cur.quality if cur else "UNKNOWN",
                "coverage": cur.coverage_deg if cur else 0.0,
                "reason": cur.reason if cur else "",
            }
        elif fit is not None:
            out["last_run"] = {
                "quality": fit.quality,
                "reason": fit.reason,
                "points": fit.points,
                "coverage": fit.coverage_deg,
                "residual_mg": fit.residual_mg,
            }
        if self._gyro is not None:
            b = self._gyro.bias_at(self._gyro.temperature_c)
            out["gyro_bias_dps"] = None if b is None else [round(float(v), 5) for v in b]
            out["gyro_at_rest"] = self._gyro.at_rest
        return out

    def update(self, batch: SampleBatch) -> SampleBatch:
        """The corrected batch (the same object when the correction is the identity)."""
        if len(batch) == 0:
            return batch
        with self._lock:
            if self._runtime is not None:
                self._feed_runtime(batch)
            gbias = self._feed_gyro(batch) if self._gyro is not None else None
            if self._identity and self._mount_identity and gbias is None:
                return batch
            return self._correct(batch, gbias)

    def _correct(self, batch: SampleBatch, gbias: np.ndarray | None) -> SampleBatch:
        a = np.asarray(batch.accel_g, dtype=float)
        bias, m = self._bias, self._m
        temp = batch.temperature_c
        if self._has_tc and self._temp_comp and math.isfinite(temp):
            dt = temp - self._t0
            bias = bias + self._kb * dt
            m = m / (1.0 + self._ks * dt)[:, None]
        mt = (self._mount @ m).T
        if batch.accel_axes == 2:
            out = np.full_like(a, math.nan)
            out[:, :2] = (a[:, :2] - bias[:2]) @ mt[:2, :2]
        else:
            out = (a - bias) @ mt
        gyro = batch.gyro_dps
        if gyro is not None:
            gb = self._gbias if gbias is None else self._gbias + gbias
            if gb.any() or not self._mount_identity:
                gyro = (np.asarray(gyro, dtype=float) - gb) @ self._mount.T
        return dataclasses.replace(batch, accel_g=out, gyro_dps=gyro)

    def _feed_runtime(self, batch: SampleBatch) -> None:
        assert self.info is not None

        rs = self.config.runtime
        if self._runtime_t0 is None:
            self._runtime_t0 = float(batch.t[0])
        self._runtime_t = float(batch.t[-1]) - self._runtime_t0
        thr = (
            rs.noise_scale * accel_noise_sigma_g(self.info.chip, self.info.bandwidth_hz)
            + rs.motion_tolerance_g
        )
        new = False
        for w in self._windower.feed(batch.t, np.asarray(batch.accel_g, float), None, batch.temperature_c):
            std = w.accel_std[: self.info.accel_axes]
            if np.all(std < thr):
                self._runtime.add(w.accel_mean, w.temperature_c)
                new = True
        if new and self._runtime.points % 4 == 0:
            self._runtime.fit()
        cur = self._runtime.last
        done_good = cur is not None and cur.quality == "GOOD" and self._runtime_t >= rs.min_collection_s
        if done_good or self._runtime_t >= rs.collection_s:
            self._finish("finished" if done_good else "timed out")

    def _feed_gyro(self, batch: SampleBatch) -> np.ndarray | None:
        """Learn at rest; returns what to subtract from this batch's gyro (sensor frame), None for nothing."""
        if batch.gyro_dps is None:
            return None
        g = self._gyro
        temp = batch.temperature_c
        for w in self._gyro_windower.feed(
            batch.t, np.asarray(batch.accel_g, float), np.asarray(batch.gyro_dps, float), temp
        ):
            if g.update(w, w.n / self.info.odr_hz if self.info else 0.5):
                self._gyro_dirty = True
        if self._seed_armed:
            self._seed_armed = False
            b = g.bias_at(temp)
            if b is not None:  # the stored bias / learnt model at this temperature
                self._seed_bias, self._seed_temp = b, temp
                sigma = max(float(g.sigma_dps), GYRO_SEED_SIGMA_MIN_DPS)
                self.gyro_seed = (_t3(self._mount @ b), sigma)
        self._maybe_save_gyro(float(batch.t[-1]))
        if self._seed_bias is None:
            return None
        if self.gyro_seed is not None:  # not taken by the estimator yet: correct this batch here
            return self._seed_bias
        return g.model_delta(self._seed_temp, temp)

    def rearm_gyro_seed(self) -> None:
        """The estimator was reset (sensor re-open): hand it the bias again at the next batch."""
        with self._lock:
            self._seed_armed = True
            self._seed_bias = None
            self.gyro_seed = None

    def _maybe_save_gyro(self, t_now: float) -> None:
        si = self.config.gyro.save_interval_s
        if si <= 0 or not self.state_dir or self.invalid_reason:
            return  # an invalid store is not overwritten behind the operator's back
        if self._gyro_last_save_t is None:
            self._gyro_last_save_t = t_now
        if self._gyro_dirty and t_now - self._gyro_last_save_t >= si:
            self._gyro_last_save_t = t_now
            self._gyro_dirty = False
            self._save_gyro()

    def _gyro_record(self) -> Any:

        g = self._gyro
        if g is None or g.weight_s <= 0:
            return None
        model = g.model()
        if model is not None:
            b0, t0, k = model
        else:
            t0 = g.temperature_c if math.isfinite(g.temperature_c) else 25.0
            b0, k = g.bias, np.zeros(3)
        return GyroCalibration(
            bias_dps=_t3(b0),
            reference_temp_c=float(t0),
            tempco_dps_per_c=_t3(k),
            sigma_dps=float(max(g.sigma_dps, 1e-4)),
            table=g.table_rows(),
        )

    def _save_gyro(self) -> None:

        gr = self._gyro_record()
        if gr is None or self.state_dir is None or self.info is None:
            return
        base = self.record if self.record is not None else CalibrationRecord(identity_of(self.info))
        self.record = dataclasses.replace(base, gyro=gr)
        try:
            store.save(self.state_dir, self.record)
        except OSError as exc:
            log.warning("cannot save the learnt gyro bias to %s: %s", self.state_dir, exc)


def _t3(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def _t33(m: Any) -> tuple[tuple[float, float, float], ...]:
    a = np.asarray(m, dtype=float).reshape(3, 3)
    return tuple(_t3(r) for r in a)
