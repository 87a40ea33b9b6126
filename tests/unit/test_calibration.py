"""The hardware-bias solver: recovery of simulated biases, refusals, invariances, predicted accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xrloc_core.calibration import (MAX_PREDICTED_PHASE_ERROR_DEG, MAX_PREDICTED_POSITION_ERROR_M, MIN_BLINKS,
                                    WARN_SHARE, BiasPrior, PointSamples, default_reference,
                                    samples_from_measurements, solve_calibration)
from xrloc_core.errors import CalibrationError
from xrloc_core.geometry import paper_setup
from xrloc_core.measurement import Measurement
from xrloc_core.model import HardwareBias, ranges, wrap_pi
from xrloc_core.sim.bias import (BIAS_BETA_RANGE_DEG_MM, BIAS_GAMMA_RANGE, random_bias)
from xrloc_core.sim.blinks import Impairments, simulate_blinks

SETUP = paper_setup()
THREE = [(0.7, 1.0), (2.3, 1.4), (1.4, 2.6)]
FIVE = THREE + [(1.6, 0.7), (0.5, 2.2)]
THREE_WIDE = [(1.5, 0.6), (0.6, 1.8), (2.4, 2.9)]


def simulate_points(bias: HardwareBias, points, rng: np.random.Generator, blinks: int = 300,
                    noise_scale: float = 1.0, setup=SETUP, impair: Impairments = Impairments()):
    out = []
    for k, (x, y) in enumerate(points):
        toa, ph = simulate_blinks(setup, np.tile([x, y], (blinks, 1)), rng, bias=bias,
                                  noise_scale=noise_scale, impair=impair)
        out.append(PointSamples(f"p{k}", np.array([x, y, setup.room.tag_z]), toa, ph))
    return out


def room_grid(setup=SETUP, step=0.1):
    xs = np.arange(setup.room.min[0] + 0.2, setup.room.max[0] - 0.2 + 1e-9, step)
    ys = np.arange(0.5, setup.room.max[1] - 0.2 + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, setup.room.tag_z)])


def field_error_deg(true: HardwareBias, est: HardwareBias, ref: int, setup=SETUP) -> float:
    """RMS over the room of the error of each receiver's phase bias relative to the reference:
    what the filter's PDoA prediction gets wrong."""
    d = ranges(room_grid(setup), setup.array.antennas)
    tb, eb = true.phase_bias(d), est.phase_bias(d)
    err = wrap_pi((tb - tb[:, [ref]]) - (eb - eb[:, [ref]]))
    return math.degrees(math.sqrt(float(np.mean(err ** 2))))


@pytest.mark.parametrize("points,limit_deg", [(THREE, 3.0), (THREE_WIDE, 3.0), (FIVE, 1.5)],
                         ids=["three", "three-wide", "five"])
def test_recovers_the_bias_the_filter_needs(points, limit_deg):
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        bias = random_bias(SETUP.array.n, rng)
        cal = solve_calibration(SETUP, simulate_points(bias, points, rng, blinks=100))
        ref = cal.reference
        # Without calibration the phase bias is tens to hundreds of degrees: PDoA would be useless.
        assert field_error_deg(bias, HardwareBias.identity(SETUP.array.n), ref) > 40.0
        assert field_error_deg(bias, cal.bias, ref) < limit_deg, f"seed {seed}"
        true_delta = bias.delta - bias.delta[ref]
        assert np.max(np.abs(cal.bias.delta - true_delta)) < 30e-12  # 9 mm: far below the TDoA noise
        assert cal.bias.alpha[ref] == 0.0 and cal.bias.delta[ref] == 0.0


def test_noise_free_five_points_recover_the_bias_exactly():
    rng = np.random.default_rng(17)
    bias = random_bias(SETUP.array.n, rng)
    cal = solve_calibration(SETUP, simulate_points(bias, FIVE, rng, blinks=MIN_BLINKS, noise_scale=0.0),
                            survey_sigma_m=0.0)
    assert field_error_deg(bias, cal.bias, cal.reference) < 1e-6
    ref = cal.reference
    np.testing.assert_allclose(cal.bias.gamma, bias.gamma, atol=1e-6)
    np.testing.assert_allclose(cal.bias.beta, bias.beta, rtol=1e-6)
    np.testing.assert_allclose(wrap_pi(cal.bias.alpha - (bias.alpha - bias.alpha[ref])), 0.0, atol=1e-6)
    np.testing.assert_allclose(cal.bias.delta, bias.delta - bias.delta[ref], atol=1e-15)


def test_five_points_do_at_least_as_well_as_three_over_seeds():
    err3, err5 = [], []
    for seed in range(4):
        rng = np.random.default_rng(200 + seed)
        bias = random_bias(SETUP.array.n, rng)
        for pts, errs in ((THREE, err3), (FIVE, err5)):
            cal = solve_calibration(SETUP, simulate_points(bias, pts, rng))
            errs.append(field_error_deg(bias, cal.bias, cal.reference))
    assert np.mean(err5) <= np.mean(err3)


def test_any_reference_receiver_works_and_is_pinned_to_zero():
    rng = np.random.default_rng(7)
    bias = random_bias(SETUP.array.n, rng)
    samples = simulate_points(bias, FIVE, rng)
    assert default_reference(SETUP.array) in (2, 3)  # the middle of a 6-element line
    for ref in (0, 5):
        cal = solve_calibration(SETUP, samples, reference=ref)
        assert cal.reference == ref
        assert cal.bias.alpha[ref] == 0.0 and cal.bias.delta[ref] == 0.0
        assert field_error_deg(bias, cal.bias, ref) < 1.5


def test_biases_at_the_edges_of_the_hardware_ranges_are_recovered():
    n = SETUP.array.n
    rng = np.random.default_rng(3)
    # Alternate the released code's extreme fits: strong low-exponent and weak linear receivers.
    beta = np.array([1.0, 0.09, 1.0, 0.09, 0.5, 0.12])
    gamma = np.array([0.74, 1.0, 0.74, 1.0, 0.80, 0.98])
    bias = HardwareBias.from_deg_mm(rng.uniform(-180, 180, n), beta, gamma, rng.normal(0, 1e-9, n))
    cal = solve_calibration(SETUP, simulate_points(bias, FIVE, rng))
    assert field_error_deg(bias, cal.bias, cal.reference) < 2.0


def test_predicted_accuracy_tracks_the_noise_and_is_not_overconfident():
    actual, predicted = [], []
    for seed in range(3):
        rng = np.random.default_rng(300 + seed)
        bias = random_bias(SETUP.array.n, rng)
        quiet = solve_calibration(SETUP, simulate_points(bias, FIVE, rng, blinks=400))
        noisy = solve_calibration(SETUP, simulate_points(bias, FIVE, rng, blinks=25, noise_scale=3.0))
        assert noisy.predicted_phase_error_rad > 2.0 * quiet.predicted_phase_error_rad
        assert noisy.predicted_position_error_m > quiet.predicted_position_error_m
        for cal in (quiet, noisy):
            actual.append(field_error_deg(bias, cal.bias, cal.reference))
            predicted.append(math.degrees(cal.predicted_phase_error_rad))
    assert np.all(np.array(actual) < 2.5 * np.array(predicted))


def test_five_points_report_residuals_at_the_noise_level_and_flag_a_mis_surveyed_point():
    rng = np.random.default_rng(11)
    bias = random_bias(SETUP.array.n, rng)
    samples = simulate_points(bias, FIVE, rng)
    good = solve_calibration(SETUP, samples)
    assert not any("residual" in w for w in good.warnings)
    assert np.all(good.phase_rms_rad < math.radians(2.0))
    assert len(good.points) == 5 and good.points[0].n_blinks == 300
    spread = np.array([p.phase_spread_rad for p in good.points])
    # One blink's relative phase has the pair noise: 5 deg.
    assert np.nanmedian(np.degrees(spread)) == pytest.approx(5.0, rel=0.15)
    moved = list(samples)
    s = moved[3]
    moved[3] = PointSamples(s.name, s.position + np.array([0.03, 0.0, 0.0]), s.toa, s.phase)
    bad = solve_calibration(SETUP, moved)
    flagged = [w for w in bad.warnings if "residual" in w]
    assert flagged and all("standard errors" in w for w in flagged)
    assert max(np.max(np.abs(np.nan_to_num(p.phase_residual_rad))) for p in bad.points) > math.radians(5.0)


def test_three_points_warn_that_residuals_cannot_check_them():
    rng = np.random.default_rng(5)
    cal = solve_calibration(SETUP, simulate_points(random_bias(6, rng), THREE, rng))
    assert any("exactly" in w for w in cal.warnings)


def test_occasional_nlos_blinks_at_the_points_do_not_spoil_the_fit():
    rng = np.random.default_rng(13)
    bias = random_bias(SETUP.array.n, rng)
    samples = simulate_points(bias, FIVE, rng, impair=Impairments(nlos_prob=0.05, miss_prob=0.02))
    # Receiver 1 is partly obstructed: a tenth of its blinks arrive 0.3 m late with a random phase.
    for k, s in enumerate(samples):
        late = rng.random(s.n_blinks) < 0.1
        toa, phase = s.toa.copy(), s.phase.copy()
        toa[late, 1] += 0.3 / 299_792_458.0
        phase[late, 1] = rng.uniform(-math.pi, math.pi, late.sum())
        samples[k] = PointSamples(s.name, s.position, toa, phase)
    cal = solve_calibration(SETUP, samples)
    ref = cal.reference
    assert field_error_deg(bias, cal.bias, ref) < 1.5
    assert np.max(np.abs(cal.bias.delta - (bias.delta - bias.delta[ref]))) < 30e-12


def test_a_receiver_missing_at_one_point_is_tolerated():
    rng = np.random.default_rng(9)
    bias = random_bias(SETUP.array.n, rng)
    samples = simulate_points(bias, FIVE, rng)
    s = samples[1]
    phase = s.phase.copy()
    phase[:, 4] = np.nan
    samples[1] = PointSamples(s.name, s.position, s.toa, phase)
    cal = solve_calibration(SETUP, samples)
    assert math.isnan(cal.points[1].phase_residual_rad[4])
    assert field_error_deg(bias, cal.bias, cal.reference) < 2.0


# -- refusals --------------------------------------------------------------------------------------

def _samples(points, blinks=60, seed=0):
    rng = np.random.default_rng(seed)
    return simulate_points(random_bias(SETUP.array.n, rng), points, rng, blinks=blinks)


CIRCLE = [(1.5 + 1.8 * math.cos(a), 1.8 * math.sin(a)) for a in (0.6, 1.4, 2.3)]
"""Three points on one circle around the array centre: beta and gamma cannot be separated."""
CLOSE = [(0.7, 1.0), (0.8, 1.1), (1.4, 2.6)]
"""Two of three points 14 cm apart: effectively two points."""
ISSUE = [(2.5, 1.0), (0.9, math.sqrt(1.56 ** 2 - 0.36)), (1.5, 2.5)]
"""1.41, 1.56 and 2.50 m from the array centre: the old distance-level rule refused these."""
TWO_LEVELS = [(1.5, 0.8), (1.5, 2.5), (0.6, 2.2)]


@pytest.mark.parametrize("points,blinks,match", [
    (THREE[:2], 60, "at least 3 surveyed points"),
    ([(0.7, 1.0), (2.3, 1.4), (3.6, 2.6)], 60, "outside the room"),
    ([(0.7, 1.0), (0.7, 1.004), (1.4, 2.6)], 60, "entered twice"),
    (THREE, MIN_BLINKS - 1, "record longer"),
])
def test_unusable_input_is_refused_with_advice(points, blinks, match):
    with pytest.raises(CalibrationError, match=match):
        solve_calibration(SETUP, _samples(points, blinks))


@pytest.mark.parametrize("points,advice", [(CIRCLE, "similar distances"), (CLOSE, "apart")], ids=["circle", "close"])
def test_a_poor_calibration_is_refused_from_its_posterior_with_the_geometric_advice(points, advice):
    for seed in range(3):
        with pytest.raises(CalibrationError, match=rf"predicted phase-bias error (\d+\.\d) deg.*{advice}") as exc:
            solve_calibration(SETUP, _samples(points, 300, seed))
        assert float(exc.value.args[0].split("phase-bias error ")[1].split(" ")[0]) > MAX_PREDICTED_PHASE_ERROR_DEG


@pytest.mark.parametrize("points", [ISSUE, TWO_LEVELS], ids=["issue", "two-levels"])
def test_points_the_old_geometric_rules_refused_calibrate_well_and_warn(points):
    for seed in range(4):
        rng = np.random.default_rng(300 + seed)
        bias = random_bias(SETUP.array.n, rng)
        cal = solve_calibration(SETUP, simulate_points(bias, points, rng, blinks=300))
        assert field_error_deg(bias, cal.bias, cal.reference) < 4.0
        assert math.degrees(cal.predicted_phase_error_rad) < MAX_PREDICTED_PHASE_ERROR_DEG
        # the rule of thumb stays as advice
        assert any("similar distances" in w for w in cal.warnings), cal.warnings


def test_marginal_quality_is_proceeded_with_and_warned_with_the_predicted_figure():
    # fewer blinks make the same points marginal: predicted above half the limit, below the limit
    seen = 0
    for seed in range(6):
        rng = np.random.default_rng(400 + seed)
        bias = random_bias(SETUP.array.n, rng)
        cal = solve_calibration(SETUP, simulate_points(bias, ISSUE, rng, blinks=300))
        ph = math.degrees(cal.predicted_phase_error_rad)
        marginal = [w for w in cal.warnings if "marginal" in w]
        assert bool(marginal) == (ph > WARN_SHARE * MAX_PREDICTED_PHASE_ERROR_DEG
                                  or cal.predicted_position_error_m > WARN_SHARE * MAX_PREDICTED_POSITION_ERROR_M)
        if marginal:
            assert f"{ph:.1f} deg" in marginal[0]
            seen += 1
    assert seen >= 1


def test_an_ambiguous_wrap_branch_is_refused():
    # three points fit every wrap branch of a receiver exactly and only the prior ranks them: with
    # a weak prior each branch is well determined locally, but several are about as likely, and the
    # solver must say so instead of picking one
    weak = BiasPrior(gamma_sigma=0.3, bias_2m_log_sigma=1.5)
    with pytest.raises(CalibrationError, match=r"two calibrations fit these points almost equally well "
                                               r"\(cost difference 0\.\d\d, limit 0\.5\): receiver \d"):
        solve_calibration(SETUP, _samples(THREE, 300), prior=weak)
    # five points tell the branches apart with the same weak prior
    cal = solve_calibration(SETUP, _samples(FIVE, 300), prior=weak)
    assert cal.predicted_phase_error_rad < math.radians(3)


def test_too_many_receivers_missing_at_a_point_is_refused():
    samples = _samples(THREE)
    s = samples[2]
    phase = s.phase.copy()
    phase[:, [0, 5]] = np.nan
    samples[2] = PointSamples(s.name, s.position, s.toa, phase)
    with pytest.raises(CalibrationError, match=r"'p2'.*\[0, 5\].*line of sight"):
        solve_calibration(SETUP, samples)


def test_a_receiver_missing_at_one_of_three_points_is_refused():
    samples = _samples(THREE)
    s = samples[0]
    toa = s.toa.copy()
    toa[:, 1] = np.nan
    samples[0] = PointSamples(s.name, s.position, toa, s.phase)
    with pytest.raises(CalibrationError, match="receiver 1 has usable blinks at only 2"):
        solve_calibration(SETUP, samples)


def test_reference_missing_is_refused():
    samples = _samples(THREE)
    s = samples[1]
    phase = s.phase.copy()
    phase[:, 2] = np.nan
    samples[1] = PointSamples(s.name, s.position, s.toa, phase)
    with pytest.raises(CalibrationError, match="reference receiver 2"):
        solve_calibration(SETUP, samples, reference=2)
    with pytest.raises(CalibrationError, match="does not exist"):
        solve_calibration(SETUP, samples, reference=6)


def test_wrong_receiver_count_and_shapes_are_refused():
    samples = _samples(THREE)
    s = samples[0]
    with pytest.raises(CalibrationError, match="same shape|shape"):
        PointSamples("x", s.position, s.toa, s.phase[:, :5])
    narrow = [PointSamples(p.name, p.position, p.toa[:, :5], p.phase[:, :5]) for p in samples]
    with pytest.raises(CalibrationError, match="the array has 6"):
        solve_calibration(SETUP, narrow)


def test_inconsistent_prior_is_rejected():
    with pytest.raises(ValueError):
        BiasPrior(gamma_bounds=(1.0, 0.7))


# -- measurements to solver input -----------------------------------------------------------------

def test_samples_from_measurements_groups_by_point_in_points_order():
    rng = np.random.default_rng(1)
    toa, ph = simulate_blinks(SETUP, np.tile([1.0, 1.0], (6, 1)), rng)
    labels = ["b", "a", None, "b", "a", "b"]
    ms = [Measurement("t", k, 0.01 * k, toa[k], ph[k], labels[k]) for k in range(6)]
    pts = {"a": (1.0, 1.0, 0.0), "b": (2.0, 2.0, 0.0), "c": (0.5, 2.0, 0.0)}
    out = samples_from_measurements(ms, pts)
    assert [s.name for s in out] == ["a", "b", "c"]
    assert [s.n_blinks for s in out] == [2, 3, 0]
    np.testing.assert_array_equal(out[0].phase, ph[[1, 4]])
    np.testing.assert_array_equal(out[1].toa, toa[[0, 3, 5]])
    np.testing.assert_array_equal(out[2].position, [0.5, 2.0, 0.0])
    flat = samples_from_measurements(ms, {"a": (1.0, 1.0), "b": (2.0, 2.0)}, tag_z=0.25)
    np.testing.assert_array_equal(flat[1].position, [2.0, 2.0, 0.25])
    with pytest.raises(CalibrationError, match="not among the surveyed points"):
        samples_from_measurements(ms, {"a": (1.0, 1.0, 0.0)})


# -- invariances (hypothesis, few examples: each solve is a fraction of a second) -----------------

_BASE_RNG = np.random.default_rng(42)
_BASE_BIAS = random_bias(SETUP.array.n, _BASE_RNG)
_BASE = simulate_points(_BASE_BIAS, FIVE[:4], _BASE_RNG, blinks=80)
_BASE_CAL = solve_calibration(SETUP, _BASE, created_utc="2026-01-01T00:00:00Z")
_SETTINGS = settings(max_examples=4, deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow])


def _same_fit(a, b, atol=1e-6):
    np.testing.assert_allclose(wrap_pi(a.bias.alpha - b.bias.alpha), 0.0, atol=atol)
    np.testing.assert_allclose(a.bias.beta, b.bias.beta, rtol=1e-5, atol=atol)
    np.testing.assert_allclose(a.bias.gamma, b.bias.gamma, atol=atol)
    np.testing.assert_allclose(a.bias.delta, b.bias.delta, atol=1e-15)


@_SETTINGS
@given(st.permutations(range(len(_BASE))))
def test_permuting_points_leaves_the_fit_unchanged(order):
    cal = solve_calibration(SETUP, [_BASE[k] for k in order])
    _same_fit(cal, _BASE_CAL)
    assert [p.name for p in cal.points] == [_BASE[k].name for k in order]


@_SETTINGS
@given(st.floats(-50.0, 50.0), st.lists(st.integers(-3, 3), min_size=6, max_size=6),
       st.floats(-1e-3, 1e-3))
def test_common_phase_and_time_shifts_and_wraps_leave_the_fit_unchanged(shift, wraps, t_shift):
    turns = 2 * math.pi * np.array(wraps, dtype=float)
    moved = [PointSamples(s.name, s.position, s.toa + t_shift, s.phase + shift + turns) for s in _BASE]
    _same_fit(solve_calibration(SETUP, moved), _BASE_CAL, atol=1e-5)


@_SETTINGS
@given(st.integers(1, 3), st.integers(0, 10_000))
def test_adding_blinks_changes_the_fit_only_within_its_uncertainty(copies, seed):
    # More blinks of the same points: an exact copy leaves every circular mean unchanged and only
    # shrinks the standard errors, so the bias field may move only well inside the predicted error.
    grown = [PointSamples(s.name, s.position, np.vstack([s.toa] * (copies + 1)),
                          np.vstack([s.phase] * (copies + 1))) for s in _BASE]
    cal = solve_calibration(SETUP, grown)
    moved = field_error_deg(cal.bias, _BASE_CAL.bias, _BASE_CAL.reference)
    assert moved < 0.5 * math.degrees(_BASE_CAL.predicted_phase_error_rad)
    # Blinks nobody heard (all NaN) carry nothing.
    rng = np.random.default_rng(seed)
    empty = np.full((int(rng.integers(1, 20)), SETUP.array.n), np.nan)
    padded = [PointSamples(s.name, s.position, np.vstack([s.toa, empty]), np.vstack([s.phase, empty]))
              for s in _BASE]
    _same_fit(solve_calibration(SETUP, padded), _BASE_CAL)


# -- the simulated hardware bias ----------------------------------------------------------------------

def test_random_bias_has_the_hardware_magnitudes_and_is_seeded():
    a = random_bias(6, np.random.default_rng(5))
    b = random_bias(6, np.random.default_rng(5))
    np.testing.assert_array_equal(a.beta, b.beta)
    many = [random_bias(6, np.random.default_rng(s)) for s in range(50)]
    alpha, beta, gamma, delta = (np.concatenate(v) for v in zip(*(m.to_deg_mm() for m in many)))
    assert np.all((beta >= BIAS_BETA_RANGE_DEG_MM[0] - 1e-12) & (beta <= BIAS_BETA_RANGE_DEG_MM[1] + 1e-12))
    assert np.all((gamma >= BIAS_GAMMA_RANGE[0]) & (gamma <= BIAS_GAMMA_RANGE[1]))
    at_2m = beta * 2000.0 ** gamma
    assert 100.0 < np.median(at_2m) < 400.0 and np.min(at_2m) > 90.0  # hundreds of degrees
    assert np.std(gamma) > 0.05 and np.std(alpha) > 60.0  # receivers differ
    assert 0.5e-9 < np.std(delta) < 2e-9
    with pytest.raises(ValueError):
        random_bias(0, np.random.default_rng(0))


def main(seeds: int = 20) -> None:
    """Solver figures for docs/calibration.md: ``python -m tests.unit.test_calibration [SEEDS]``."""
    import sys
    import time

    seeds = int(sys.argv[1]) if len(sys.argv) > 1 else seeds
    print(f"{seeds} random biases per layout, 300 blinks per point, field error = RMS over the room")
    for name, pts in (("three", THREE), ("three-wide", THREE_WIDE), ("five", FIVE)):
        act, pred, pos, unc, dts = [], [], [], [], []
        for seed in range(seeds):
            rng = np.random.default_rng(5000 + seed)
            bias = random_bias(SETUP.array.n, rng)
            smp = simulate_points(bias, pts, rng, blinks=300)
            t = time.perf_counter()
            cal = solve_calibration(SETUP, smp)
            dts.append(time.perf_counter() - t)
            act.append(field_error_deg(bias, cal.bias, cal.reference))
            pred.append(math.degrees(cal.predicted_phase_error_rad))
            pos.append(cal.predicted_position_error_m * 100)
            unc.append(field_error_deg(bias, HardwareBias.identity(SETUP.array.n), cal.reference))
        print(f"{name:<10} uncalibrated {np.median(unc):5.1f} deg | actual median {np.median(act):.2f} "
              f"max {np.max(act):.2f} deg | predicted {np.median(pred):.2f} deg, {np.median(pos):.2f} cm | "
              f"solve {np.median(dts) * 1e3:.0f} ms")


if __name__ == "__main__":
    main()
