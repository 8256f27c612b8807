"""The emulator's analog side: a scenario's true motion seen through one device's error model.

`SensorPhysics` implements `AnalogSource` for the chip model. Two properties matter to tests:

- **Reproducible in any chunking.** Random numbers come from a counter-based generator keyed by
  (seed, stream, sample instant): the white noise of the sample at time t is a pure function of
  ``round(t / 1 µs)``, and the random walks are built on a fixed 1 s grid whose increments are keyed
  by grid index (prefix sums cached per 4096-s block). So ``sample(t)`` gives bit-identical results
  whether t comes in one call or a thousand, and whatever came before.
- **An element, not a point sampler.** The real chips decimate a fast internal conversion through
  LPF1 (bandwidth ODR/2), so vibration above ODR/2 is attenuated rather than aliased at full
  amplitude. Each output sample averages the element's (nonlinear) response over ``oversample``
  instants spread across one ODR period centred on t (a boxcar: sinc response, nulls at multiples
  of the ODR, no delay), then adds white noise at the AN5551 eq. 13 level for BW = ODR/2. The
  nonlinear terms act before the average, so vibration rectification survives the filter, as on
  the real part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.kinematics import PoseScenario, Scenario, WithTemperature, times
from gatewayd.emulator.replay import Replay
from gatewayd.emulator.scenarios import make_scenario
from gatewayd.emulator.source import AnalogSample, MotionTruth

if TYPE_CHECKING:
    from gatewayd.sensors.settings import SensorSettings

TICK_S = 1e-6  # noise is keyed by the sample instant quantised to 1 µs (ODR periods are >= 150 µs)
WALK_STEP_S = 1.0  # random-walk grid; linear in between
WALK_BLOCK = 4096  # grid points per cached block

_U = np.uint64
_GAMMA = _U(0x9E3779B97F4A7C15)
_M1 = _U(0xBF58476D1CE4E5B9)
_M2 = _U(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = _U(30), _U(27), _U(31), _U(11)

STREAM_NOISE = 1  # normals 0-2 accel x, y, z; 3-5 gyro x, y, z
STREAM_ACCEL_WALK = 3
STREAM_GYRO_WALK = 4


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser (a bijection on uint64 with full avalanche)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def stream_key(seed: int, stream: int) -> np.uint64:
    """A 64-bit key for one (seed, stream): distinct streams never share counters."""
    with np.errstate(over="ignore"):
        k = _mix(np.array([(int(seed) & 0xFFFFFFFFFFFFFFFF) ^ (stream << 56)], dtype=np.uint64) + _GAMMA)
        return _mix(k ^ _U(0xD1B54A32D192ED03))[0]


def counter_normals(key: np.uint64, counter: np.ndarray, k: int = 3) -> np.ndarray:
    """``k`` (even or 3) independent N(0, 1) per counter value, (N, k): a pure function of (key, counter).

    Box-Muller on uniforms from two SplitMix64 rounds of ``counter * 8 + lane``; up to 8 lanes give
    4 pairs, so up to 8 normals per counter (the first ``k`` are returned: the first three do not
    depend on ``k``).
    """
    if not 1 <= k <= 8:
        raise ValueError(f"counter_normals gives 1..8 normals per counter, not {k}")
    pairs = (k + 1) // 2
    c = np.asarray(counter).astype(np.int64).view(np.uint64)
    with np.errstate(over="ignore"):
        lanes = (c * _U(8))[:, None] + np.arange(2 * pairs, dtype=np.uint64)[None, :]
        z = _mix(_mix(lanes * _GAMMA + key) ^ key)
    u = ((z >> _S11).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)  # (0, 1), 53 bits
    r = np.sqrt(-2.0 * np.log(u[:, 0::2]))
    a = 2.0 * np.pi * u[:, 1::2]
    out = np.empty((c.shape[0], 2 * pairs))
    out[:, 0::2] = r * np.cos(a)
    out[:, 1::2] = r * np.sin(a)
    # order: pair 0 cos, pair 0 sin, pair 1 cos, ... -> axes x, y, z, then gyro x, y, z
    return out[:, :k]


class RandomWalk:
    """A 3-axis standard Wiener process W(t) (W(0) = 0, var t) on a fixed grid, pure in t.

    Increments over grid step k are keyed by k; block prefix sums are built once and cached, so the
    cost is one block of hashing per 4096 s of emulated time, whatever the call pattern.
    """

    def __init__(self, key: np.uint64, step_s: float = WALK_STEP_S, block: int = WALK_BLOCK) -> None:
        self.key = key
        self.step_s = step_s
        self.block = block
        self._starts: list[np.ndarray] = [np.zeros(3)]  # W at the first grid point of each block
        self._cache: dict[int, np.ndarray] = {}

    def _block(self, b: int) -> np.ndarray:
        """W at grid points b*B .. (b+1)*B (B+1 rows)."""
        got = self._cache.get(b)
        if got is not None:
            return got
        while len(self._starts) <= b:  # extend prefix starts sequentially (cheap, once)
            j = len(self._starts) - 1
            inc = counter_normals(self.key, np.arange(j * self.block + 1, (j + 1) * self.block + 1))
            self._starts.append(self._starts[j] + inc.sum(axis=0) * math.sqrt(self.step_s))
        inc = counter_normals(self.key, np.arange(b * self.block + 1, (b + 1) * self.block + 1))
        vals = np.vstack([self._starts[b], self._starts[b] + np.cumsum(inc, axis=0) * math.sqrt(self.step_s)])
        if len(self._cache) >= 4:
            self._cache.pop(next(iter(self._cache)))
        self._cache[b] = vals
        return vals

    def __call__(self, t: np.ndarray) -> np.ndarray:
        x = np.maximum(np.asarray(t, float), 0.0) / self.step_s  # the walk starts at t = 0
        k = np.floor(x).astype(np.int64)
        frac = (x - k)[:, None]
        out = np.empty((x.shape[0], 3))
        blocks = k // self.block
        if blocks[0] == blocks[-1]:  # the usual case: one block, no masks
            b = int(blocks[0])
            vals = self._block(b)
            i = k - b * self.block
            return vals[i] * (1.0 - frac) + vals[i + 1] * frac
        for b in np.unique(blocks):
            sel = blocks == b
            vals = self._block(int(b))
            i = k[sel] - int(b) * self.block
            out[sel] = vals[i] * (1.0 - frac[sel]) + vals[i + 1] * frac[sel]
        return out


@dataclass(slots=True)
class _Ahead:
    """Deterministic outputs precomputed on the chip's sample grid (``anchor + j / odr``)."""

    odr_hz: float
    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray | None
    temp: np.ndarray
    ticks: np.ndarray  # noise counters of the grid instants
    normals: np.ndarray | None  # their standard normals (None: no noise in this model)
    pos: int = 0  # where the next request is expected to start


class SensorPhysics:
    """`AnalogSource` for the chip model: ``scenario`` seen through ``error_model``, noise keyed by ``seed``.

    ``oversample``: element instants averaged per output sample (the LPF1 stand-in, see the module
    doc); 1 = point samples. ``lookahead_s``: the deterministic part (scenario, error model, random
    walks) is computed ahead on the sample grid in blocks of this length, so that the chip model's
    many small calls (a FIFO read every few samples) cost a lookup each; a requested instant within
    a few ulps of a precomputed one reuses it (values then agree with a fresh evaluation to
    ~1e-15 g; noise is always keyed by the requested instant, so it is bit-identical). 0 = compute
    every call exactly.
    """

    def __init__(self, scenario: Scenario, error_model: ErrorModel, seed: int = 1, oversample: int = 4,
                 lookahead_s: float = 0.5) -> None:
        if oversample < 1:
            raise ValueError(f"oversample must be >= 1, got {oversample}")
        if not lookahead_s >= 0:
            raise ValueError(f"lookahead_s must be >= 0, got {lookahead_s}")
        self.scenario = scenario
        self.errors = error_model
        self.seed = int(seed)
        self.oversample = int(oversample)
        self.lookahead_s = float(lookahead_s)
        self._key = stream_key(seed, STREAM_NOISE)
        acc, gyr = error_model.accel, error_model.gyro
        walk_a, walk_g = any(acc.bias_rw_mg_per_rt_s), any(gyr.bias_rw_dps_per_rt_s)
        self._walk_a = RandomWalk(stream_key(seed, STREAM_ACCEL_WALK)) if walk_a else None
        self._walk_g = RandomWalk(stream_key(seed, STREAM_GYRO_WALK)) if walk_g else None
        self._rw_a = np.asarray(acc.bias_rw_mg_per_rt_s) * 1e-3
        self._rw_g = np.asarray(gyr.bias_rw_dps_per_rt_s)
        self._has_gyro = error_model.has_gyro
        self._ahead: _Ahead | None = None
        self._sig: tuple[float, np.ndarray, np.ndarray] | None = None
        self.stats = {"calls": 0, "computed": 0, "reused": 0}

    @property
    def chip(self) -> str:
        return self.errors.chip

    def truth(self, t: np.ndarray) -> MotionTruth:
        """Ground truth at ``t`` (what the scenario says, before any sensor error)."""
        return self.scenario.truth(times(t))

    def _sigmas(self, odr_hz: float) -> tuple[np.ndarray, np.ndarray]:
        if self._sig is None or self._sig[0] != odr_hz:
            sig_g = self.errors.gyro.noise_sigma_dps(odr_hz) if self._has_gyro else np.zeros(3)
            self._sig = (odr_hz, self.errors.accel.noise_sigma_g(odr_hz), sig_g)
        return self._sig[1], self._sig[2]

    def _noise_count(self, odr_hz: float) -> int:
        """Normals needed per sample: 0 (no noise), 3 (accel) or 6 (accel and gyro)."""
        sig_a, sig_g = self._sigmas(odr_hz)
        return 6 if sig_g.any() else (3 if sig_a.any() else 0)

    def _deterministic(self, t: np.ndarray, odr_hz: float
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Accel, gyro (None without one) and temperature at ``t`` without white noise."""
        n, m = t.shape[0], self.oversample
        scn, profile = self.scenario, None
        if isinstance(scn, WithTemperature):
            scn, profile = scn.scenario, scn.temperature
        if m > 1 and isinstance(scn, PoseScenario) and not isinstance(scn, Replay):
            # fast path: forces at the sub-sample instants, the gyro's window mean from the rotation
            # across the window (the boxcar mean of the rate), no per-instant rate differences
            offs = ((np.arange(m) + 0.5) / m - 0.5) / odr_hz
            tt = (t[:, None] + offs[None, :]).ravel()
            temp_sub = np.asarray(profile(tt) if profile is not None else scn.temperature_c(tt), float)
            temp_sub = temp_sub * np.ones(tt.shape)
            accel = self.errors.accel.apply(scn.specific_force_g(tt), temp_sub).reshape(n, m, 3).mean(axis=1)
            temp = temp_sub.reshape(n, m).mean(axis=1)
            gyro = None
            if self._has_gyro:
                gyro = self.errors.gyro.apply(scn.mean_rate_dps(t, 1.0 / odr_hz), temp)
        else:
            if m > 1:
                offs = ((np.arange(m) + 0.5) / m - 0.5) / odr_hz
                tt = (t[:, None] + offs[None, :]).ravel()
            else:
                tt = t
            tr = self.scenario.truth(tt)
            accel = self.errors.accel.apply(tr.specific_force_g, tr.temperature_c)
            gyro = self.errors.gyro.apply(tr.rate_dps, tr.temperature_c) if self._has_gyro else None
            temp = tr.temperature_c
            if m > 1:
                accel = accel.reshape(n, m, 3).mean(axis=1)
                temp = temp.reshape(n, m).mean(axis=1)
                if gyro is not None:
                    gyro = gyro.reshape(n, m, 3).mean(axis=1)
        if self._walk_a is not None:
            accel = accel + self._walk_a(t) * self._rw_a
        if gyro is not None and self._walk_g is not None:
            gyro = gyro + self._walk_g(t) * self._rw_g
        self.stats["computed"] += n
        return accel, gyro, temp

    def _cached(self, t: np.ndarray, odr_hz: float
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray | None]:
        n = t.shape[0]
        ah = self._ahead
        if ah is not None and ah.odr_hz == odr_hz:  # fast path: the request continues the grid
            p = ah.pos
            seg = ah.t[p:p + n]
            if seg.shape[0] == n and (n == 0 or np.max(np.abs(seg - t)) <= 64.0 * np.spacing(
                    max(abs(float(t[-1])), 1.0))):
                ah.pos = p + n
                self.stats["reused"] += n
                normals = None
                if ah.normals is not None:
                    ticks = np.rint(t / TICK_S).astype(np.int64)
                    # the same counters as the requested instants (always, but for an instant within
                    # a few ulps of a half-microsecond boundary): then the noise is bit-identical
                    normals = ah.normals[p:p + n] if np.array_equal(ticks, ah.ticks[p:p + n]) else None
                out = (ah.accel[p:p + n], (None if ah.gyro is None else ah.gyro[p:p + n]),
                       ah.temp[p:p + n].copy(), normals)
                if ah.t.shape[0] - ah.pos < 0.25 * max(8, math.ceil(self.lookahead_s * odr_hz)):
                    self._refill(t, np.ones(n, dtype=bool), np.arange(p, p + n), odr_hz)
                return out
        hit = np.zeros(n, dtype=bool)
        near = np.zeros(n, dtype=np.int64)
        if ah is not None and ah.odr_hz == odr_hz and ah.t.shape[0]:
            size = ah.t.shape[0]
            j = np.searchsorted(ah.t, t)
            j1 = np.minimum(j, size - 1)
            j0 = np.maximum(j - 1, 0)
            near = np.where(np.abs(ah.t[j1] - t) < np.abs(ah.t[j0] - t), j1, j0)
            tol = 64.0 * np.spacing(max(abs(float(t[-1])), 1.0))
            hit = np.abs(ah.t[near] - t) <= tol
        if hit.all():
            assert ah is not None
            out = ah.accel[near], (None if ah.gyro is None else ah.gyro[near]), ah.temp[near]
            self.stats["reused"] += n
        else:
            miss = ~hit
            acc_m, gyr_m, tmp_m = self._deterministic(t[miss], odr_hz)
            if not hit.any():
                out = acc_m, gyr_m, tmp_m
            else:
                assert ah is not None
                accel = np.empty((n, 3))
                accel[hit], accel[miss] = ah.accel[near[hit]], acc_m
                temp = np.empty(n)
                temp[hit], temp[miss] = ah.temp[near[hit]], tmp_m
                gyro = None
                if gyr_m is not None and ah.gyro is not None:
                    gyro = np.empty((n, 3))
                    gyro[hit], gyro[miss] = ah.gyro[near[hit]], gyr_m
                out = accel, gyro, temp
                self.stats["reused"] += int(hit.sum())
        before = self._ahead
        self._refill(t, hit, near, odr_hz)
        if self._ahead is before and before is not None and hit[-1]:
            before.pos = int(near[-1]) + 1
        return (*out, None)

    def _refill(self, t: np.ndarray, hit: np.ndarray, near: np.ndarray, odr_hz: float) -> None:
        """Precompute the next block once fewer than a quarter of it is left beyond the request."""
        per = 1.0 / odr_hz
        size = max(8, math.ceil(self.lookahead_s * odr_hz))
        ah = self._ahead
        if ah is not None and ah.odr_hz == odr_hz and ah.t.shape[0] and ah.t[-1] - t[-1] > 0.25 * size * per:
            return
        # the grid anchor: the last requested instant known to be on the chip's sample grid
        anchor = None
        if hit[-1]:
            assert ah is not None
            anchor = float(ah.t[near[-1]])
        else:
            d = np.diff(t)
            on = np.nonzero(np.abs(d - per) <= 1e-9 * per + 64.0 * np.spacing(max(abs(float(t[-1])), 1.0)))[0]
            if on.size:
                anchor = float(t[on[-1] + 1])
            elif ah is not None and ah.odr_hz == odr_hz and ah.t.shape[0]:
                anchor = float(ah.t[-1])
        if anchor is None:
            return
        keep = None
        if hit[-1] and ah is not None:  # still on the cached grid: keep what is left, extend from its end
            keep = slice(int(near[-1]) + 1, ah.t.shape[0])
            anchor = float(ah.t[-1])
        grid = anchor + np.arange(1, size + 1) * per
        accel, gyro, temp = self._deterministic(grid, odr_hz)
        ticks = np.rint(grid / TICK_S).astype(np.int64)
        k = self._noise_count(odr_hz)
        normals = counter_normals(self._key, ticks, k) if k else None
        if keep is not None and ah is not None:
            grid = np.concatenate([ah.t[keep], grid])
            accel = np.concatenate([ah.accel[keep], accel])
            temp = np.concatenate([ah.temp[keep], temp])
            gyro = None if gyro is None or ah.gyro is None else np.concatenate([ah.gyro[keep], gyro])
            ticks = np.concatenate([ah.ticks[keep], ticks])
            if normals is not None and ah.normals is not None:
                normals = np.concatenate([ah.normals[keep], normals])
        self._ahead = _Ahead(odr_hz, grid, accel, gyro, temp, ticks, normals)
        if keep is None:
            self._ahead.pos = 0

    def sample(self, t: np.ndarray, odr_hz: float) -> AnalogSample:
        """Element outputs at ``t`` for a chip running at ``odr_hz`` (white noise for BW = ODR/2)."""
        t = times(t)
        n = t.shape[0]
        if not odr_hz > 0:
            raise ValueError(f"odr_hz must be > 0, got {odr_hz}")
        self.stats["calls"] += 1
        if n == 0:
            empty = np.zeros((0, 3))
            return AnalogSample(accel_g=empty, gyro_dps=empty.copy(), temperature_c=np.zeros(0))
        normals = None
        if self.lookahead_s > 0:
            accel, gyro, temp, normals = self._cached(t, odr_hz)
        else:
            accel, gyro, temp = self._deterministic(t, odr_hz)
        k = self._noise_count(odr_hz)
        if k:
            if normals is None:
                normals = counter_normals(self._key, np.rint(t / TICK_S).astype(np.int64), k)
            sig_a, sig_g = self._sigmas(odr_hz)
            accel = accel + normals[:, :3] * sig_a
            if k == 6 and gyro is not None:
                gyro = gyro + normals[:, 3:6] * sig_g
        return AnalogSample(accel_g=accel, gyro_dps=np.zeros((n, 3)) if gyro is None else gyro,
                            temperature_c=temp)


def make_physics(sensor_settings: SensorSettings) -> SensorPhysics:
    """The physics a config's ``[sensor]`` section describes (chip, emulator scenario, errors, seed)."""
    emu = sensor_settings.emulator
    model = ErrorModel.from_name(emu.errors, sensor_settings.chip, emu.seed)
    return SensorPhysics(make_scenario(emu), model, seed=emu.seed)
