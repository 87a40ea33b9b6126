"""Seeded accuracy of the filter beside the ideal tracker's bound, on the independently written
evaluation room (xrloc_core.sim.testbed) and on the older friendly generator.

All runs come from ``xrloc_core.accuracy`` in its quick mode on the report seed set (the filter's
tunables were chosen on the tune set). The margins sit above what the filter does there (the full
figures are in docs/filter.md) and well below what a real regression costs: a filter that loses
its guided proposal, its joint roughening or its continuous-time regimes fails several of them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from xrloc_core import accuracy as A

DECLARED = ["ou_walk", "ou_agile", "ou_slow", "ou_mixed", "circle", "lemniscate", "stop_and_go",
            "ou_walk_30hz", "ou_walk_200hz", "ou_walk_500hz", "walk", "figure_eight"]
"""Moving scenarios with the noise as declared, 30-500 Hz."""


@pytest.fixture(scope="module")
def reports():
    return {r.name: r for r in A.evaluate(A.SCENARIOS, runs=A.QUICK["runs"], seed_set="report",
                                          duration_share=A.QUICK["duration_share"], workers=2)}


@pytest.mark.parametrize("name", DECLARED)
def test_moving_tags_near_the_bound(reports, name):
    r = reports[name]
    assert r.median_ratio <= 1.45, r.summary()
    assert r.p90_ratio <= 1.5, r.summary()
    # the gross errors are those of the geometry (far out, at the sides): the ideal tracker's own
    # share above 20 cm plus little
    assert r.gross_rate <= max(0.003, 1.5 * r.bound_gross_rate + 0.005), r.summary()
    assert r.reseeds <= 2 * r.runs, r.summary()


def test_ou_walking_figures(reports):
    # the scenario of the targets (OU walking, sigma 1 m/s per axis, tau 1 s, 100 Hz)
    r = reports["ou_walk"]
    assert r.median_ratio <= 1.25 and r.p90_ratio <= 1.3, r.summary()


def test_hand_held_and_low_rates(reports):
    # hand tremor (mm at 3-9 Hz) and 10 Hz are the filter's weakest cases (docs/filter.md)
    for name, med, p90 in (("hand_held", 1.8, 1.8), ("ou_walk_10hz", 1.75, 1.7)):
        r = reports[name]
        assert r.median_ratio <= med and r.p90_ratio <= p90, r.summary()


@pytest.mark.parametrize("name", ["ou_noise_0.7x", "ou_noise_1.5x", "ou_noise_2x"])
def test_misdeclared_noise_costs_little_and_is_estimated(reports, name):
    r = reports[name]
    true_scale = A.BY_NAME[name].noise_scale
    # beside the bound of the *true* noise
    assert r.median_ratio <= 1.35 and r.p90_ratio <= 1.55, r.summary()
    assert r.reseeds <= r.runs, r.summary()   # no false re-seeds from the noise alone
    # the estimate follows the true scale (it reads ~5 % high: NLOS receivers and the cloud's
    # own spread add to the residuals)
    for est in r.noise_estimate:
        assert 0.9 * true_scale <= est <= 1.25 * true_scale, r.summary()


def test_static_tags_anywhere_in_the_room(reports):
    r = reports["static"]
    assert r.median_m <= 0.003 and r.p90_m <= 0.01, r.summary()
    assert r.gross_rate == 0.0 and r.reseeds == 0, r.summary()
    assert r.p_static > 0.9, r.summary()


@pytest.mark.parametrize("name", DECLARED + ["ou_noise_1.5x", "ou_noise_2x", "ou_walk_10hz"])
def test_reported_covariance_is_honest(reports, name):
    r = reports[name]
    # median NEES of a 2-D Gaussian error is 2 ln 2 = 1.39; the mean 2. At 10 Hz the regimes
    # switch faster than blinks can tell them apart and the filter errs on the cautious side
    lo = 0.55 if name == "ou_walk_10hz" else 0.9
    assert lo <= r.nees_median <= 2.0, r.summary()
    # the mean, which the rare fixes far off with a tight covariance dominate (a cloud lagging a
    # start, a wrong peak beside the array): the doubt terms of the reported covariance keep it
    # near 2. At twice the declared noise the first fixes, before the estimate has settled, are
    # overconfident by up to 4x
    assert 1.2 <= r.nees_mean <= (6.0 if name == "ou_noise_2x" else 3.5), r.summary()
    if name in ("ou_walk", "circle", "lemniscate", "stop_and_go", "walk", "figure_eight", "ou_walk_30hz"):
        assert 1.2 <= r.nees_core <= 4.0, r.summary()


def test_moving_tags_are_not_called_still(reports):
    for name in ("ou_walk", "circle", "lemniscate"):
        assert reports[name].p_static < 0.1, reports[name].summary()
    assert 0.2 < reports["stop_and_go"].p_static < 0.8, reports["stop_and_go"].summary()


def test_same_physical_motion_same_behaviour_at_every_rate(reports):
    # the motion model is continuous in time: the ratio to the bound (which has the rate's own
    # information) and the covariance's honesty do not drift with the rate
    rates = ["ou_walk_30hz", "ou_walk", "ou_walk_200hz", "ou_walk_500hz"]
    med = [reports[n].median_ratio for n in rates]
    p90 = [reports[n].p90_ratio for n in rates]
    assert max(med) - min(med) <= 0.3 and max(p90) - min(p90) <= 0.35, (med, p90)
    assert all(0.9 <= reports[n].nees_median <= 2.0 for n in rates)
    # errors above 20 cm do not grow with the rate
    gross = [reports[n].gross_rate - reports[n].bound_gross_rate for n in rates]
    assert gross[-1] <= max(gross[:2]) + 0.005, gross


@pytest.mark.parametrize("room", A.ROOMS)
def test_static_starts_converge_within_five_blinks(room):
    near, stay = A.static_starts(room, starts=50, seed_set="report", workers=2)
    # the ideal tracker gets 99 % (3 x 3 m) and 94.7 % (4 x 3 m: far to the sides range is
    # weak) within 5 cm from five blinks (docs/filter.md); the filter is within a few points
    assert near >= (0.92 if room == (3.0, 3.0) else 0.84), near
    assert stay >= near - 0.04, (near, stay)


def test_a_still_tag_keeps_averaging_down_at_the_room_ends():
    from xrloc_core.bound import WhiteAcceleration, track_bound
    from xrloc_core.filter import TagFilter
    from xrloc_core.geometry import paper_setup
    from xrloc_core.sim import testbed

    setup = paper_setup((4.0, 3.0))
    for k, point in enumerate([(0.3, 0.3), (3.7, 0.4), (0.3, 2.7), (3.7, 2.6)]):
        rng = np.random.default_rng(900 + k)
        bl = testbed.blinks(setup, testbed.static(setup, rng, 12.0, point=point), rng, 100.0)
        bound = track_bound(setup, bl.times, bl.pos, bl.vel, WhiteAcceleration(1.0), still=bl.still,
                            available=~(bl.missed | bl.nlos))
        f = TagFilter(setup, seed=k)
        err = []
        for m, p in zip(bl.meas, bl.pos):
            fix = f.update(m)
            err.append(math.hypot(fix.x - p[0], fix.y - p[1]) if fix is not None else math.nan)
        e = np.array(err)
        early, late = np.nanmedian(e[50:150]), np.nanmedian(e[900:1100])
        # far to the side of the array one blink says little about range (57 cm at (0.3, 0.3)):
        # the ideal tracker itself is at 1-2 cm after ten seconds there, and the filter with it
        assert late <= 1.6 * bound.rms_m[1000] + 0.002, (point, late, bound.rms_m[1000])
        # still averaging down (where the first second already sits at the bound, a median over
        # two seconds of correlated errors can come out either way)
        assert late < early or late <= 1.5 * bound.rms_m[1000], (point, early, late)
        assert fix.p_static > 0.9
