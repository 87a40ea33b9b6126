"""Seeded accuracy of the filter in simulation, with margins at the paper's hardware figures
(moving 2.4 / 5.3 cm, static 1.5 / 5.5 cm median / p90); the filter reaches far better in
simulation (docs/filter.md), so a failure here is a real regression, not noise."""

from __future__ import annotations

import numpy as np
import pytest

from xrloc_core.accuracy import convergence_rate, evaluate
from xrloc_core.model import HardwareBias
from xrloc_core.sim.blinks import Impairments

ROOMS = [(3.0, 3.0), (4.0, 3.0)]
SEEDS = range(3)
SECONDS = 8.0


@pytest.mark.parametrize("room", ROOMS)
@pytest.mark.parametrize("scenario", ["walk", "figure_eight"])
def test_moving_tag(room, scenario):
    r = evaluate(scenario, room, SEEDS, duration_s=SECONDS)
    assert r.median_m <= 0.024, r.summary()
    assert r.p90_m <= 0.053, r.summary()
    assert r.gross_rate <= 0.005, r.summary()


@pytest.mark.parametrize("room", ROOMS)
def test_static_tag(room):
    r = evaluate("static", room, SEEDS, duration_s=4.0)
    assert r.median_m <= 0.015, r.summary()
    assert r.p90_m <= 0.055, r.summary()
    assert r.gross_rate == 0.0, r.summary()


@pytest.mark.parametrize("room", ROOMS)
def test_static_starts_converge_within_five_blinks(room):
    assert convergence_rate(room, starts=30) >= 0.9  # target 95 %: at most 3 of 30 starts late


@pytest.mark.parametrize("impair", [Impairments(nlos_prob=0.05), Impairments(miss_prob=0.2),
                                    Impairments(miss_prob=0.2, nlos_prob=0.05)],
                         ids=["nlos", "missed", "both"])
def test_nlos_outliers_and_missed_receivers(impair):
    r = evaluate("walk", (3.0, 3.0), SEEDS, duration_s=SECONDS, impair=impair)
    assert r.median_m <= 0.024, r.summary()
    assert r.p90_m <= 0.053, r.summary()
    assert r.gross_rate <= 0.005, r.summary()


def test_calibrated_hardware_bias():
    rng = np.random.default_rng(3)
    bias = HardwareBias.from_deg_mm(rng.uniform(-180, 180, 6), rng.uniform(0.09, 1.0, 6),
                                    rng.uniform(0.74, 1.0, 6), rng.normal(0, 0.3e-9, 6))
    r = evaluate("walk", (4.0, 3.0), SEEDS, duration_s=SECONDS, bias=bias)
    assert r.median_m <= 0.024, r.summary()
    assert r.gross_rate <= 0.005, r.summary()
