"""The robust TDoA + PDoA likelihood: hand-computed values, invariances, kernel vs naive."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.naive import exact_gaussian_loglik, naive_loglik
from xrloc_core.constants import C_M_S
from xrloc_core.geometry import paper_setup
from xrloc_core.kernels.likelihood import _sincos
from xrloc_core.likelihood import LikelihoodParams, log_likelihood, pack_measurement
from xrloc_core.model import TWO_PI, HardwareBias, expected_phase, expected_toa

SETUP = paper_setup((3.0, 3.0))
ANTS = SETUP.array.antennas
LAM = SETUP.array.wavelength_m


def blink(p, bias=None):
    """Noise-free TOA (N,) and phase (N,) of a tag at p = (x, y), with arbitrary common offsets."""
    q = np.array([[p[0], p[1], 0.0]])
    toa = expected_toa(q, ANTS, bias)[0] + 3.2e-4
    ph = expected_phase(q, ANTS, LAM, bias)[0] + 1.7
    return toa, (ph + math.pi) % TWO_PI - math.pi


def random_bias(rng, n=6):
    return HardwareBias.from_deg_mm(rng.uniform(-180, 180, n), rng.uniform(0.09, 1.0, n),
                                    rng.uniform(0.74, 1.0, n), rng.normal(0, 0.5e-9, n))


def test_zero_at_truth_and_hand_computed_tdoa_residual():
    p = (1.3, 2.1)
    toa, ph = blink(p)
    assert log_likelihood(SETUP, toa, ph, np.array([p]))[0] == pytest.approx(0.0, abs=1e-6)
    # only TOA, one receiver late by exactly one pair sigma (c * 150 ps = 4.497 cm of path):
    # the pairs with it have q = 1, the other 10 pairs 0 -> LL = -(5 * 1) / 6
    late = toa.copy()
    late[2] += SETUP.noise.sigma_tdoa_s
    ll = log_likelihood(SETUP, late, np.full(6, np.nan), np.array([p]))[0]
    assert ll == pytest.approx(-5.0 / 6.0, rel=1e-9)


def test_pair_form_equals_profiled_gaussian():
    rng = np.random.default_rng(4)
    p = (1.7, 1.4)
    toa, _ = blink(p)
    r = rng.normal(0, 0.01, 6)  # metres, small: no cap reached
    ll = log_likelihood(SETUP, toa + r / C_M_S, np.full(6, np.nan), np.array([p]),
                        params=LikelihoodParams(tdoa_cap_sigma=1e3))[0]
    assert ll == pytest.approx(exact_gaussian_loglik(r, SETUP.noise.sigma_toa_s * C_M_S), rel=1e-9)


def test_phase_wrap_and_common_offsets_do_not_matter():
    rng = np.random.default_rng(5)
    toa, ph = blink((0.8, 1.9))
    toa = toa + rng.normal(0, 1e-10, 6)
    ph = ph + rng.normal(0, 0.05, 6)
    pos = rng.uniform([0.2, 0.3], [2.8, 2.8], (50, 2))
    base = log_likelihood(SETUP, toa, ph, pos)
    turns = rng.integers(-5, 6, 6) * TWO_PI
    np.testing.assert_allclose(log_likelihood(SETUP, toa + 0.5, ph + turns + 2.5, pos), base,
                               rtol=1e-6, atol=1e-6)


def test_sincos_polynomial_matches_libm():
    x = np.linspace(-700.0, 700.0, 200_001)
    s = np.empty_like(x)
    c = np.empty_like(x)
    for k in range(0, len(x), 997):
        s[k], c[k] = _sincos(x[k])
    idx = np.arange(0, len(x), 997)
    assert np.max(np.abs(s[idx] - np.sin(x[idx]))) < 3e-7
    assert np.max(np.abs(c[idx] - np.cos(x[idx]))) < 3e-7


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_equals_naive_reference_on_the_same_draws(seed):
    rng = np.random.default_rng(seed)
    bias = random_bias(rng)
    truth = rng.uniform([0.3, 0.5], [2.7, 2.8])
    toa, ph = blink(truth, bias)
    toa = toa + rng.normal(0, 1e-10, 6)
    ph = ph + rng.normal(0, 0.06, 6)
    # any 3..6 receivers, TOA and phase missing independently
    for missing_t, missing_p in [((), ()), ((1,), ()), ((), (4,)), ((0, 5), (2,)), ((1, 2, 3), (0, 4, 5))]:
        t = toa.copy()
        p = ph.copy()
        t[list(missing_t)] = np.nan
        p[list(missing_p)] = np.nan
        near = truth + rng.normal(0, 0.05, (40, 2))
        far = rng.uniform([0.1, 0.1], [2.9, 2.9], (40, 2))
        pos = np.vstack([near, far])
        params = LikelihoodParams(pdoa_inflation=rng.uniform(1, 3))
        got = log_likelihood(SETUP, t, p, pos, bias, params)
        want = naive_loglik(SETUP, t, p, pos, bias, params)
        np.testing.assert_allclose(got, want, rtol=2e-6, atol=2e-5)


@pytest.mark.parametrize("seed", [3, 4])
def test_tight_cloud_bias_series_equals_naive(seed):
    # a converged cloud (all particles within a few cm) takes the kernel's one-reference series
    rng = np.random.default_rng(seed)
    bias = random_bias(rng)
    truth = rng.uniform([0.5, 0.6], [2.5, 2.8])
    toa, ph = blink(truth, bias)
    pos = truth + rng.normal(0, 0.005, (64, 2))
    np.testing.assert_allclose(log_likelihood(SETUP, toa, ph, pos, bias),
                               naive_loglik(SETUP, toa, ph, pos, bias), rtol=2e-6, atol=2e-5)


@pytest.mark.parametrize("n_rx", [3, 4, 5, 6])
def test_any_subset_of_receivers_peaks_at_the_truth(n_rx):
    rng = np.random.default_rng(10 + n_rx)
    bias = random_bias(rng)
    for _ in range(3):
        truth = rng.uniform([0.8, 1.0], [2.2, 2.2])
        toa, ph = blink(truth, bias)
        keep = rng.choice(6, n_rx, replace=False)
        drop = np.setdiff1d(np.arange(6), keep)
        toa[drop] = np.nan
        ph[drop] = np.nan
        g = np.linspace(-0.004, 0.004, 17)
        pos = truth + np.array([(a, b) for a in g for b in g])
        ll = log_likelihood(SETUP, toa, ph, pos, bias)
        best = pos[np.argmax(ll)]
        assert np.hypot(*(best - truth)) < 1e-3
        assert ll.max() == pytest.approx(0.0, abs=1e-6)


def test_outlier_influence_is_bounded():
    p = (1.5, 1.8)
    toa, ph = blink(p)
    pos = np.array([p])
    ll = []
    for excess_m in (0.3, 3.0, 300.0):
        t = toa.copy()
        t[3] += excess_m / C_M_S
        q = ph.copy()
        q[3] += 2.0  # phase far off
        ll.append(log_likelihood(SETUP, t, q, pos)[0])
    # beyond the cap every bad pair costs cap, so any larger error costs the same
    cap_cost = -2 * 5 * LikelihoodParams().tdoa_cap_sigma ** 2 / 6
    assert ll[1] == pytest.approx(ll[2]) == pytest.approx(cap_cost)
    assert ll[0] >= ll[1]


def test_fewer_than_two_valid_channels_contribute_nothing():
    toa, ph = blink((1.0, 1.0))
    t = np.full(6, np.nan)
    t[0] = toa[0]
    ll = log_likelihood(SETUP, t, np.full(6, np.nan), np.array([[1.0, 1.0], [2.0, 2.0]]))
    np.testing.assert_array_equal(ll, [0.0, 0.0])


def test_bad_input_is_rejected():
    toa, ph = blink((1.0, 1.0))
    with pytest.raises(ValueError, match="shape"):
        log_likelihood(SETUP, toa[:5], ph[:5], np.array([[1.0, 1.0]]))
    bad = toa.copy()
    bad[0] = np.inf
    with pytest.raises(ValueError, match="finite"):
        log_likelihood(SETUP, bad, ph, np.array([[1.0, 1.0]]))
    with pytest.raises(ValueError, match="positions"):
        log_likelihood(SETUP, toa, ph, np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="bias"):
        log_likelihood(SETUP, toa, ph, np.array([[1.0, 1.0]]), HardwareBias.identity(5))
    with pytest.raises(ValueError):
        LikelihoodParams(pdoa_cap_sigma=0.0)


def test_pack_measurement_centres_toa_in_metres():
    toa = np.array([1.0, 1.0 + 1e-9, np.nan, 1.0 - 1e-9, 1.0, 1.0])
    rho, ph, vt, vp, nt, npp = pack_measurement(toa, np.zeros(6), 6)
    assert nt == 5 and npp == 6
    np.testing.assert_array_equal(vt, [1, 1, 0, 1, 1, 1])
    assert rho[1] - rho[0] == pytest.approx(C_M_S * 1e-9, rel=1e-6)
    assert abs(np.sum(rho[vt > 0])) < 1e-6  # centred (float64 rounding of 1 s + 1 ns: 3e-8 m)
