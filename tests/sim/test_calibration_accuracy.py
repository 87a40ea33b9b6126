"""Walking accuracy of the particle filter with simulated hardware biases: uncalibrated, after a
three-point and a five-point calibration, against the unbiased case on the same trajectories,
noise and filter seeds.

``python -m tests.sim.test_calibration_accuracy [SEEDS]`` prints the same comparison over more seeds
(the figures in docs/calibration.md).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from xrloc_core.calibration import PointSamples, solve_calibration
from xrloc_core.filter import TagFilter
from xrloc_core.geometry import paper_setup
from xrloc_core.model import HardwareBias
from xrloc_core.sim.bias import random_bias
from xrloc_core.sim.blinks import simulate_blinks, simulate_track
from xrloc_core.sim.trajectory import figure_eight, walk

SETUP = paper_setup()
THREE = [(0.7, 1.0), (2.3, 1.4), (1.4, 2.6)]
FIVE = THREE + [(1.6, 0.7), (0.5, 2.2)]
SIMILAR = [(2.5, 1.0), (0.9, math.sqrt(1.56 ** 2 - 0.36)), (1.5, 2.5)]
"""1.41, 1.56 and 2.50 m from the array centre: two nearly equal distances, refused by the old
geometric rule; the fit's posterior accepts them (with advice)."""
CAL_BLINKS = 300
"""Three seconds at 100 Hz per surveyed point."""
WALK_S = 10.0
RATE_HZ = 50.0
SETTLE_SHARE = 0.2
"""The first fifth of each run (convergence from the uniform cloud) is left out of the errors."""
CONDITIONS = ("unbiased", "uncalibrated", "three points", "five points", "similar distances")


def _errors(meas, truth, bias: HardwareBias | None, seed: int) -> np.ndarray:
    f = TagFilter(SETUP, bias=bias, seed=seed)
    err = []
    for m, p in zip(meas, truth):
        fix = f.update(m)
        err.append(math.hypot(fix.x - p[0], fix.y - p[1]) if fix is not None else math.nan)
    e = np.array(err)[int(len(err) * SETTLE_SHARE):]
    return e[np.isfinite(e)]


def _calibrate(bias: HardwareBias, points, rng: np.random.Generator) -> HardwareBias:
    samples = []
    for k, (x, y) in enumerate(points):
        toa, ph = simulate_blinks(SETUP, np.tile([x, y], (CAL_BLINKS, 1)), rng, bias=bias)
        samples.append(PointSamples(f"p{k}", np.array([x, y, SETUP.room.tag_z]), toa, ph))
    return solve_calibration(SETUP, samples).bias


def run_seed(seed: int) -> dict[str, np.ndarray]:
    """Errors (m) of one seed: its own bias, trajectory (walks; every third a figure eight) and noise."""
    rng = np.random.default_rng(9000 + seed)
    bias = random_bias(SETUP.array.n, rng)
    if seed % 3 == 2:
        path = figure_eight((1.5, 1.6), (1.8, 1.2), 6.0, WALK_S)
    else:
        path = walk(SETUP.room, rng, WALK_S)
    # The same noise stream with and without bias: only the bias differs between the conditions.
    clean, truth = simulate_track(SETUP, path, np.random.default_rng(seed), rate_hz=RATE_HZ, duration_s=WALK_S)
    biased, _ = simulate_track(SETUP, path, np.random.default_rng(seed), rate_hz=RATE_HZ, duration_s=WALK_S,
                               bias=bias)
    return {
        "unbiased": _errors(clean, truth, None, seed),
        "uncalibrated": _errors(biased, truth, None, seed),
        "three points": _errors(biased, truth, _calibrate(bias, THREE, rng), seed),
        "five points": _errors(biased, truth, _calibrate(bias, FIVE, rng), seed),
        "similar distances": _errors(biased, truth, _calibrate(bias, SIMILAR, rng), seed),
    }


def pooled(seeds) -> dict[str, np.ndarray]:
    runs = [run_seed(s) for s in seeds]
    return {c: np.concatenate([r[c] for r in runs]) for c in CONDITIONS}


def test_calibration_restores_the_unbiased_walking_accuracy():
    err = pooled(range(6))
    med = {c: float(np.median(err[c])) for c in CONDITIONS}
    assert all(len(e) > 6 * 0.7 * WALK_S * RATE_HZ for e in err.values())  # the filter answered
    # Biases of hundreds of degrees make PDoA useless: errors of tens of centimetres.
    assert med["uncalibrated"] > 10 * med["unbiased"]
    assert med["three points"] <= 1.2 * med["unbiased"], med
    assert med["five points"] <= 1.2 * med["unbiased"], med
    assert med["similar distances"] <= 1.2 * med["unbiased"], med
    # Both sit at the unbiased floor, so 'at least as well' allows the floor's own scatter.
    assert med["five points"] <= 1.05 * max(med["three points"], med["unbiased"]), med
    # The tails too: calibration must not leave a wrong phase branch somewhere in the room.
    p90 = {c: float(np.percentile(err[c], 90)) for c in CONDITIONS}
    assert p90["three points"] <= 1.3 * p90["unbiased"], p90


def main(argv: list[str]) -> int:
    n = int(argv[0]) if argv else 12
    err = pooled(range(n))
    print(f"{n} seeds x {WALK_S:.0f} s at {RATE_HZ:.0f} Hz (walks and figure eights), random biases")
    print(f"{'condition':<14} {'median cm':>9} {'p90 cm':>8}")
    for c in CONDITIONS:
        print(f"{c:<14} {np.median(err[c]) * 100:9.2f} {np.percentile(err[c], 90) * 100:8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
