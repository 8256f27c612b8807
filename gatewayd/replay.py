"""`gatewayd replay`: a recorded CSV through the same pipeline as the daemon (calibration -> estimator
-> slope -> profiles).

IN: a header row, then one sample per row. Columns (names case-insensitive, any order; other
columns, e.g. ground truth, are ignored): ``t`` (s, strictly increasing), ``ax``, ``ay`` (g),
``az`` (g; absent = a 2-axis sensor), optionally ``gx``, ``gy``, ``gz`` (dps, all three or none) and
``temp`` (degrees C).

OUT: ``t, pitch_deg, roll_deg, inclination_deg, up_x, up_y, up_z, valid``, then ``theta_deg, psi_deg,
phi_deg, tilt_asin_deg, tilt_acos_deg, tilt_atan_deg, error_deg, flags`` (ResultFlag bits), and in
dynamic mode ``qw, qx, qy, qz, gyro_bias_x_dps, gyro_bias_y_dps, gyro_bias_z_dps``. When ``[profiles]``
enables anything: ``slope_long_deg, slope_lat_deg, alarm_level, warn_bits, trip_bits`` (AlarmLevel
0-2 and the bits of `ProfileReport.bits`), ``alarm_<name>`` (level) per enabled angle alarm, and the
columns of each enabled profile: ``leveling_error_long_deg, leveling_error_lat_deg, level_reached``;
``rollover_margin_pct, roll_rate_dps, rollover_events``; ``solar_target_deg,
solar_tracking_error_deg, solar_mode`` (index in `profiles.solar.MODES`). The profiles keep no log
file in a replay (no state directory).

The sensor is described by the file and by the config's sensor section (chip, LPF2): the ODR is
1 / median sample interval of the first chunk, the axis count comes from the columns, and so does the
chip when the config's cannot have recorded them: gx, gy, gz columns on a config without a gyro chip
(the embedded default is the 2-axis IIS2ICLX) replay as the 6-axis ISM330DHCX (``--chip`` chooses).
A CSV carries no measurement range, so the config's full scale (the range the daemon would program,
not the recording's) is not used to mark saturation: ACCEL_SATURATED / GYRO_SATURATED are set only
where ``range_g`` / ``range_dps`` (``--range-g`` / ``--range-dps``) give the recorder's range, at
readings that reach it. A BROAD trial (+-16 g, +-2000 dps) replayed against +-2 g / +-500 dps would
otherwise be flagged saturated all through its fast parts.
Rows are read and processed in chunks, so a file of any length runs in bounded memory. As the driver
would, the replay also marks TIMESTAMP_GAP on the first sample after an interval of more than 1.5
sample periods and TEMPERATURE_RANGE outside the chips' -40..105 degrees C. `replay` returns a
`ReplaySummary` (samples, rate, gaps, saturated count) that the CLI prints as one line on stderr.

Bad input raises `ReplayError` (a ValueError) naming the file, line and column; the CLI prints it
and exits 2. The output is written to a temporary file beside the target and renamed at the end,
so a failed replay leaves no partial output behind.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from operator import itemgetter
from pathlib import Path
from typing import NoReturn, TextIO

import numpy as np

from gatewayd.config.load import apply_overrides
from gatewayd.config.schema import Config
from gatewayd.config.statedir import StateDirError, resolve_state_dir
from gatewayd.estimators.result import TiltBatch
from gatewayd.pipeline import Pipeline
from gatewayd.profiles.alarms import AlarmLevel
from gatewayd.profiles.settings import ALARM_SOURCES, ProfileSettings
from gatewayd.profiles.stage import ProfileReport
from gatewayd.sensors import registers as regs
from gatewayd.sensors.base import BatchFlag, SampleBatch, SensorInfo
from gatewayd.sensors.datasheet import GYRO_CHIPS, has_gyro

CHUNK_ROWS = 50_000
GAP_PERIODS = 1.5  # an interval longer than this many sample periods is a timestamp gap (as the driver)
OPERATING_TEMPERATURE_C = (-40.0, 105.0)  # both chips (shared/reference/sensors.md section 6)

OUT_COLUMNS = ("t", "pitch_deg", "roll_deg", "inclination_deg", "up_x", "up_y", "up_z", "valid",
               "theta_deg", "psi_deg", "phi_deg", "tilt_asin_deg", "tilt_acos_deg", "tilt_atan_deg",
               "error_deg", "flags")
DYNAMIC_COLUMNS = ("qw", "qx", "qy", "qz", "gyro_bias_x_dps", "gyro_bias_y_dps", "gyro_bias_z_dps")
PROFILE_COLUMNS = ("slope_long_deg", "slope_lat_deg", "alarm_level", "warn_bits", "trip_bits")
LEVELING_COLUMNS = ("leveling_error_long_deg", "leveling_error_lat_deg", "level_reached")
ROLLOVER_COLUMNS = ("rollover_margin_pct", "roll_rate_dps", "rollover_events")
SOLAR_COLUMNS = ("solar_target_deg", "solar_tracking_error_deg", "solar_mode")
_INT_COLUMNS = ("alarm_level", "warn_bits", "trip_bits", "level_reached", "rollover_events", "solar_mode")
_FMT = {"t": "%.9f", "valid": "%d", "flags": "%d", "error_deg": "%.6g", "up_x": "%.9f", "up_y": "%.9f",
        "up_z": "%.9f"}
_DEFAULT_FMT = "%.6f"


class ReplayError(ValueError):
    """Bad replay input: the message names the file, line and column."""


@dataclass(frozen=True, slots=True)
class Columns:
    """What a replay CSV's header says about the recording."""

    axes: int  # 2 (no az column) or 3
    has_gyro: bool


@dataclass(slots=True)
class ReplaySummary:
    """What a replay read: the CLI's one line on stderr."""

    chip: str
    axes: int
    has_gyro: bool
    samples: int = 0
    rate_hz: float = math.nan
    gaps: int = 0
    saturated: int | None = None  # samples at the recorder's range; None: range not given (not checked)
    range_g: float | None = None
    range_dps: float | None = None

    def line(self, path: Path | str) -> str:
        what = f"{self.axes}-axis accel" + (" + gyro" if self.has_gyro else "")
        if self.saturated is None:
            sat = "saturation not checked (a CSV has no range: give --range-g/--range-dps)"
        else:
            ranges = [f"±{self.range_g:g} g"] if self.range_g is not None else []
            ranges += [f"±{self.range_dps:g} dps"] if self.range_dps is not None else []
            sat = f"{self.saturated} saturated (at {' / '.join(ranges)})"
        return (f"replay {path}: {self.samples} samples, {self.rate_hz:.6g} Hz, {what} as {self.chip}, "
                f"{self.gaps} gap{'s' if self.gaps != 1 else ''}, {sat}")


def read_columns(in_path: Path) -> Columns:
    """The header's axis count and gyro presence (ReplayError for a bad header or unreadable file)."""
    in_path = Path(in_path)
    try:
        with open(in_path, newline="", encoding="utf-8") as fh:
            reader = _CsvReader(fh, in_path)
    except OSError as exc:
        raise ReplayError(f"{in_path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ReplayError(f"{in_path}: not UTF-8 text (expected a CSV with a header row)") from None
    return Columns(reader.axes, reader.has_gyro)


def replay_config(config: Config, columns: Columns, chip: str | None = None, mode: str | None = None,
                  range_g: float | None = None, range_dps: float | None = None,
                  ) -> tuple[Config, list[str]]:
    """The config a replay runs with: the chip that can have recorded these columns, the mode, and the
    recorder's ranges when given, each validated as in a file. Returns it and notes for the user.
    Raises ReplayError when the columns and the chip or mode cannot go together, ConfigError for a
    value the chip does not have."""
    notes: list[str] = []
    want = chip or config.sensor.chip
    if chip is None and columns.has_gyro and not has_gyro(want):
        want = GYRO_CHIPS[0]
        notes.append(f"gx, gy, gz columns: replayed as {want} (config chip {config.sensor.chip} has no gyro; "
                     "--chip to choose)")
    if columns.has_gyro and not has_gyro(want):
        raise ReplayError(f"--chip {want} has no gyro, but the CSV has gx, gy, gz columns (gyro chips: "
                          f"{', '.join(GYRO_CHIPS)}; or drop the columns)")
    if (mode or config.estimator.mode) == "dynamic" and not columns.has_gyro:
        raise ReplayError("dynamic mode needs the gyro readings, and the CSV has no gx, gy, gz columns "
                          "(use --mode static)")
    changes: dict[str, object] = {}
    if want != config.sensor.chip:
        changes["sensor.chip"] = want
        if range_g is None:  # the config's range may not exist on the other chip; unused for saturation
            changes["sensor.accel_full_scale_g"] = max(rng for rng, _ in regs.ACCEL_FS[want].values())
    if range_g is not None:
        changes["sensor.accel_full_scale_g"] = range_g
    if range_dps is not None:
        if not columns.has_gyro:
            raise ReplayError(f"--range-dps {range_dps:g}: the CSV has no gx, gy, gz columns")
        changes["sensor.gyro_full_scale_dps"] = range_dps
    if mode is not None:
        changes["estimator.mode"] = mode
    return (apply_overrides(config, changes, "replay options") if changes else config), notes


def replay_csv(in_path: Path, out_path: Path, config: Config, mode: str | None = None, *,
               range_g: float | None = None, range_dps: float | None = None) -> int:
    """Replay ``in_path`` into ``out_path``; returns 0 (raises ReplayError on bad input)."""
    replay(in_path, out_path, config, mode, range_g=range_g, range_dps=range_dps)
    return 0


def replay(in_path: Path, out_path: Path, config: Config, mode: str | None = None, *,
           range_g: float | None = None, range_dps: float | None = None) -> ReplaySummary:
    """Replay ``in_path`` into ``out_path`` with ``config`` as it is (see `replay_config` for the chip);
    ``range_g`` / ``range_dps``: the recorder's ranges, for the saturation flags (None: not flagged)."""
    in_path, out_path = Path(in_path), Path(out_path)
    if in_path.resolve() == out_path.resolve():
        raise ReplayError(f"{out_path}: the output would overwrite the input")
    try:
        fh = open(in_path, newline="", encoding="utf-8")  # noqa: SIM115 (closed in finally)
    except OSError as exc:
        raise ReplayError(f"{in_path}: cannot read: {exc.strerror or exc}") from None
    tmp_name = None
    try:
        reader = _CsvReader(fh, in_path)
        chunks = reader.chunks()
        first = next(chunks, None)
        if first is None or len(first.t) < 2:
            raise ReplayError(f"{in_path}: needs at least 2 samples to derive the sampling rate")
        info = sensor_info(config, in_path, first.t, reader.axes, reader.has_gyro, range_g=range_g,
                           range_dps=range_dps)
        try:
            # the calibration store of the configured part, where this user's daemon would keep it
            pipeline = Pipeline(resolve_state_dir(config, announce=False), info, mode=mode)
        except StateDirError as exc:
            raise ReplayError(f"{in_path}: {exc}") from None
        except ValueError as exc:  # e.g. dynamic without gyro columns: name the file, not only the config
            raise ReplayError(f"{in_path}: {exc}") from None
        summary = ReplaySummary(info.chip, info.accel_axes, info.has_gyro, rate_hz=info.odr_hz,
                                range_g=range_g, range_dps=range_dps,
                                saturated=0 if range_g is not None or range_dps is not None else None)
        columns = (OUT_COLUMNS + (DYNAMIC_COLUMNS if pipeline.mode == "dynamic" else ())
                   + profile_columns(config.profiles, pipeline.profiles.active))
        fmt = [_FMT.get(c, "%d" if c in _INT_COLUMNS or c.startswith("alarm_") else _DEFAULT_FMT)
               for c in columns]
        fd, tmp_name = tempfile.mkstemp(dir=out_path.parent, prefix=f".{out_path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as out:
            out.write(",".join(columns) + "\n")
            period = 1.0 / info.odr_hz
            last_t = -math.inf
            try:
                for chunk in _chain(first, chunks):
                    for batch in _batches(chunk, info, period, last_t, summary):
                        res = pipeline.update(batch)
                        _write(out, res, columns, fmt)
                    last_t = float(chunk.t[-1])
            except UnicodeDecodeError:
                raise ReplayError(f"{in_path}: not UTF-8 text after line {reader.line_num}") from None
        os.chmod(tmp_name, 0o644)
        os.replace(tmp_name, out_path)
        tmp_name = None
        return summary
    except UnicodeDecodeError:
        raise ReplayError(f"{in_path}: not UTF-8 text (expected a CSV with a header row)") from None
    finally:
        fh.close()
        if tmp_name is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)


def sensor_info(config: Config, in_path: Path, t: np.ndarray, axes: int, has_gyro: bool, *,
                range_g: float | None = None, range_dps: float | None = None) -> SensorInfo:
    """The SensorInfo a replay runs with: config's sensor section plus the file's rate and axes. The
    full scales are the recorder's ranges when given, else infinite: nothing is marked saturated
    (the estimators' own rail checks included) for a range the CSV does not state."""
    s = config.sensor
    dt = float(np.median(np.diff(t)))
    odr = 1.0 / dt
    fs_g = s.accel_full_scale_g if range_g is None else range_g
    sens_g = next((mg * 1e-3 for rng, mg in regs.ACCEL_FS.get(s.chip, {}).values()
                   if rng == fs_g), fs_g / 32768.0)
    gyro_fs, gyro_sens = 0.0, 0.0
    if has_gyro:
        fs_dps = s.gyro_full_scale_dps if range_dps is None else range_dps
        gyro_sens = regs.GYRO_FS.get(fs_dps, (0, fs_dps / 32.768))[1] * 1e-3
        gyro_fs = math.inf if range_dps is None else range_dps
    return SensorInfo(chip=s.chip, bus=f"replay {in_path}", address=s.address, accel_axes=axes,
                      has_gyro=has_gyro, odr_hz=odr,
                      accel_full_scale_g=math.inf if range_g is None else range_g,
                      accel_sensitivity_g_per_lsb=sens_g, gyro_full_scale_dps=gyro_fs,
                      gyro_sensitivity_dps_per_lsb=gyro_sens, lpf2_divisor=s.lpf2_divisor)


# --- reading ------------------------------------------------------------------------------------

class _Chunk:
    __slots__ = ("accel", "gyro", "lines", "t", "temp")

    def __init__(self, t: np.ndarray, accel: np.ndarray, gyro: np.ndarray | None, temp: np.ndarray | None,
                 lines: np.ndarray) -> None:
        self.t, self.accel, self.gyro, self.temp, self.lines = t, accel, gyro, temp, lines


class _CsvReader:
    """Header check, then chunks of parsed rows with their line numbers for messages."""

    def __init__(self, fh: TextIO, path: Path) -> None:
        self.path = path
        self._reader = csv.reader(fh)
        header = None
        for row in self._reader:
            if any(cell.strip() for cell in row):
                header = [c.strip().lower() for c in row]
                break
        if header is None:
            raise ReplayError(f"{path}: empty file (expected a header row: "
                              "t, ax, ay[, az, gx, gy, gz, temp])")
        self._header_line = self._reader.line_num
        seen: dict[str, int] = {}
        for i, name in enumerate(header):
            if name in seen and name:
                raise ReplayError(f"{path}:{self._header_line}: column {name!r} appears twice "
                                  f"(columns {seen[name] + 1} and {i + 1})")
            seen[name] = i
        self.ncols = len(header)
        for need in ("t", "ax", "ay"):
            if need not in seen:
                raise ReplayError(f"{path}:{self._header_line}: missing column {need!r} "
                                  f"(header: {', '.join(header)})")
        self.axes = 3 if "az" in seen else 2
        gyro = [g for g in ("gx", "gy", "gz") if g in seen]
        if gyro and len(gyro) != 3:
            missing = [g for g in ("gx", "gy", "gz") if g not in seen]
            raise ReplayError(f"{path}:{self._header_line}: gyro columns need all of gx, gy, gz; "
                              f"missing {', '.join(missing)}")
        self.has_gyro = bool(gyro)
        self.names = ["t", "ax", "ay"] + (["az"] if self.axes == 3 else []) + gyro \
            + (["temp"] if "temp" in seen else [])
        self._idx = [seen[n] for n in self.names]
        self._get = itemgetter(*self._idx)

    @property
    def line_num(self) -> int:
        """The last line read (for messages about the file's encoding)."""
        return self._reader.line_num

    def chunks(self) -> Iterator[_Chunk]:
        rows: list[tuple[str, ...]] = []
        lines: list[int] = []
        prev_t = -math.inf
        prev_line = self._header_line
        for row in self._reader:
            if len(row) != self.ncols:
                if not any(cell.strip() for cell in row):
                    continue  # blank line
                raise ReplayError(f"{self.path}:{self._reader.line_num}: expected {self.ncols} columns "
                                  f"as in the header, found {len(row)}")
            rows.append(self._get(row))
            lines.append(self._reader.line_num)
            if len(rows) >= CHUNK_ROWS:
                chunk = self._parse(rows, lines, prev_t, prev_line)
                prev_t, prev_line = float(chunk.t[-1]), lines[-1]
                rows, lines = [], []
                yield chunk
        if rows:
            yield self._parse(rows, lines, prev_t, prev_line)

    def _parse(self, rows: list[tuple[str, ...]], lines: list[int], prev_t: float,
               prev_line: int) -> _Chunk:
        try:
            data = np.array(rows, dtype=float)
        except ValueError:
            data = None
        if data is None or data.ndim != 2:
            self._raise_bad_cell(rows, lines)
        bad = ~np.isfinite(data)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise ReplayError(f"{self.path}:{lines[r]}: column {self.names[c]!r}: {rows[r][c]!r} is not "
                              "a finite number")
        t = data[:, 0]
        dt = np.diff(np.concatenate([[prev_t], t]))
        nonincr = np.flatnonzero(dt <= 0.0)
        if nonincr.size:
            r = int(nonincr[0])
            before = prev_t if r == 0 else t[r - 1]
            before_line = prev_line if r == 0 else lines[r - 1]
            raise ReplayError(f"{self.path}:{lines[r]}: column 't': {rows[r][0]!r} is not after "
                              f"{before!r} (line {before_line}): time must strictly increase")
        k = 3 + (self.axes == 3)
        accel = np.full((len(rows), 3), math.nan)
        accel[:, : self.axes] = data[:, 1:k]
        gyro = data[:, k:k + 3] if self.has_gyro else None
        temp = data[:, -1] if self.names[-1] == "temp" else None
        return _Chunk(t, accel, gyro, temp, np.asarray(lines))

    def _raise_bad_cell(self, rows: list[tuple[str, ...]], lines: list[int]) -> NoReturn:
        for row, line in zip(rows, lines, strict=True):
            for name, cell in zip(self.names, row, strict=True):
                try:
                    float(cell)
                except ValueError:
                    raise ReplayError(f"{self.path}:{line}: column {name!r}: {cell!r} is not a number") \
                        from None
        raise ReplayError(f"{self.path}: rows {lines[0]}-{lines[-1]} could not be read as numbers")


def _chain(first: _Chunk, rest: Iterator[_Chunk]) -> Iterator[_Chunk]:
    yield first
    yield from rest


# --- batching as the driver would ---------------------------------------------------------------

def _batches(chunk: _Chunk, info: SensorInfo, period: float, last_t: float,
             summary: ReplaySummary | None = None) -> Iterator[SampleBatch]:
    """Split a chunk where the driver's batch flags would change: a gap sample is a batch of its own
    with TIMESTAMP_GAP (the estimator carries the flag through its filter memory), and runs of
    out-of-range temperature are batches with TEMPERATURE_RANGE. Counts into ``summary``."""
    n = len(chunk.t)
    dt = np.diff(np.concatenate([[last_t], chunk.t]))
    gap = dt > GAP_PERIODS * period
    gap[0] &= math.isfinite(last_t)
    lo, hi = OPERATING_TEMPERATURE_C
    hot = np.zeros(n, dtype=bool) if chunk.temp is None else (chunk.temp < lo) | (chunk.temp > hi)
    sat = np.any(np.abs(chunk.accel[:, : info.accel_axes]) >= info.accel_full_scale_g, axis=1)
    gyro_sat = (np.zeros(n, dtype=bool) if chunk.gyro is None
                else np.any(np.abs(chunk.gyro) >= info.gyro_full_scale_dps, axis=1))
    if summary is not None:
        summary.samples += n
        summary.gaps += int(gap.sum())
        if summary.saturated is not None:
            summary.saturated += int((sat | gyro_sat).sum())
    cuts = set(np.flatnonzero(gap).tolist()) | set((np.flatnonzero(gap) + 1).tolist())
    cuts |= set((np.flatnonzero(np.diff(hot)) + 1).tolist())
    bounds = sorted({0, n, *(c for c in cuts if 0 < c < n)})
    for s, e in itertools.pairwise(bounds):
        flags = BatchFlag.NONE
        if gap[s]:
            flags |= BatchFlag.TIMESTAMP_GAP
        if hot[s]:
            flags |= BatchFlag.TEMPERATURE_RANGE
        if sat[s:e].any():
            flags |= BatchFlag.ACCEL_SATURATED
        if gyro_sat[s:e].any():
            flags |= BatchFlag.GYRO_SATURATED
        temp = math.nan if chunk.temp is None else float(chunk.temp[e - 1])
        yield SampleBatch(t=chunk.t[s:e], accel_g=chunk.accel[s:e],
                          gyro_dps=None if chunk.gyro is None else chunk.gyro[s:e],
                          temperature_c=temp, flags=flags, accel_axes=info.accel_axes)


# --- writing ------------------------------------------------------------------------------------

def profile_columns(settings: ProfileSettings, active: bool) -> tuple[str, ...]:
    """The profile columns of the output for these settings (none when no profile or alarm is on)."""
    if not active:
        return ()
    return (PROFILE_COLUMNS
            + tuple(f"alarm_{n}" for n, _ in ALARM_SOURCES if getattr(settings.alarms, n).enabled)
            + (LEVELING_COLUMNS if settings.leveling.enabled else ())
            + (ROLLOVER_COLUMNS if settings.rollover.enabled else ())
            + (SOLAR_COLUMNS if settings.solar.enabled else ()))


def _profile_values(p: ProfileReport) -> dict[str, float]:
    """One row's profile columns (NaN where a report is missing)."""
    nan = math.nan
    row: dict[str, float] = {"alarm_level": int(p.level), "warn_bits": p.bits(AlarmLevel.WARN),
                             "trip_bits": p.bits(AlarmLevel.TRIP)}
    for n, a in p.alarms:
        row[f"alarm_{n}"] = int(a.level)
    lev, rol, sol = p.leveling, p.rollover, p.solar
    row.update(leveling_error_long_deg=nan if lev is None else lev.error_long_deg,
               leveling_error_lat_deg=nan if lev is None else lev.error_lat_deg,
               level_reached=0 if lev is None else int(lev.level_reached),
               rollover_margin_pct=nan if rol is None else rol.margin_pct,
               roll_rate_dps=nan if rol is None else rol.roll_rate_dps,
               rollover_events=0 if rol is None else rol.event_count,
               solar_target_deg=nan if sol is None else sol.target_deg,
               solar_tracking_error_deg=nan if sol is None else sol.tracking_error_deg,
               solar_mode=0 if sol is None else sol.mode_code)
    return row


def _write(out: TextIO, res: TiltBatch, columns: tuple[str, ...], fmt: list[str]) -> None:
    n = len(res)
    if n == 0:
        return
    cols = {
        "t": res.t, "up_x": res.up[:, 0], "up_y": res.up[:, 1], "up_z": res.up[:, 2],
        "valid": res.valid.astype(float), "flags": res.flags.astype(float),
    }
    q = res.quaternion
    b = res.gyro_bias_dps
    for i, name in enumerate(("qw", "qx", "qy", "qz")):
        cols[name] = q[:, i] if q is not None else np.full(n, math.nan)
    for i, name in enumerate(("gyro_bias_x_dps", "gyro_bias_y_dps", "gyro_bias_z_dps")):
        cols[name] = b[:, i] if b is not None else np.full(n, math.nan)
    wanted = [c for c in columns if c not in cols and not hasattr(res, c)]
    if wanted:  # profile columns: one report per row
        rows = [_profile_values(p) for p in (res.profile or ())]
        for c in wanted:
            cols[c] = np.array([r.get(c, 0) for r in rows], dtype=float) if rows else np.full(n, math.nan)
    table = np.column_stack([cols[c] if c in cols else getattr(res, c) for c in columns])
    np.savetxt(out, table, fmt=fmt, delimiter=",")
