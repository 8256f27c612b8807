"""Calibration bounds over drawn devices, not one seed (issue 15).

Devices: ``ErrorModel.typical("iis2iclx", seed)``, every AN5551 Table 2 / §4 term drawn from the data
file. The population (200 devices) runs each procedure on the device model's own still means
(`calibration_population`, path "direct": cheap); a few devices run through the register-level
emulator and the real driver and must agree with it; the runtime fit runs through the driver on 12
devices (benchmarks/calibration.py runs 100 devices through the driver for every procedure).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.budget import BudgetSettings, compute_budget
from gatewayd.calibration.runtime2d import (
    cross_axis_max,
    unobservable_rotation_bound_deg,
    unobservable_rotation_typical_deg,
)
from gatewayd.emulator.errors import SPECS
from tests import calibration_population as pop

SEEDS = range(2000, 2200)


@pytest.fixture(scope="module")
def population() -> dict[str, np.ndarray]:
    cols: dict[str, list[float]] = {}
    for seed in SEEDS:
        m = pop.device(seed)
        base = pop.tumble_calibration(m, "direct", seed)
        tumbled = pop.stage_for(base)
        two = pop.temperature_fit(m, ["0", "90"], "direct", seed)
        for name, v in (
            ("tumble", pop.worst_error_deg(m, tumbled, [25.0])),
            ("uncompensated", pop.worst_error_deg(m, tumbled)),
            ("two_pose", pop.worst_error_deg(m, pop.stage_for(pop.with_tempcos(base, two)))),
        ):
            cols.setdefault(name, []).append(v)
    return {k: np.asarray(v) for k, v in cols.items()}


def test_tumble_bound_at_the_95th_percentile_with_nonlinearity(population: dict[str, np.ndarray]) -> None:
    # the tumble removes offset, sensitivity and the full cross-axis matrix; nonlinearity (0.1 % FS
    # at 2 g: a cubic the 4 poses see as sensitivity) stays: ~0.005-0.01 deg
    s = pop.Stats.of(population["tumble"])
    assert s.p95 <= 0.02, s
    assert s.median > 0.001  # the nonlinearity is in the devices: not a trivially perfect model


def test_two_pose_temperature_fit_bound_with_sensitivity_tempco(population: dict[str, np.ndarray]) -> None:
    s = pop.Stats.of(population["two_pose"])
    assert s.p95 <= 0.05, s
    # and it is needed: uncompensated over -40..105 degC the population's 95th is well above
    assert pop.Stats.of(population["uncompensated"]).p95 > 0.15


def test_no_compensation_makes_a_device_worse(population: dict[str, np.ndarray]) -> None:
    # the 2-pose fit on every drawn device (sensitivity tempco 0.01 %/degC 1 sigma): the worst error over
    # turn x temperature is at most the uncompensated one (2e-4 deg: the noise of the means through
    # the fit); one pose is refused (below), since taking its slopes as offset drift made 5 of these
    # 200 devices worse
    two, unc = population["two_pose"], population["uncompensated"]
    worse = np.flatnonzero(two > unc + 2e-4)
    assert worse.size == 0, [(SEEDS[i], two[i], unc[i]) for i in worse]
    m = pop.device(SEEDS[0])
    with pytest.raises(ValueError, match="need 2 poses 90 deg apart"):
        pop.temperature_fit(m, ["0"], "direct", SEEDS[0])


def test_direct_procedures_agree_with_the_driver() -> None:
    # the population's shortcut (the model's own means) against the real driver on the emulator: the
    # difference is the chip's quantisation and noise, ~0.001 deg
    for seed in (2000, 2001, 2002):
        m = pop.device(seed)
        got = {}
        for path in ("direct", "driver"):
            base = pop.tumble_calibration(m, path, seed)
            two = pop.temperature_fit(m, ["0", "90"], path, seed)
            got[path] = (pop.worst_error_deg(m, pop.stage_for(base), [25.0]),
                         pop.worst_error_deg(m, pop.stage_for(pop.with_tempcos(base, two))))
        np.testing.assert_allclose(got["direct"], got["driver"], atol=0.003)


def test_runtime_2axis_states_a_bound_that_holds_on_every_drawn_device() -> None:
    bound = unobservable_rotation_bound_deg(cross_axis_max(pop.CHIP))
    assert bound == pytest.approx(math.degrees(math.atan(0.03)) + 0.03)  # the data file's max: 3 %
    errs, zeroed = [], []
    for seed in range(3000, 3012):
        m = pop.device(seed)
        st = pop.runtime_calibration(m, seed)
        rec = st.record
        assert rec is not None and rec.method == "runtime2d"
        # the record and the status say what the fit cannot see, with the bound, and propose a zero-set
        assert rec.notes["unobservable_deg"] == pytest.approx(bound, abs=1e-3)
        assert "zero-set" in rec.notes["unobservable"] and "zero-set" in st.status()["message"]
        errs.append(pop.worst_error_deg(m, st, [25.0]))
        zeroed.append(pop.worst_error_deg(m, st, [25.0], zero_at_deg=0.0))
        # the frame rotation left is y seeing x (triangular frame): the error is about atan(c_yx)
        c_yx = m.accel.cross_axis[1][0]
        assert errs[-1] == pytest.approx(abs(math.degrees(math.atan(c_yx))), abs=0.03)
    assert max(errs) <= bound
    assert max(zeroed) <= 0.05  # a zero-set at a known angle removes the rotation


def test_budget_states_the_same_runtime_number() -> None:
    b = compute_budget("iis2iclx", BudgetSettings(calibrated="runtime", samples=100))
    rt = b.combined["runtime"]
    typical = unobservable_rotation_typical_deg(SPECS[pop.CHIP]["accel.cross_axis"].value)
    assert rt["unobservable_deg"] == pytest.approx(typical, rel=1e-4)
    assert rt["unobservable_bound_deg"] == pytest.approx(unobservable_rotation_bound_deg(
        cross_axis_max(pop.CHIP)), rel=1e-4)
    assert b.row("cross_axis").tilt_deg == pytest.approx(typical, rel=0.01)  # the row runtime keeps


def test_ism330dhcx_6_position_tumble_over_drawn_devices() -> None:
    # the 6-axis part: 6 positions fit offset, sensitivity and the full cross-axis matrix; what stays
    # is nonlinearity (0.1 % FS class) and the means' noise. Worst over 500 random orientations per
    # device, 200 devices on the model's own means, 3 through the driver (which must agree).
    chip = "ism330dhcx"
    errs, unc = [], []
    for seed in SEEDS:
        m = pop.device(seed, chip=chip)
        fit = pop.tumble_calibration(m, "direct", seed)
        errs.append(pop.worst_tilt_error_3d_deg(m, pop.stage_for(fit, chip)))
        unc.append(pop.worst_tilt_error_3d_deg(m, None))
    s = pop.Stats.of(errs)
    assert s.p95 <= 0.02, s
    assert pop.Stats.of(unc).median > 0.5  # the devices carry their errors: the tumble is needed
    for seed in (2000, 2001, 2002):
        m = pop.device(seed, chip=chip)
        drv = pop.worst_tilt_error_3d_deg(m, pop.stage_for(pop.tumble_calibration(m, "driver", seed), chip))
        assert drv == pytest.approx(errs[seed - SEEDS.start], abs=0.005)


FULL_TURN = np.arange(0.0, 360.0, 15.0)
HALF_TURN = np.arange(0.0, 181.0, 15.0)  # x >= 0 only: its sensitivity drift cannot be seen


@pytest.mark.parametrize("turn", ["full", "half"])
def test_runtime_learnt_tempcos_make_no_device_worse(turn: str) -> None:
    """Runtime turns at -40, 25 and 105 degC on 100 drawn devices (sensitivity tempco 0.01 %/degC 1 sigma):
    the learnt drift never makes the error over turn x temperature worse than the same fit without
    it (2e-4 deg: the window means' noise through the fit). A full turn at each temperature learns
    offset and sensitivity drift (and with a zero-set at a known angle meets 0.05 deg at the 95th
    percentile over -40..105 degC); half turns see x at one sign only, so its sensitivity drift is left
    out and said so, and where that leaves the points off one ellipse the result is refused."""
    stops = FULL_TURN if turn == "full" else HALF_TURN
    comp, unc, zeroed, refused = [], [], [], 0
    for seed in range(6000, 6100):
        m = pop.device(seed)
        fit = pop.runtime_fit_direct(m, seed, [(t, stops) for t in (-40.0, 25.0, 105.0)])
        if turn == "half":  # x drift left out and said so, or no bin's half turn was enough to fit
            assert fit.sensitivity_tempco_per_c[0] == 0.0
            assert ("x sensitivity drift not learnt" in fit.reason or "turn of their own" in fit.reason
                    or not any(fit.bias_tempco_g_per_c)), fit.reason
        if not fit.usable:
            assert fit.quality == "POOR" and "not lie on one ellipse" in fit.reason, fit.reason
            refused += 1
            continue
        with_tc, without = pop.stage_for(pop.accel_of(fit)), pop.stage_for(pop.accel_of(fit, tempcos=False))
        for zero in (None, 0.0):
            c = pop.worst_error_deg(m, with_tc, zero_at_deg=zero)
            u = pop.worst_error_deg(m, without, zero_at_deg=zero)
            assert c <= u + 2e-4, (seed, zero, c, u)
        comp.append(pop.worst_error_deg(m, with_tc))
        unc.append(pop.worst_error_deg(m, without))
        zeroed.append(pop.worst_error_deg(m, with_tc, zero_at_deg=0.0))
    if turn == "full":
        assert refused == 0 and len(comp) == 100
        assert pop.Stats.of(zeroed).p95 <= 0.05, pop.Stats.of(zeroed)
        assert pop.Stats.of(unc).median - pop.Stats.of(comp).median > 0.1  # the drift is learnt
    else:
        assert refused > 0  # a device with x sensitivity drift is refused, not half-compensated


def test_runtime_learnt_tempcos_through_the_driver_agree() -> None:
    # the stage on the real driver (3 turns at -40/25/105 degC in its stream) against the direct fit
    for seed in (6000, 6001):
        m = pop.device(seed)
        st = pop.runtime_calibration(m, seed, temps=(-40.0, 25.0, 105.0))
        assert st.record is not None and any(st.record.accel.sensitivity_tempco_per_c)
        fit = pop.runtime_fit_direct(m, seed, [(t, FULL_TURN) for t in (-40.0, 25.0, 105.0)])
        direct = pop.stage_for(pop.accel_of(fit))
        assert pop.worst_error_deg(m, st, zero_at_deg=0.0) == pytest.approx(
            pop.worst_error_deg(m, direct, zero_at_deg=0.0), abs=0.005)


def test_the_configured_accuracy_decides_the_proposal_in_the_fit_and_the_budget() -> None:
    # one number, [calibration.runtime] accuracy_deg: the fit and `gatewayd budget` propose the
    # reference exactly when the stated bound (1.75 deg) exceeds it
    bound = unobservable_rotation_bound_deg(cross_axis_max(pop.CHIP))
    full = np.arange(0.0, 360.0, 15.0)
    m = pop.device(2000)
    for accuracy, needed in ((0.05, True), (2.0, False)):
        fit = pop.runtime_fit_direct(m, 2000, [(25.0, full)], accuracy_deg=accuracy)
        assert fit.usable and fit.unobservable_deg == pytest.approx(bound)
        assert ("calibration_reference" in fit.reason) is needed, fit.reason
        rt = compute_budget("iis2iclx", BudgetSettings(calibrated="runtime", samples=50,
                                                        accuracy_deg=accuracy)).combined["runtime"]
        assert rt["reference_needed"] is needed and rt["accuracy_deg"] == accuracy
        assert ("calibration_reference" in rt["unobservable"]) is needed
