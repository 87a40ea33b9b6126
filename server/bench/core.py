"""``xrloc bench core``: the localization core on this machine, all figures from one run.

- converged update latency p50 / p99: one tag walking (paper setup, 3 x 3 m, 100 Hz, calibrated-
  looking hardware bias), ``TagFilter.update`` timed per call after the filter has converged, by
  the wall clock and by the thread's CPU clock (which leaves out preemption by other processes);
- initial update latency: the first blink of a fresh filter (uniform cloud, 4500 particles);
- the particle count while converged (the KLD floor, ``FilterParams.n_min``) and the share of
  blinks drawn from the guided proposal;
- numpy reference p50: :mod:`xrloc_core.kernels.reference` (same algorithm and draws, plain numpy)
  on the same converged states and blinks, in alternating blocks with the numba updates so that
  both see the same machine load; the speed-up is reference / full ``TagFilter.update``;
- updates per second over many tags in a thread pool on all cores (the kernels release the GIL);
- memory per converged tag (tracemalloc).

``--json`` ends the output with one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any


def _bias(n: int):
    import numpy as np

    from xrloc_core.model import HardwareBias

    rng = np.random.default_rng(7)
    # the ranges the authors' released calibration fits (degrees, millimetres), see FACTS.md
    return HardwareBias.from_deg_mm(rng.uniform(-180, 180, n), rng.uniform(0.09, 1.0, n),
                                    rng.uniform(0.74, 1.0, n), rng.normal(0, 0.3e-9, n))


def _pct(values, q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q))


def bench_core(updates: int = 3000, tags: int = 64, tag_seconds: float = 4.0, threads: int | None = None,
               room: tuple[float, float] = (3.0, 3.0), biased: bool = True) -> dict[str, Any]:
    import tracemalloc
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from xrloc_core.filter import TagFilter
    from xrloc_core.geometry import paper_setup
    from xrloc_core.kernels import reference
    from xrloc_core.sim.blinks import simulate_track
    from xrloc_core.sim.trajectory import walk

    setup = paper_setup(room)
    bias = _bias(setup.array.n) if biased else None
    rng = np.random.default_rng(1)
    warm = 200
    meas, _ = simulate_track(setup, walk(setup.room, rng, (updates + warm) / 100.0 + 1), rng,
                             duration_s=(updates + warm) / 100.0, bias=bias)

    # converged latency, one tag on one core
    f = TagFilter(setup, bias, seed=1)
    for m in meas[:warm]:
        f.update(m)
    lat = []
    cpu = []
    ns = []
    clock = time.perf_counter_ns
    tclock = time.thread_time_ns
    guided = 0
    for m in meas[warm:]:
        guided += f.state == "tracking"
        c0 = tclock()
        t0 = clock()
        f.update(m)
        lat.append((clock() - t0) / 1e3)
        cpu.append((tclock() - c0) / 1e3)
        ns.append(f.n_particles)

    # initial update (uniform cloud)
    init = []
    g = TagFilter(setup, bias, seed=2)
    for m in meas[warm:warm + 50]:
        g.reset()
        t0 = clock()
        g.update(m)
        init.append((clock() - t0) / 1e3)
    n_init = g._n_init

    # numpy reference on the same converged states and blinks
    h = TagFilter(setup, bias, seed=3)
    for m in meas[:warm]:
        h.update(m)
    # in blocks of 50 blinks: numba updates (state saved before each), then the numpy twin on the
    # saved states, so both see the same machine load without evicting each other's caches
    ref = []
    pair = []
    ma = h._ma
    todo = meas[warm:warm + min(1000, updates)]
    for b0 in range(0, len(todo), 50):
        saved = []
        for m in todo[b0:b0 + 50]:
            n = h.n_particles
            big = [a.copy() for a in (h._px, h._py, h._vx, h._vy, h._mo, h._logw, h._pv)]
            saved.append((big, n, h._rs.copy(), m.t - h._t_last, h.state == "tracking", h._st.copy(),
                          h._lp.copy()))
            t0 = clock()
            h.update(m)
            pair.append((clock() - t0) / 1e3)
            saved[-1] += (h._rho.copy(), h._ph.copy(), h._vt.copy(), h._vp.copy())
        for big, n, rs, dt, guide, st, lp, rho, ph, vt, vp in saved:
            t0 = clock()
            reference.step(*big, n, dt, guide, rs, h._fp, ma.tag_z, ma.ants, ma.kwave, ma.alpha, ma.beta,
                           ma.gamma, ma.delta_m, rho, ph, vt, vp, lp, st)
            ref.append((clock() - t0) / 1e3)
    # throughput: many tags, each task one tag's blinks in order, over a thread pool
    n_threads = threads or os.cpu_count() or 1
    tag_meas = []
    for k in range(tags):
        r = np.random.default_rng(100 + k)
        mk, _ = simulate_track(setup, walk(setup.room, r, tag_seconds + 1), r, duration_s=tag_seconds,
                               bias=bias, tag=f"t{k}")
        tag_meas.append(mk)
    half = len(tag_meas[0]) // 2

    def throughput(workers: int, blinks: slice) -> float:
        filters = [TagFilter(setup, bias, seed=100 + k) for k in range(tags)]
        for fk, mk in zip(filters, tag_meas):  # converge first: throughput of tracked tags
            for m in mk[:50]:
                fk.update(m)

        def work(k: int) -> int:
            fk = filters[k]
            todo = tag_meas[k][50:][blinks]
            for m in todo:
                fk.update(m)
            return len(todo)

        t0 = time.perf_counter()
        with ThreadPoolExecutor(workers) as pool:
            total = sum(pool.map(work, range(tags)))
        return total / (time.perf_counter() - t0)

    rate_1 = throughput(1, slice(0, half))
    rate_all = throughput(n_threads, slice(0, None))

    # memory of converged tags
    tracemalloc.start()
    mem_filters = [TagFilter(setup, bias, seed=500 + k) for k in range(8)]
    for fk in mem_filters:
        for m in meas[:warm]:
            fk.update(m)
    cur, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    p50 = _pct(lat, 50)
    ref50 = _pct(ref, 50)
    return {
        "room_m": list(room), "biased": biased, "updates": len(lat), "guided_share": guided / max(len(lat), 1),
        "particles_converged_median": float(np.median(ns)),
        "update_us_p50": p50, "update_us_p99": _pct(lat, 99),
        "update_cpu_us_p50": _pct(cpu, 50), "update_cpu_us_p99": _pct(cpu, 99),
        "init_particles": n_init, "init_update_us_p50": _pct(init, 50),
        "numpy_reference_update_us_p50": ref50, "update_us_p50_paired": _pct(pair, 50),
        "speedup_vs_numpy_x": ref50 / _pct(pair, 50),
        "threads": n_threads, "tags": tags, "updates_per_s": rate_all, "updates_per_s_1_thread": rate_1,
        "memory_per_tag_kb": cur / len(mem_filters) / 1024,
    }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--updates", type=int, default=3000, help="timed converged updates (default 3000)")
    parser.add_argument("--tags", type=int, default=64, help="tags in the throughput run (default 64)")
    parser.add_argument("--threads", type=int, default=None, help="thread pool size (default: all cores)")
    parser.add_argument("--room", default="3x3", help="room size WxD in metres (default 3x3)")
    parser.add_argument("--no-bias", action="store_true", help="identity hardware bias (cheaper phase model)")
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    from xrloc_core.errors import XrlocError

    try:
        w, d = (float(v) for v in args.room.lower().split("x"))
        if not (w > 0 and d > 0):
            raise ValueError
    except ValueError:
        raise XrlocError(f"--room: expected WxD in metres such as 3x3, got {args.room!r}") from None
    if args.updates < 10 or args.tags < 1:
        raise XrlocError("--updates must be at least 10 and --tags at least 1")
    r = bench_core(args.updates, args.tags, threads=args.threads, room=(w, d), biased=not args.no_bias)
    print(f"xrloc bench core: {w:g} x {d:g} m room, {'calibrated bias' if r['biased'] else 'no bias'}, "
          f"{r['updates']} converged updates (median {r['particles_converged_median']:.0f} particles, "
          f"{r['guided_share'] * 100:.0f} % guided)")
    print(f"  update latency        p50 {r['update_us_p50']:8.1f} us   p99 {r['update_us_p99']:8.1f} us"
          "   (one tag, one core, wall clock)")
    print(f"  update CPU time       p50 {r['update_cpu_us_p50']:8.1f} us   p99 {r['update_cpu_us_p99']:8.1f} us"
          "   (thread CPU clock: without preemption by other processes)")
    print(f"  initial update        p50 {r['init_update_us_p50']:8.1f} us   ({r['init_particles']} particles)")
    print(f"  numpy reference       p50 {r['numpy_reference_update_us_p50']:8.1f} us   "
          f"-> numba {r['speedup_vs_numpy_x']:.1f}x faster (same blocks, numba p50 "
          f"{r['update_us_p50_paired']:.1f} us)")
    print(f"  throughput            {r['updates_per_s']:10,.0f} updates/s   ({r['tags']} tags, "
          f"{r['threads']} threads; one thread: {r['updates_per_s_1_thread']:,.0f})")
    print(f"  memory per tag        {r['memory_per_tag_kb']:8.1f} kB (converged)")
    if args.json:
        print(json.dumps(r, separators=(",", ":")))
    return 0
