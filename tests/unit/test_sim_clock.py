"""Crystal clock arithmetic and drift statistics."""

import math

import numpy as np
import pytest

from xrloc_core.sim.clock import Crystal, tag_crystal


def test_five_ppm_over_100_s_is_500_us():
    c = Crystal(5.0)
    assert c.local(100.0) - 100.0 == pytest.approx(500e-6, abs=1e-12)
    assert Crystal(-5.0, offset_s=3.0).local(100.0) - 103.0 == pytest.approx(-500e-6, abs=1e-12)


def test_inverse_round_trips_through_drift_steps():
    c = Crystal(8.0, drift_ppm_per_sqrt_s=0.5, offset_s=2.0, rng=np.random.default_rng(4))
    for t in np.linspace(0.0, 500.0, 97):
        assert c.true(c.local(t)) == pytest.approx(t, abs=1e-9)
    with pytest.raises(ValueError):
        c.true(1.0)  # before the power-on reading


def test_readings_do_not_depend_on_query_order():
    a = Crystal(1.0, drift_ppm_per_sqrt_s=0.1, rng=np.random.default_rng(9))
    b = Crystal(1.0, drift_ppm_per_sqrt_s=0.1, rng=np.random.default_rng(9))
    late = a.local(300.0)
    for t in (5.0, 50.0, 150.0):
        b.local(t)
    assert b.local(300.0) == late
    assert a.local(50.0) == b.local(50.0)


def test_frequency_walk_spreads_with_square_root_of_time():
    rng = np.random.default_rng(11)
    drift = 0.05
    clocks = [Crystal(0.0, drift_ppm_per_sqrt_s=drift, rng=np.random.default_rng(rng.integers(1 << 63)))
              for _ in range(400)]
    ppm = np.array([c.ppm_at(400.0) for c in clocks])
    expected = drift * math.sqrt(400.0)
    assert np.std(ppm) == pytest.approx(expected, rel=0.15)
    assert abs(np.mean(ppm)) < 3 * expected / math.sqrt(len(clocks))


def test_tag_crystals_stay_within_tolerance():
    rng = np.random.default_rng(2)
    ppms = [tag_crystal(rng, ppm_max=10.0).ppm for _ in range(300)]
    assert max(ppms) <= 10.0 and min(ppms) >= -10.0
    assert max(ppms) > 8.0 and min(ppms) < -8.0  # the whole tolerance is used, not a narrow core


def test_rejects_bad_parameters():
    with pytest.raises(ValueError):
        Crystal(float("nan"))
    with pytest.raises(ValueError):
        Crystal(1.0, drift_ppm_per_sqrt_s=0.1)  # drifting needs a generator
    with pytest.raises(ValueError):
        Crystal(1.0).local(-1.0)
