"""Seeded accuracy of the filter in simulation, every figure beside the ideal tracker's bound.

``python -m xrloc_core.accuracy [--quick | --full] [--set tune | report]`` prints one line per
scenario: median, p90 and share above 20 cm of the position error after convergence, each beside
the bound of :mod:`xrloc_core.bound` on the same trajectories, blinks and noise (and their ratio),
the mean NEES of the reported covariance (2 when it is honest), the convergence figures and the
re-seeds; then cold starts of a still tag anywhere in the room.

Two generators. Most scenarios come from :mod:`xrloc_core.sim.testbed`, written apart from the
filter (Ornstein-Uhlenbeck walking, circles, a lemniscate, a hand-held tag, stop-and-go, still
tags; rates 10-500 Hz; true noise 0.7-2x the declared; 2 % missed receivers and 1 % NLOS
receivers in every blink), which the filter was not tuned on. ``walk`` and ``figure_eight`` are
the older friendly scenarios of :mod:`xrloc_core.sim` (random waypoints, the exact noise model).

Seeds: the filter's tunables were chosen on the **tune** set (run seeds 0, 1, 2, ...); figures in
the docs come from the disjoint **report** set (run seeds from :data:`REPORT_SEED_BASE`). Run k of
a scenario uses the room 3 x 3 m for even k and 4 x 3 m for odd k, its own trajectory, noise and
filter seed. Errors are counted from the first fix the filter calls ``tracking``; the bound over
the same blinks. Runs go to ``--workers`` processes (default: all cores); results do not depend
on the number of workers.
"""

from __future__ import annotations

import math
import os
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .bound import GROSS_ERROR_M, OrnsteinUhlenbeck, WhiteAcceleration, _pooled, track_bound, tuned_track_bound
from .filter import FilterParams, TagFilter
from .geometry import NoiseModel, Setup, paper_setup
from .model import HardwareBias
from .sim import testbed
from .sim.blinks import Impairments, simulate_track
from .sim.trajectory import figure_eight, walk

CONVERGED_M = 0.05
"""A run has converged at its first fix within 5 cm."""
STAY_BLINKS = 100
"""'Within 5 cm by blink 5 and staying there': every fix from the fifth to the 105th."""
REPORT_SEED_BASE = 100_000
"""Run seeds of the report set start here; the tune set starts at 0."""
ROOMS = ((3.0, 3.0), (4.0, 3.0))


@dataclass(frozen=True)
class Scenario:
    """One evaluation setting: ``kind`` is a :mod:`~xrloc_core.sim.testbed` trajectory or
    ``walk`` / ``figure_eight`` (the friendly :mod:`xrloc_core.sim` generator); ``args`` the
    trajectory's keyword settings (a tuple of (name, value) pairs, or (name, (lo, hi)) drawn
    uniformly per run)."""

    name: str
    kind: str
    rate_hz: float = 100.0
    noise_scale: float = 1.0
    duration_s: float = 20.0
    args: tuple = ()
    miss_prob: float = 0.02
    nlos_prob: float = 0.01

    @property
    def independent(self) -> bool:
        return self.kind in testbed.KINDS


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("ou_walk", "ou", args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_agile", "ou", args=(("tau_s", 0.3), ("sigma_m_s", 1.5))),
    Scenario("ou_slow", "ou", args=(("tau_s", 3.0), ("sigma_m_s", 0.3))),
    Scenario("ou_mixed", "ou", args=(("tau_s", (0.3, 3.0)), ("sigma_m_s", (0.3, 1.5)))),
    Scenario("circle", "circle", args=(("speed_m_s", (0.5, 2.0)),)),
    Scenario("lemniscate", "lemniscate", args=(("speed_m_s", (0.5, 2.0)),)),
    Scenario("hand_held", "hand_held"),
    Scenario("stop_and_go", "stop_and_go"),
    Scenario("static", "static", duration_s=10.0),
    Scenario("ou_walk_10hz", "ou", rate_hz=10.0, duration_s=60.0, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_walk_30hz", "ou", rate_hz=30.0, duration_s=40.0, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_walk_200hz", "ou", rate_hz=200.0, duration_s=10.0, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_walk_500hz", "ou", rate_hz=500.0, duration_s=6.0, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_noise_0.7x", "ou", noise_scale=0.7, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_noise_1.5x", "ou", noise_scale=1.5, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("ou_noise_2x", "ou", noise_scale=2.0, args=(("tau_s", 1.0), ("sigma_m_s", 1.0))),
    Scenario("walk", "walk", duration_s=10.0, miss_prob=0.0, nlos_prob=0.0),
    Scenario("figure_eight", "figure_eight", duration_s=10.0, miss_prob=0.0, nlos_prob=0.0),
)
BY_NAME = {s.name: s for s in SCENARIOS}
QUICK = {"runs": 4, "duration_share": 0.5}
"""--quick (the test suite's size): 4 runs per scenario at half the duration."""
FULL = {"runs": 16, "duration_share": 1.0}


@dataclass(frozen=True, eq=False)
class RunResult:
    """One run: errors after convergence (M,) m, NEES of those fixes (M,), the bound's per-point
    error means (M, 2) and covariances (M, 2, 2) over the same blinks, the convergence blink, the
    share of errors < 5 cm from blink 5 to 5 + STAY_BLINKS (1.0: stayed), re-seeds, the final
    noise estimate and the mean p_static while tracking."""

    errors: np.ndarray
    nees: np.ndarray
    bound_mean: np.ndarray
    bound_cov: np.ndarray
    bound_p90_m: float
    convergence_blinks: int
    stayed: bool
    reseeds: int
    noise_scale: tuple[float, float]
    p_static: float


@dataclass(frozen=True)
class ScenarioReport:
    """Pooled figures of one scenario (metres, fractions)."""

    name: str
    rate_hz: float
    noise_scale: float
    runs: int
    updates: int
    median_m: float
    p90_m: float
    max_m: float
    gross_rate: float
    bound_median_m: float
    bound_p90_m: float
    bound_gross_rate: float
    nees_mean: float
    nees_median: float
    nees_core: float
    """Mean NEES over the fixes within 20 cm: the covariance's honesty without the gross errors,
    which dominate the plain mean."""
    converged_by_5: float
    stayed_by_5: float
    convergence_blinks_median: float
    convergence_blinks_max: int
    reseeds: int
    noise_estimate: tuple[float, float]
    p_static: float

    @property
    def median_ratio(self) -> float:
        return self.median_m / self.bound_median_m

    @property
    def p90_ratio(self) -> float:
        return self.p90_m / self.bound_p90_m

    def summary(self) -> str:
        return (f"{self.name:<14} {self.rate_hz:>4g} Hz x{self.noise_scale:<3g} runs {self.runs:>2}  "
                f"median {self.median_m * 100:5.2f} cm (bound {self.bound_median_m * 100:5.2f}, "
                f"{self.median_ratio:4.2f}x)  p90 {self.p90_m * 100:5.2f} cm (bound {self.bound_p90_m * 100:5.2f}, "
                f"{self.p90_ratio:4.2f}x)  >20cm {self.gross_rate * 100:5.2f} % (bound {self.bound_gross_rate * 100:4.2f})  "
                f"NEES {self.nees_mean:5.2f} (<20cm {self.nees_core:4.2f}, median {self.nees_median:4.2f})  "
                f"within 5 cm by blink 5 {self.converged_by_5 * 100:3.0f} % (staying {self.stayed_by_5 * 100:3.0f} %), "
                f"blinks median {self.convergence_blinks_median:g} max {self.convergence_blinks_max}  "
                f"reseeds {self.reseeds}  noise est {self.noise_estimate[0]:.2f}/{self.noise_estimate[1]:.2f}x  "
                f"p_static {self.p_static:.2f}")


def run_seed(set_name: str, k: int) -> int:
    """The seed of run k of the tune or report set."""
    if set_name not in ("tune", "report"):
        raise ValueError(f"seed set must be 'tune' or 'report', got {set_name!r}")
    return k + (REPORT_SEED_BASE if set_name == "report" else 0)


def _draw_args(sc: Scenario, rng: np.random.Generator) -> dict:
    out = {}
    for key, v in sc.args:
        out[key] = float(rng.uniform(*v)) if isinstance(v, tuple) else v
    return out


def _friendly(sc: Scenario, setup: Setup, rng: np.random.Generator, duration_s: float):
    """Trajectory and blinks of the older generator (xrloc_core.sim): truth with velocities."""
    room = setup.room
    if sc.kind == "walk":
        path = walk(room, rng, duration_s)
    else:
        w = room.max[0] - room.min[0]
        d = room.max[1] - room.min[1]
        cx = room.min[0] + w / 2 + rng.uniform(-0.1, 0.1) * w
        cy = room.min[1] + 0.55 * d + rng.uniform(-0.05, 0.05) * d
        path = figure_eight((cx, cy), (0.6 * w, 0.4 * d), rng.uniform(4.0, 6.0), duration_s)
    meas, truth = simulate_track(setup, path, rng, rate_hz=sc.rate_hz, duration_s=duration_s,
                                 impair=Impairments(miss_prob=sc.miss_prob, nlos_prob=sc.nlos_prob),
                                 noise_scale=sc.noise_scale)
    t = np.array([m.t for m in meas])
    vel = path.velocity(t)
    still = np.all(vel == 0.0, axis=1)
    avail = np.isfinite(np.array([m.toa for m in meas]))
    return meas, truth, vel, still, avail


def run_one(sc: Scenario, seed: int, params: FilterParams | None = None, duration_s: float | None = None,
            bias: HardwareBias | None = None) -> RunResult:
    """Run scenario ``sc`` once with ``seed``: room, trajectory, blinks, filter and bound."""
    dur = sc.duration_s if duration_s is None else duration_s
    setup = paper_setup(ROOMS[seed % 2])
    rng = np.random.default_rng([seed, zlib.crc32(sc.name.encode())])
    drawn = _draw_args(sc, rng)
    if sc.independent:
        track = testbed.make_track(sc.kind, setup, rng, dur, **drawn)
        bl = testbed.blinks(setup, track, rng, sc.rate_hz, noise_scale=sc.noise_scale,
                            miss_prob=sc.miss_prob, nlos_prob=sc.nlos_prob)
        meas, truth, vel, still, avail = bl.meas, bl.pos, bl.vel, bl.still, ~(bl.missed | bl.nlos)
    else:
        meas, truth, vel, still, avail = _friendly(sc, setup, rng, dur)
    f = TagFilter(setup, bias, params, seed=int(rng.integers(2 ** 31)))
    m_all = len(meas)
    err = np.full(m_all, np.nan)
    nees = np.full(m_all, np.nan)
    tracking = np.zeros(m_all, dtype=bool)
    pst = np.full(m_all, np.nan)
    for k, (m, p) in enumerate(zip(meas, truth)):
        fix = f.update(m)
        if fix is None:
            continue
        ex = fix.x - p[0]
        ey = fix.y - p[1]
        err[k] = math.hypot(ex, ey)
        (a, b), (_, d) = fix.cov
        det = a * d - b * b
        nees[k] = (d * ex * ex - 2 * b * ex * ey + a * ey * ey) / det if det > 0 else math.inf
        tracking[k] = fix.state == "tracking"
        pst[k] = fix.p_static
    first = int(np.argmax(tracking)) if tracking.any() else m_all
    ok = np.isfinite(err)
    sel = ok & (np.arange(m_all) >= first)
    ok_idx = np.flatnonzero(err < CONVERGED_M)
    conv = int(ok_idx[0]) + 1 if len(ok_idx) else m_all + 1
    window = err[4:4 + STAY_BLINKS]
    stayed = bool(len(window) and np.all(window[np.isfinite(window)] < CONVERGED_M))
    noise = NoiseModel(setup.noise.sigma_tdoa_s * sc.noise_scale, setup.noise.sigma_pdoa_rad * sc.noise_scale)
    times = np.array([m.t for m in meas])
    kw = dict(still=still, noise=noise, available=avail)
    if sc.kind == "ou":
        b = track_bound(setup, times, truth, vel, OrnsteinUhlenbeck(drawn["tau_s"], drawn["sigma_m_s"]), **kw)
    elif sc.kind == "static":
        b = track_bound(setup, times, truth, vel, WhiteAcceleration(1.0), **kw)
    else:
        b = tuned_track_bound(setup, times, truth, vel, **kw)
    bsel = sel & np.isfinite(err)
    fin = pst[sel]
    return RunResult(err[sel], nees[sel], b.mean_m[bsel], b.cov_m2[bsel], b.p90_m, conv, stayed, f.reseeds,
                     f.noise_scale, float(np.mean(fin)) if len(fin) else math.nan)


def _run_task(task: tuple) -> RunResult:
    sc, seed, params, duration = task
    return run_one(sc, seed, params, duration)


def run_many(tasks: Sequence[tuple], workers: int | None = None) -> list[RunResult]:
    """Run (scenario, seed, params, duration_s) tasks, in ``workers`` processes when > 1."""
    workers = workers or os.cpu_count() or 1
    if workers <= 1 or len(tasks) <= 1:
        return [_run_task(t) for t in tasks]
    with ProcessPoolExecutor(min(workers, len(tasks))) as pool:
        return list(pool.map(_run_task, tasks, chunksize=1))


def summarise(sc: Scenario, runs: Sequence[RunResult]) -> ScenarioReport:
    """Pool the runs of one scenario."""
    e = np.concatenate([r.errors for r in runs]) if runs else np.zeros(0)
    e = e if len(e) else np.array([np.inf])
    n_all = np.concatenate([r.nees for r in runs]) if runs else np.zeros(0)
    e_all = np.concatenate([r.errors for r in runs]) if runs else np.zeros(0)
    ok = np.isfinite(n_all)
    n = n_all[ok]
    n_core = n_all[ok & (e_all <= GROSS_ERROR_M)]
    bm = np.concatenate([r.bound_mean for r in runs])
    bc = np.concatenate([r.bound_cov for r in runs])
    b_med, b_p90, b_gross = _pooled(bm, bc) if len(bm) else (math.nan, math.nan, math.nan)
    conv = np.array([r.convergence_blinks for r in runs])
    noise = np.array([r.noise_scale for r in runs])
    return ScenarioReport(
        sc.name, sc.rate_hz, sc.noise_scale, len(runs), int(sum(len(r.errors) for r in runs)),
        float(np.median(e)), float(np.percentile(e, 90)), float(np.max(e)), float(np.mean(e > GROSS_ERROR_M)),
        b_med, b_p90, b_gross, float(np.mean(n)) if len(n) else math.nan, float(np.median(n)) if len(n) else math.nan,
        float(np.mean(n_core)) if len(n_core) else math.nan,
        float(np.mean(conv <= 5)), float(np.mean([r.stayed and r.convergence_blinks <= 5 for r in runs])),
        float(np.median(conv)), int(np.max(conv)), int(sum(r.reseeds for r in runs)),
        (float(np.median(noise[:, 0])), float(np.median(noise[:, 1]))),
        float(np.nanmean([r.p_static for r in runs])))


def evaluate(scenarios: Iterable[Scenario | str] = SCENARIOS, *, runs: int = 4, seed_set: str = "tune",
             duration_share: float = 1.0, params: FilterParams | None = None,
             workers: int | None = None) -> list[ScenarioReport]:
    """Run every scenario ``runs`` times (run seeds of ``seed_set``) and pool each."""
    scs = [BY_NAME[s] if isinstance(s, str) else s for s in scenarios]
    tasks = [(sc, run_seed(seed_set, k), params, sc.duration_s * duration_share) for sc in scs for k in range(runs)]
    results = run_many(tasks, workers)
    return [summarise(sc, results[i * runs:(i + 1) * runs]) for i, sc in enumerate(scs)]


def _start_task(task: tuple) -> tuple[bool, bool]:
    room, seed, blinks, params = task
    setup = paper_setup(room)
    rng = np.random.default_rng([seed, 11])
    track = testbed.static(setup, rng, 2.0)
    bl = testbed.blinks(setup, track, rng, 100.0)
    f = TagFilter(setup, params=params, seed=seed)
    err = []
    for m, p in zip(bl.meas[:blinks + STAY_BLINKS], bl.pos):
        fix = f.update(m)
        err.append(math.inf if fix is None else math.hypot(fix.x - p[0], fix.y - p[1]))
    e = np.array(err)
    return bool(e[blinks - 1] < CONVERGED_M), bool(np.all(e[blinks - 1:] < CONVERGED_M))


def static_starts(room: tuple[float, float] = (3.0, 3.0), starts: int = 200, blinks: int = 5, *,
                  seed_set: str = "tune", params: FilterParams | None = None,
                  workers: int | None = None) -> tuple[float, float]:
    """Cold starts of fresh filters on a still tag anywhere in the room (0.3 m from the walls,
    testbed blinks at 100 Hz): shares within 5 cm at blink ``blinks``, and staying within 5 cm
    from there for :data:`STAY_BLINKS` blinks."""
    tasks = [(room, run_seed(seed_set, k), blinks, params) for k in range(starts)]
    workers = workers or os.cpu_count() or 1
    if workers <= 1:
        res = [_start_task(t) for t in tasks]
    else:
        with ProcessPoolExecutor(workers) as pool:
            res = list(pool.map(_start_task, tasks, chunksize=8))
    return float(np.mean([a for a, _ in res])), float(np.mean([b for _, b in res]))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m xrloc_core.accuracy``: every scenario with its bound and ratio."""
    import argparse
    import time

    ap = argparse.ArgumentParser(prog="python -m xrloc_core.accuracy", description=__doc__.splitlines()[0])
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help=f"{QUICK['runs']} runs per scenario at half duration")
    mode.add_argument("--full", action="store_true", help=f"{FULL['runs']} runs per scenario (the docs' figures)")
    ap.add_argument("--runs", type=int, default=None, help="runs per scenario (overrides the mode)")
    ap.add_argument("--set", dest="seed_set", choices=("tune", "report"), default="report",
                    help="seed set (default report: the filter was tuned on the other)")
    ap.add_argument("--scenario", action="append", choices=sorted(BY_NAME), help="default: all")
    ap.add_argument("--starts", type=int, default=None, metavar="N",
                    help="cold starts of a still tag per room (default 50 quick, 200 full)")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    args = ap.parse_args(argv)
    cfg = QUICK if args.quick else FULL if args.full else {"runs": 8, "duration_share": 1.0}
    runs = args.runs or cfg["runs"]
    starts = args.starts if args.starts is not None else (50 if args.quick else 200)
    t0 = time.perf_counter()
    print(f"xrloc accuracy: {args.seed_set} seed set (run seeds from {run_seed(args.seed_set, 0)}; the filter's "
          f"tunables were chosen on the tune set), {runs} runs per scenario alternating 3x3 / 4x3 m rooms, "
          f"errors after convergence, bound = ideal linearised tracker on the same blinks (xrloc_core.bound)")
    for r in evaluate(args.scenario or SCENARIOS, runs=runs, seed_set=args.seed_set,
                      duration_share=cfg["duration_share"], workers=args.workers):
        print(r.summary(), flush=True)
    for room in ROOMS if starts > 0 else ():
        near, stay = static_starts(room, starts, seed_set=args.seed_set, workers=args.workers)
        print(f"static starts {room[0]:g}x{room[1]:g} m: {near * 100:.1f} % of {starts} within 5 cm by blink 5, "
              f"{stay * 100:.1f} % staying within 5 cm", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
