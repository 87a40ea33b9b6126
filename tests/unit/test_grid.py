"""The grid-search oracle: exact on noise-free blinks, coarse-to-fine equal to exhaustive."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.naive import naive_loglik
from xrloc_core.geometry import paper_setup
from xrloc_core.grid import grid_search, likelihood_map
from xrloc_core.model import HardwareBias
from xrloc_core.sim.blinks import simulate_blinks

SETUP = paper_setup((3.0, 3.0))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_coarse_to_fine_finds_noise_free_truth(seed):
    rng = np.random.default_rng(seed)
    bias = HardwareBias.from_deg_mm(rng.uniform(-180, 180, 6), rng.uniform(0.09, 1.0, 6),
                                    rng.uniform(0.74, 1.0, 6), rng.normal(0, 0.5e-9, 6))
    truth = rng.uniform([0.3, 0.5], [2.7, 2.8])
    toa, ph = simulate_blinks(SETUP, truth[None], rng, bias=bias, noise_scale=0.0)
    r = grid_search(SETUP, toa[0], ph[0], bias)
    assert math.hypot(r.x - truth[0], r.y - truth[1]) < 3e-4
    assert r.log_likelihood == pytest.approx(0.0, abs=1e-3)


def test_exhaustive_grid_matches_coarse_to_fine_on_noisy_blinks():
    rng = np.random.default_rng(7)
    for _ in range(3):
        truth = rng.uniform([0.8, 1.0], [2.2, 2.4])
        toa, ph = simulate_blinks(SETUP, truth[None], rng)
        region = (truth[0] - 0.15, truth[1] - 0.15, truth[0] + 0.15, truth[1] + 0.15)
        full = grid_search(SETUP, toa[0], ph[0], exhaustive=True, step_m=0.001, region=region)
        fast = grid_search(SETUP, toa[0], ph[0], region=region)
        assert full.evaluations == 301 * 301
        assert fast.log_likelihood >= full.log_likelihood - 1e-6  # finer end, never worse
        assert math.hypot(fast.x - full.x, fast.y - full.y) < 2e-3


def test_likelihood_map_equals_naive_reference():
    rng = np.random.default_rng(8)
    toa, ph = simulate_blinks(SETUP, np.array([[1.4, 1.9]]), rng)
    ll = likelihood_map(SETUP, toa[0], ph[0], 1.3, 1.8, 0.01, 7, 5)
    xs = 1.3 + 0.01 * np.arange(7)
    ys = 1.8 + 0.01 * np.arange(5)
    pos = np.array([(x, y) for y in ys for x in xs])
    np.testing.assert_allclose(ll.ravel(), naive_loglik(SETUP, toa[0], ph[0], pos), rtol=1e-6, atol=1e-5)


def test_bad_arguments():
    toa, ph = simulate_blinks(SETUP, np.array([[1.0, 1.0]]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="region"):
        grid_search(SETUP, toa[0], ph[0], region=(1.0, 1.0, 0.5, 2.0))
    with pytest.raises(ValueError):
        grid_search(SETUP, toa[0], ph[0], candidates=0)
    with pytest.raises(ValueError, match="shape"):
        grid_search(SETUP, toa[0][:4], ph[0][:4])
