"""Every formula of ST AN5551 (Rev 2) sections 1, 2 and 4.1, vectorised: numpy arrays in, degrees out.

Inputs are normalised readings in g (1 g = the reading of an axis pointing straight up at rest).
Arguments of asin/acos are clipped to [-1, 1] because noise and error can push a reading past 1 g;
the clip keeps the angle at its end of range instead of returning NaN.

Normalisation (`up_vector`): a 3-axis sensor measures |a|, so its reading is divided by |a| (the
angles then do not depend on the sensitivity error common to all axes, nor on the local value of g).
A 2-axis sensor has no z reading, so |a| is unknown: dividing x and y by sqrt(x^2 + y^2) would force
the XY plane vertical. Its readings are used as they are (in g) and up_z is formed as
+sqrt(max(0, 1 - x^2 - y^2)), the note's [0, 90] degree range for phi (eq. 6-7): a 2-axis sensor
cannot tell up from down.

Sign convention for the 3-axis phi (eq. 6 with Vxy = sqrt(1 - Z^2), range [-90, 90]): phi carries the
sign of up_z, so it is negative when Z < 0, i.e. the sensor is upside down (its Z axis points down).

The noise side (eq. 9, 10, 13 and Figure 4) is here too: per-sample noise from the noise density and
bandwidth, its reduction by the moving average and the first-order low-pass, and the angle error it
causes at a given pose.
"""

from __future__ import annotations

import math

import numpy as np

from gatewayd.sensors import registers as regs
from gatewayd.sensors.datasheet import accel_noise_density_g

ArrayLike = np.ndarray | float


def _clip1(x: ArrayLike) -> np.ndarray:
    """Clip to [-1, 1] (two ufuncs: np.clip's Python wrapper costs more than the work on small batches)."""
    return np.minimum(np.maximum(x, -1.0), 1.0)

# Accelerometer noise density, g/sqrt(Hz), from gatewayd/data/sensors/<chip>.toml (IIS2ICLX 15 ug/sqrt(Hz),
# AN5551 section 4.1 and eq. 13; ISM330DHCX 60 ug/sqrt(Hz), inferred: see that file for the source).
NOISE_DENSITY_G_PER_SQRT_HZ: dict[str, float] = {chip: accel_noise_density_g(chip) for chip in regs.CHIPS}

# Eq. 13: RMS noise ~ noise density * sqrt(1.6 * BW). 1.6 is close to pi/2, the equivalent noise
# bandwidth of a single-pole roll-off relative to its -3 dB bandwidth.
NOISE_BANDWIDTH_FACTOR = 1.6


# --- Section 1: single-axis / single-plane tilt (eq. 1-3) --------------------------------------

def tilt_asin_deg(x: ArrayLike) -> np.ndarray:
    """Eq. 3 (first form): phi = asin(X), X = g sin(phi) (eq. 1). Range [-90, 90]."""
    return np.degrees(np.arcsin(_clip1(x)))


def tilt_acos_deg(y: ArrayLike) -> np.ndarray:
    """Eq. 3 (second form): phi = acos(Y), Y = g cos(phi) (eq. 2). Range [0, 180]."""
    return np.degrees(np.arccos(_clip1(y)))


def tilt_atan_deg(x: ArrayLike, y: ArrayLike) -> np.ndarray:
    """Eq. 3 (third form): phi = atan2(X, Y). Range (-180, 180]: the full circle of a 2-axis sensor."""
    return np.degrees(np.arctan2(x, y))


# --- Section 2: dual-plane tilt (eq. 4-8) ---------------------------------------------------------

def theta_deg(x: ArrayLike) -> np.ndarray:
    """Eq. 4: theta_2x = asin(X), angle between the X axis and the horizontal plane, [-90, 90]."""
    return tilt_asin_deg(x)


def psi_deg(y: ArrayLike) -> np.ndarray:
    """Eq. 5: psi_2x = asin(Y), angle between the Y axis and the horizontal plane, [-90, 90]."""
    return tilt_asin_deg(y)


def vxy_2axis(x: ArrayLike, y: ArrayLike) -> np.ndarray:
    """Eq. 7: Vxy = sqrt(X^2 + Y^2) (2-axis sensor: no Z information)."""
    return np.hypot(x, y)


def vxy_3axis(z: ArrayLike) -> np.ndarray:
    """Eq. 7, 3-axis form: Vxy = sqrt(1 - Z^2) (Z normalised; clipped so |Z| > 1 gives 0)."""
    z = np.asarray(z, dtype=float)
    return np.sqrt(np.maximum(0.0, 1.0 - z * z))


def phi_2axis_deg(x: ArrayLike, y: ArrayLike) -> np.ndarray:
    """Eq. 6 with eq. 7: phi_2x = asin(sqrt(X^2 + Y^2)), angle of the XY plane to horizontal, [0, 90]."""
    return tilt_asin_deg(vxy_2axis(x, y))


def phi_3axis_deg(z: ArrayLike, vxy: ArrayLike | None = None) -> np.ndarray:
    """Eq. 6 with Vxy = sqrt(1 - Z^2), signed: negative when Z < 0 (upside down). Range [-90, 90].

    For a unit vector Vxy also equals sqrt(X^2 + Y^2); pass that as ``vxy`` where it is known, since
    1 - Z^2 loses precision near level.
    """
    z = np.asarray(z, dtype=float)
    v = vxy_3axis(z) if vxy is None else vxy
    return np.where(z < 0.0, -1.0, 1.0) * tilt_asin_deg(v)


PHI_SIGN_BAND_SIGMA = 5.0  # `phi_3axis_held_deg`: the sign of Z is taken beyond this many noise sigmas


def phi_3axis_held_deg(z: np.ndarray, vxy: np.ndarray, band: float, prev_sign: float = 1.0
                       ) -> tuple[np.ndarray, float]:
    """Eq. 6 signed like `phi_3axis_deg`, with the sign of Z held inside +-band (g) of Z = 0.

    phi = sign(Z) asin(Vxy) jumps from +90 to -90 deg where the XY plane is vertical (Z = 0), so on
    noise it would toggle by 180 deg. Here the sign changes only once Z is beyond ``band`` on the other
    side (hysteresis; the caller passes a few sigmas of its filtered noise); inside the band phi keeps
    the sign it had (``prev_sign`` before the first row), i.e. reads +-(90 - a little) without toggling.
    +90 and -90 are the same physical pose (the plane vertical): the wrap is a representation limit like
    +-180 deg of an atan2 angle. Returns the angles and the sign after the last row.
    """
    z = np.asarray(z, dtype=float)
    s = np.where(z > band, 1.0, np.where(z < -band, -1.0, 0.0))
    if s.size and not s.all():
        idx = np.where(s != 0.0, np.arange(s.size), -1)
        last = np.maximum.accumulate(idx)
        s = np.where(last >= 0, s[np.maximum(last, 0)], prev_sign)
    sign_end = float(s[-1]) if s.size else float(prev_sign)
    return s * tilt_asin_deg(vxy), sign_end


def pitch_deg(x: ArrayLike) -> np.ndarray:
    """Eq. 8: pitch = asin(X), [-90, 90]."""
    return tilt_asin_deg(x)


def roll_deg(y: ArrayLike, z: ArrayLike) -> np.ndarray:
    """Eq. 8: roll = atan2(Y, Z), (-180, 180]."""
    return np.degrees(np.arctan2(y, z))


def inclination_deg(z: ArrayLike, vxy: ArrayLike | None = None) -> np.ndarray:
    """Angle between the sensor Z axis and the up vector: acos(up_z), [0, 180] ([0, 90] on 2 axes).

    With ``vxy`` = sqrt(up_x^2 + up_y^2) it is evaluated as atan2(vxy, up_z), the same angle for a
    unit vector but exact near 0, where acos loses half the digits (1e-6 degree).
    """
    if vxy is None:
        return tilt_acos_deg(z)
    return np.degrees(np.arctan2(vxy, z))


def up_vector(accel_g: np.ndarray, axes: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit up vector (N, 3) from readings (N, 3) in g, and the norm used (|a| for 3 axes, else Vxy).

    3 axes: a / |a|. 2 axes: (x, y, +sqrt(max(0, 1 - x^2 - y^2))); when x^2 + y^2 > 1 (noise or an
    external acceleration) up_z is 0 and (x, y) is scaled to unit length so ``up`` stays a unit vector.
    The second array is |a| (3 axes) or Vxy (2 axes), for the rest check and the error estimate.
    """
    a = np.asarray(accel_g, dtype=float)
    if axes == 3:
        norm = np.sqrt(np.einsum("ij,ij->i", a, a))
        with np.errstate(invalid="ignore", divide="ignore"):
            up = a / norm[:, None]
        return up, norm
    if axes != 2:
        raise ValueError(f"accel_axes must be 2 or 3, not {axes}")
    x, y = a[:, 0], a[:, 1]
    v2 = x * x + y * y
    up = np.empty((a.shape[0], 3))
    scale = np.where(v2 > 1.0, 1.0 / np.sqrt(np.maximum(v2, 1.0)), 1.0)
    up[:, 0] = x * scale
    up[:, 1] = y * scale
    up[:, 2] = np.sqrt(np.maximum(0.0, 1.0 - v2))
    return up, np.sqrt(v2)


# --- Figure 4: sensitivity ----------------------------------------------------------------------

def reading_sensitivity_asin(phi_deg: ArrayLike) -> np.ndarray:
    """Figure 4, arcsin: |dX/dphi| in g per degree for X = sin(phi). Largest near 0 degrees."""
    return np.abs(np.cos(np.radians(phi_deg))) * math.pi / 180.0


def reading_sensitivity_acos(phi_deg: ArrayLike) -> np.ndarray:
    """Figure 4, arccos: |dY/dphi| in g per degree for Y = cos(phi). Largest near 90 degrees."""
    return np.abs(np.sin(np.radians(phi_deg))) * math.pi / 180.0


def reading_sensitivity_atan(phi_deg: ArrayLike) -> np.ndarray:
    """Figure 4, arctan: |d(X, Y)/dphi| in g per degree for (X, Y) = (sin, cos): constant."""
    return np.full(np.shape(phi_deg), math.pi / 180.0)


def angle_gain_asin(x: ArrayLike) -> np.ndarray:
    """d asin(X)/dX in degrees per g: 1/sqrt(1 - X^2) (inf at |X| >= 1), the reciprocal of Figure 4."""
    x = np.asarray(x, dtype=float)
    with np.errstate(divide="ignore"):
        return np.degrees(1.0 / np.sqrt(np.maximum(0.0, 1.0 - x * x)))


def angle_gain_acos(y: ArrayLike) -> np.ndarray:
    """|d acos(Y)/dY| in degrees per g: the same as asin (the two are mirror images)."""
    return angle_gain_asin(y)


def angle_gain_atan(x: ArrayLike, y: ArrayLike) -> np.ndarray:
    """d atan2(X, Y) per g of reading perpendicular to (X, Y), degrees per g: 1/sqrt(X^2 + Y^2)."""
    with np.errstate(divide="ignore"):
        return np.degrees(1.0 / np.hypot(x, y))


def asin_error_deg(s: ArrayLike, sigma: ArrayLike) -> np.ndarray:
    """Angle error of asin(s) for a reading error sigma (g): the linearised sigma * d asin/ds, taken as
    the finite excursion asin(|s|) - asin(|s| - sigma) so it stays finite at 90 degrees, where the
    derivative diverges (there it is about sqrt(2 sigma) rad). asin is convex on [0, 1], so the step
    towards 0 is the larger of the two; |s| > 1 (clipped readings) is treated as 1."""
    a = np.minimum(np.abs(np.asarray(s, dtype=float)), 1.0)
    return np.degrees(np.arcsin(a) - np.arcsin(_clip1(a - sigma)))


# --- Section 4.1: noise, averaging (eq. 9-10), low-pass, eq. 13 -------------------------------------

def noise_rms_g(noise_density_g: float, bandwidth_hz: float, lsb_g: float = 0.0) -> float:
    """Eq. 13: per-sample RMS noise = noise density * sqrt(1.6 * BW) (IIS2ICLX at BW 25 Hz: ~95 ug),
    plus in quadrature the rounding of the ADC word, LSB / sqrt(12) (section 6, "Resolution")."""
    return math.sqrt(noise_density_g ** 2 * NOISE_BANDWIDTH_FACTOR * bandwidth_hz + lsb_g * lsb_g / 12.0)


# --- LPF2: the one description of the chip's second low-pass (the chip model and the estimators) ----
#
# LPF2 (CTRL1_XL LPF2_XL_EN, cut-off ODR / divisor, HPCF_XL) is modelled as a first-order digital
# low-pass y[k] = beta y[k-1] + (1 - beta) x[k] with beta = exp(-2 pi / divisor), run on the LPF1
# output (white noise at eq. 13 with BW = ODR/2). ST's settling table is ~4.7 time constants of
# exactly this filter. Its noise variance factor is (1 - beta)/(1 + beta) = a/(2 - a): 0.304 at
# ODR/10, not the 2/divisor = 0.2 that eq. 13 with BW = ODR/divisor would give (the single-pole
# 1.6 factor is already in the LPF1 figure). `sample_noise_rms_g` is what a sample then carries.

def lpf2_pole(divisor: int) -> float:
    """beta of LPF2 at cut-off ODR/divisor (0 = off: no filter, beta 0)."""
    if not divisor:
        return 0.0
    if divisor < 1:
        raise ValueError(f"LPF2 divisor must be >= 1 or 0 (off), not {divisor}")
    return math.exp(-2.0 * math.pi / divisor)


def lpf2_variance_factor(divisor: int) -> float:
    """Per-sample white-noise variance after LPF2 over before: a/(2 - a), a = 1 - beta (1 when off)."""
    beta = lpf2_pole(divisor)
    return (1.0 - beta) / (1.0 + beta)


def lpf2_filter(x: np.ndarray, y_prev: np.ndarray | float, divisor: int) -> np.ndarray:
    """LPF2 along axis 0 from state ``y_prev`` (the input unchanged when off)."""
    x = np.asarray(x, dtype=float)
    if not divisor:
        return x.copy()
    return lowpass(x, 1.0 - lpf2_pole(divisor), y_prev)


def sample_noise_rms_g(noise_density_g: float, odr_hz: float, lpf2_divisor: int = 0,
                       lsb_g: float = 0.0) -> float:
    """Per-sample RMS noise the chip delivers: eq. 13 at the LPF1 bandwidth ODR/2, through LPF2 when
    on (`lpf2_variance_factor`), plus the LSB rounding (LSB / sqrt(12)) in quadrature."""
    white = noise_density_g ** 2 * NOISE_BANDWIDTH_FACTOR * odr_hz / 2.0
    return math.sqrt(white * lpf2_variance_factor(lpf2_divisor) + lsb_g * lsb_g / 12.0)


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Eq. 10: mean over the last n samples along axis 0 (expanding mean for the first n - 1).

    Stateless reference form; `StaticTilt` keeps the window across batches with the same arithmetic.
    """
    x = np.asarray(x, dtype=float)
    c = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
    i = np.arange(1, x.shape[0] + 1)
    start = np.maximum(0, i - n)
    count = (i - start).reshape(-1, *([1] * (x.ndim - 1)))
    return (c[i] - c[start]) / count


def lowpass_alpha(cutoff_hz: float, odr_hz: float) -> float:
    """Gain a of y[k] = y[k-1] + a (x[k] - y[k-1]) for a -3 dB cut-off cutoff_hz (impulse invariance).

    0 (filter off) returns 1: the output is the input.
    """
    if cutoff_hz <= 0.0:
        return 1.0
    return 1.0 - math.exp(-2.0 * math.pi * cutoff_hz / odr_hz)


def ar1_filter(u: np.ndarray, r: float, y0: np.ndarray | float) -> np.ndarray:
    """y[k] = r y[k-1] + u[k] along axis 0 with y[-1] = y0, vectorised (no Python loop per sample).

    Blocks of length L with r^L <= e^-30 are solved in closed form, y[k] = r^(k+1) (y0 + sum_j r^-(j+1)
    u[j]), all blocks at once; the block ends are then chained by the same recurrence with r^L, whose
    terms beyond the second fall below double precision. Used for the first-order low-pass.
    """
    u = np.asarray(u, dtype=float)
    y0 = np.broadcast_to(np.asarray(y0, dtype=float), u.shape[1:])
    n = u.shape[0]
    if n == 0:
        return u.copy()
    if r <= 0.0:
        return u.copy()
    lnr = -math.log(r)
    if lnr >= 30.0:  # r <= e^-30: r^2 is below double precision relative to 1
        y = u.copy()
        y[1:] += r * u[:-1]
        y[0] += r * y0
        return y
    block = max(1, math.ceil(30.0 / lnr)) if lnr > 0.0 else n
    if n <= block:
        k = np.arange(1, n + 1, dtype=float).reshape(-1, *([1] * (u.ndim - 1)))
        if lnr == 0.0:  # r == 1: a running sum
            return y0 + np.cumsum(u, axis=0)
        return np.exp(-lnr * k) * (y0 + np.cumsum(u * np.exp(lnr * k), axis=0))
    nb = -(-n // block)
    pad = nb * block - n
    up = np.concatenate([u, np.zeros((pad, *u.shape[1:]))]) if pad else u
    ub = up.reshape(nb, block, *u.shape[1:])
    k = np.arange(1, block + 1, dtype=float).reshape(1, block, *([1] * (u.ndim - 1)))
    local = np.exp(-lnr * k) * np.cumsum(ub * np.exp(lnr * k), axis=1)  # zero initial state
    ends = ar1_filter(local[:, -1], r ** block, y0)  # y at each block's last row
    prev = np.concatenate([y0[None], ends[:-1]])  # y just before each block
    y = local + np.exp(-lnr * k) * prev[:, None]
    return y.reshape(nb * block, *u.shape[1:])[:n]


def lowpass(x: np.ndarray, alpha: float, y_prev: np.ndarray | float) -> np.ndarray:
    """First-order low-pass y[k] = y[k-1] + alpha (x[k] - y[k-1]) along axis 0, from state y_prev."""
    x = np.asarray(x, dtype=float)
    if alpha >= 1.0:
        return x.copy()
    return ar1_filter(alpha * x, 1.0 - alpha, y_prev)


def _grid(n_avg: int) -> np.ndarray:
    """Frequency grid on [0, pi]: linear fine enough for the moving average's lobes (2 pi / n wide),
    plus a log grid that resolves arbitrarily narrow low-pass peaks near 0."""
    lin = np.linspace(0.0, math.pi, max(1 << 15, 32 * n_avg) + 1)
    log = np.geomspace(1e-12, math.pi, 8192)
    return np.unique(np.concatenate([lin, log]))


def _lp_power(w: np.ndarray, alpha: float) -> np.ndarray:
    """|H(e^jw)|^2 of the first-order low-pass with gain alpha."""
    if alpha >= 1.0:
        return np.ones_like(w)
    r = 1.0 - alpha
    return alpha * alpha / (1.0 - 2.0 * r * np.cos(w) + r * r)


def variance_reduction(n_avg: int, alpha: float, lpf2_divisor: int = 0) -> float:
    """Output/input noise variance of the moving average (n) and low-pass (alpha) for the sensor's noise.

    With LPF2 off the samples' noise is white (the chip's ODR/2 bandwidth folds into the Nyquist band)
    and the factor is sum(h^2) of the digital filters: 1/n for the average alone (eq. 10), alpha/(2 -
    alpha) for the low-pass alone. With LPF2 on, the samples' noise is that white noise through LPF2
    itself (`lpf2_pole`: the filter the chip model runs), so it is correlated and averaging reduces it
    less. Computed as the ratio of integrals of the power spectra over [0, pi]; the input is the
    per-sample noise `sample_noise_rms_g` (after LPF2).
    """
    if n_avg == 1 and alpha >= 1.0:
        return 1.0
    w = _grid(n_avg)
    half = w / (2.0 * math.pi)
    ma = (np.sinc(n_avg * half) / np.sinc(half)) ** 2
    dig = ma * _lp_power(w, alpha)
    if not lpf2_divisor:
        return float(np.trapezoid(dig, w) / math.pi)
    src = _lp_power(w, 1.0 - lpf2_pole(lpf2_divisor))
    return float(np.trapezoid(src * dig, w) / np.trapezoid(src, w))


def settle_samples(n_avg: int, alpha: float, residual: float = 1e-3) -> int:
    """Samples until a disturbed input no longer weighs in the output: the averaging window plus the
    low-pass's decay to ``residual`` of its weight (ln(1/residual) time constants)."""
    extra = 0
    if alpha < 1.0:
        extra = math.ceil(math.log(residual) / math.log(1.0 - alpha))
    return n_avg + extra
