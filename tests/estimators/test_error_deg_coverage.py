"""error_deg is honest: its 1-sigma band holds 68 % of the static estimator's errors (issue 15).

The chip model (register level, real driver) runs LPF2 as `an5551.lpf2_filter` describes it, and the
estimator predicts its per-sample noise from the same description (`an5551.sample_noise_rms_g`), so
with LPF2 on the prediction is no longer 23 % low (the old 2/divisor factor: coverage ~58 %).
The device is noise-only (`ErrorModel.ideal`), so the true angle is the pose's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.emulator.errors import ErrorModel
from gatewayd.emulator.scenarios import FixedPose
from gatewayd.estimators import an5551
from gatewayd.estimators.settings import EstimatorSettings
from gatewayd.estimators.static import StaticTilt
from tests.calibration_rig import rig

ONE_SIGMA = math.erf(1.0 / math.sqrt(2.0))  # 0.6827


def test_lpf2_variance_factor_is_the_filters() -> None:
    # a / (2 - a) with a = 1 - exp(-2 pi / 10): 0.304 at ODR/10 (the figure), not 2/10
    assert an5551.lpf2_variance_factor(10) == pytest.approx(0.304, abs=0.001)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400_000, 1))
    y = an5551.lpf2_filter(x, 0.0, 10)
    # 400k samples with a ~2-sample correlation: the variance is known to ~0.3 %; 2 % is ~6 SE
    assert float(np.var(y[100:])) == pytest.approx(an5551.lpf2_variance_factor(10), rel=0.02)


def _coverage(chip: str, pose: FixedPose, angle: str, truth: float, lpf2: int, avg: int,
              seconds: float) -> tuple[float, int]:
    r = rig(pose, ErrorModel.ideal(chip), seed=21, odr_hz=52.0, lpf2_divisor=lpf2)
    est = StaticTilt(EstimatorSettings(average_samples=avg), r.info)
    r.read(2.0)  # past the start-up settling
    rows = [est.update(b) for b in r.read(seconds)]
    r.close()
    err = np.concatenate([getattr(x, angle) for x in rows]) - truth
    pred = np.concatenate([x.error_deg for x in rows])
    ok = np.concatenate([x.valid for x in rows])
    inside = np.abs(err[ok]) <= pred[ok]
    return float(inside.mean()), int(ok.sum())


@pytest.mark.parametrize(("lpf2", "avg"), [(10, 1), (10, 8), (0, 4)])
def test_static_error_deg_covers_one_sigma_2axis(lpf2: int, avg: int) -> None:
    # IIS2ICLX tilted 30 deg from flat: error_deg is the 1 sigma of its worst direction, the
    # inclination asin(Vxy) (Vxy = 0.5 g). 600 s at 52 Hz: ~31k rows, a few thousand independent:
    # the coverage is known to ~1 %; the bound 68 +- 5 % is the (the old 2/divisor: ~58 %).
    cov, n = _coverage("iis2iclx", FixedPose(30.0, 0.0), "inclination_deg", 30.0, lpf2, avg, 600.0)
    assert n > 25_000
    assert cov == pytest.approx(ONE_SIGMA, abs=0.05), f"coverage {cov:.3f} (LPF2 ODR/{lpf2}, average {avg})"


@pytest.mark.parametrize(("lpf2", "avg"), [(10, 1), (20, 4)])
def test_static_error_deg_covers_one_sigma_3axis(lpf2: int, avg: int) -> None:
    # ISM330DHCX at pitch 20: pitch's error is error_deg (the direction error per angle)
    cov, n = _coverage("ism330dhcx", FixedPose(20.0, 10.0), "pitch_deg", 20.0, lpf2, avg, 600.0)
    assert n > 25_000
    assert cov == pytest.approx(ONE_SIGMA, abs=0.05), f"coverage {cov:.3f} (LPF2 ODR/{lpf2}, average {avg})"
