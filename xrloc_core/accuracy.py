"""Seeded accuracy evaluation of the filter in simulation (README, ``make demo``, tests, docs).

A scenario is a trajectory family in a room with the paper's module on the wall y = 0: ``walk``
(random waypoints, 1 m/s typical, 2 m/s peaks, abrupt starts, stops and turns), ``figure_eight``
(a lemniscate at up to ~1.7 m/s) or ``static`` (a tag standing still at a random place). Every run
has its own seed for the trajectory, the noise and the filter, so reports are reproducible.

Errors are counted after convergence: from the first blink the filter reports ``tracking``. The
convergence time of a run is the first blink whose fix is within 5 cm of the truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .filter import FilterParams, TagFilter
from .geometry import Setup, paper_setup
from .model import HardwareBias
from .sim.blinks import Impairments, simulate_track
from .sim.trajectory import Path, figure_eight, static, walk

SCENARIOS = ("walk", "figure_eight", "static")
GROSS_ERROR_M = 0.20
"""An error above 20 cm is a gross error (wrong peak or lost track), counted separately."""
CONVERGED_M = 0.05
"""A run has converged at its first fix within 5 cm."""


@dataclass(frozen=True)
class AccuracyReport:
    """Errors in metres over all runs of one scenario and room; rates are fractions."""

    scenario: str
    room: tuple[float, float]
    runs: int
    updates: int
    median_m: float
    p90_m: float
    max_m: float
    gross_rate: float
    converged_by_5: float
    """Share of runs within 5 cm by their fifth blink."""
    convergence_blinks_median: float
    convergence_blinks_max: int
    reseeds: int

    def summary(self) -> str:
        return (f"{self.scenario:<12} {self.room[0]:g}x{self.room[1]:g} m  runs {self.runs:>3}  "
                f"updates {self.updates:>6}  median {self.median_m * 100:5.2f} cm  "
                f"p90 {self.p90_m * 100:5.2f} cm  max {self.max_m * 100:6.1f} cm  "
                f">20cm {self.gross_rate * 100:5.2f} %  within 5 cm by blink 5: "
                f"{self.converged_by_5 * 100:5.1f} %  convergence median {self.convergence_blinks_median:g}"
                f" max {self.convergence_blinks_max} blinks  reseeds {self.reseeds}")


def scenario_path(scenario: str, setup: Setup, rng: np.random.Generator, duration_s: float) -> Path:
    """A trajectory of ``scenario`` in the setup's room drawn from ``rng``."""
    room = setup.room
    w = room.max[0] - room.min[0]
    d = room.max[1] - room.min[1]
    if scenario == "walk":
        return walk(room, rng, duration_s)
    if scenario == "figure_eight":
        cx = room.min[0] + w / 2 + rng.uniform(-0.1, 0.1) * w
        cy = room.min[1] + 0.55 * d + rng.uniform(-0.05, 0.05) * d
        size = (0.6 * w, 0.4 * d)
        return figure_eight((cx, cy), size, rng.uniform(4.0, 6.0), duration_s)
    if scenario == "static":
        p = (room.min[0] + rng.uniform(0.1, 0.9) * w, room.min[1] + rng.uniform(0.17, 0.9) * d)
        return static(p, duration_s)
    raise ValueError(f"unknown scenario {scenario!r} (one of {', '.join(SCENARIOS)})")


def run_once(setup: Setup, path: Path, seed: int, *, duration_s: float, rate_hz: float = 100.0,
             params: FilterParams | None = None, bias: HardwareBias | None = None,
             impair: Impairments = Impairments(), filter_bias: HardwareBias | None = None
             ) -> tuple[np.ndarray, np.ndarray, TagFilter]:
    """Simulate one run and filter it: per-blink errors (M,) m (NaN for predict-only blinks), the
    per-blink 'tracking' flags (M,) and the filter. ``filter_bias`` defaults to the true ``bias``."""
    rng = np.random.default_rng(seed)
    meas, truth = simulate_track(setup, path, rng, rate_hz=rate_hz, duration_s=duration_s,
                                 bias=bias, impair=impair)
    f = TagFilter(setup, filter_bias if filter_bias is not None else bias, params, seed=seed)
    err = np.full(len(meas), np.nan)
    tracking = np.zeros(len(meas), dtype=bool)
    for k, (m, tr) in enumerate(zip(meas, truth)):
        fix = f.update(m)
        if fix is not None:
            err[k] = math.hypot(fix.x - tr[0], fix.y - tr[1])
            tracking[k] = fix.state == "tracking"
    return err, tracking, f


def run_scenario(scenario: str, room_size: tuple[float, float] = (3.0, 3.0),
                 seeds: Iterable[int] = range(4), *, duration_s: float = 10.0, rate_hz: float = 100.0,
                 params: FilterParams | None = None, bias: HardwareBias | None = None,
                 impair: Impairments = Impairments()) -> tuple[np.ndarray, np.ndarray, int]:
    """Run ``scenario`` once per seed: pooled errors after convergence (M,) m, convergence blinks
    per run (R,), and the total number of re-seeds."""
    setup = paper_setup(room_size)
    pooled_err: list[np.ndarray] = []
    conv: list[int] = []
    reseeds = 0
    for seed in seeds:
        rng = np.random.default_rng([seed, SCENARIOS.index(scenario) if scenario in SCENARIOS else 99])
        path = scenario_path(scenario, setup, rng, duration_s)
        err, tracking, f = run_once(setup, path, int(rng.integers(2**31)), duration_s=duration_s,
                                    rate_hz=rate_hz, params=params, bias=bias, impair=impair)
        first = int(np.argmax(tracking)) if tracking.any() else len(err)
        pooled_err.append(err[first:][np.isfinite(err[first:])])
        ok = np.flatnonzero(err < CONVERGED_M)
        conv.append(int(ok[0]) + 1 if len(ok) else len(err) + 1)
        reseeds += f.reseeds
    e = np.concatenate(pooled_err) if pooled_err else np.zeros(0)
    return e, np.array(conv, dtype=np.int64), reseeds


def report(scenario: str, room_size: tuple[float, float], errors: np.ndarray, conv: np.ndarray,
           reseeds: int) -> AccuracyReport:
    """Summarise pooled errors (M,) m and convergence blinks (R,)."""
    e = errors if len(errors) else np.array([np.inf])
    return AccuracyReport(scenario, (float(room_size[0]), float(room_size[1])), len(conv), len(errors),
                          float(np.median(e)), float(np.percentile(e, 90)), float(np.max(e)),
                          float(np.mean(e > GROSS_ERROR_M)), float(np.mean(conv <= 5)),
                          float(np.median(conv)), int(np.max(conv)), reseeds)


def evaluate(scenario: str, room_size: tuple[float, float] = (3.0, 3.0),
             seeds: Iterable[int] = range(4), **kwargs) -> AccuracyReport:
    """Run ``scenario`` once per seed in the paper's setup for ``room_size`` and pool the errors
    (keyword arguments as :func:`run_scenario`)."""
    return report(scenario, room_size, *run_scenario(scenario, room_size, list(seeds), **kwargs))


def convergence_rate(room_size: tuple[float, float] = (3.0, 3.0), starts: int = 200,
                     blinks: int = 5, params: FilterParams | None = None) -> float:
    """Share of fresh filters on a static tag (random place, own seed) within 5 cm at ``blinks``."""
    setup = paper_setup(room_size)
    hits = 0
    for seed in range(starts):
        rng = np.random.default_rng([seed, 11])
        path = scenario_path("static", setup, rng, 1.0)
        meas, truth = simulate_track(setup, path, rng, duration_s=(blinks - 1) / 100.0)
        f = TagFilter(setup, params=params, seed=seed)
        fix = None
        for m in meas[:blinks]:
            fix = f.update(m)
        hits += fix is not None and math.hypot(fix.x - truth[0][0], fix.y - truth[0][1]) < CONVERGED_M
    return hits / starts


def evaluate_all(rooms: Sequence[tuple[float, float]] = ((3.0, 3.0), (4.0, 3.0)),
                 scenarios: Sequence[str] = SCENARIOS, seeds: Iterable[int] = range(4),
                 **kwargs) -> list[AccuracyReport]:
    """:func:`evaluate` for every room and scenario (same seeds)."""
    seeds = list(seeds)
    return [evaluate(s, r, seeds, **kwargs) for r in rooms for s in scenarios]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m xrloc_core.accuracy``: print the reports of every room and scenario."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m xrloc_core.accuracy", description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8, help="runs per room and scenario (default 8)")
    ap.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds per run (default 10)")
    ap.add_argument("--scenario", action="append", choices=SCENARIOS, help="default: all")
    ap.add_argument("--starts", type=int, default=0, metavar="N",
                    help="also report the share of N static starts within 5 cm by blink 5")
    args = ap.parse_args(argv)
    scenarios = args.scenario or list(SCENARIOS)
    groups: dict[str, list[tuple[np.ndarray, np.ndarray, int]]] = {"moving": [], "static": []}
    for room in ((3.0, 3.0), (4.0, 3.0)):
        for sc in scenarios:
            res = run_scenario(sc, room, range(args.seeds), duration_s=args.duration)
            print(report(sc, room, *res).summary())
            groups["static" if sc == "static" else "moving"].append(res)
    for label, runs in groups.items():
        if runs:
            e = np.concatenate([r[0] for r in runs])
            c = np.concatenate([r[1] for r in runs])
            print("overall " + report(label, (0.0, 0.0), e, c, sum(r[2] for r in runs)).summary()
                  .replace(" 0x0 m", " both rooms"))
    for room in ((3.0, 3.0), (4.0, 3.0)) if args.starts > 0 else ():
        rate = convergence_rate(room, args.starts)
        print(f"static starts {room[0]:g}x{room[1]:g} m: {rate * 100:.1f} % of {args.starts} within "
              f"5 cm by blink 5")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
