"""``xrloc bench replay``: how fast ``xrloc replay`` localizes a recording, beside the filter alone.

The recording: ``--tags`` tags walking the paper's 3 x 3 m room, ``--rate`` Hz for ``--seconds``
(10 x 100 Hz x 18 s: 18,000 blinks), simulated with the paper's noise and written as JSON Lines.
Three figures, each the median of ``--repeat`` runs:

* the whole ``xrloc replay`` process (start-up, numba's kernel cache, parsing, filtering, writing),
* its steady state: the same parse -> filter -> write loop in this process, kernels loaded,
* the baseline: the filters alone on the measurements parsed beforehand (the floor of the loop).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=10, help="walking tags (default 10)")
    parser.add_argument("--rate", type=float, default=100.0, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--seconds", type=float, default=18.0, help="recording length (default 18 s)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each figure (default 3)")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


def write_recording(folder: str, tags: int, rate_hz: float, seconds: float, seed: int) -> tuple[str, str, int]:
    """``(array.toml, meas.jsonl, blinks)`` of a simulated recording in ``folder``."""
    import numpy as np

    from xrloc_core.geometry import paper_setup, setup_to_toml
    from xrloc_core.measurement import write_jsonl
    from xrloc_core.sim.blinks import simulate_track
    from xrloc_core.sim.trajectory import walk

    setup = paper_setup((3.0, 3.0))
    array = os.path.join(folder, "array.toml")
    meas = os.path.join(folder, "meas.jsonl")
    with open(array, "w", encoding="utf-8") as fh:
        fh.write(setup_to_toml(setup))
    rng = np.random.default_rng(seed)
    blinks = []
    for k in range(tags):
        ms, _ = simulate_track(setup, walk(setup.room, rng, seconds + 2.0), rng, rate_hz=rate_hz,
                               duration_s=seconds, tag=f"t{k + 1}")
        blinks += ms
    blinks.sort(key=lambda m: m.t)
    with open(meas, "w", encoding="utf-8") as fh:
        n = write_jsonl(blinks, fh)
    return array, meas, n


def _steady(array: str, meas: str, out: str) -> tuple[float, int]:
    """The replay loop in this process (what :func:`server.replay.run` does after start-up)."""
    import orjson

    from xrloc_core.filter import TagFilter
    from xrloc_core.geometry import load_setup

    from xrloc_core.measurement import read_measurements

    from ..replay import tag_seed

    setup = load_setup(array)
    filters: dict[str, Any] = {}
    n = 0
    c0 = time.process_time()
    with open(meas, encoding="utf-8") as src, open(out, "w", encoding="utf-8") as dst:
        write = dst.write
        for m in read_measurements(src, setup.array.n, loads=orjson.loads):
            f = filters.get(m.tag)
            if f is None:
                f = filters[m.tag] = TagFilter(setup, seed=tag_seed(0, len(filters)), tag=m.tag)
            fix = f.update(m)
            if fix is not None:
                write(orjson.dumps(fix.to_json(), option=orjson.OPT_APPEND_NEWLINE).decode())
                n += 1
    return time.process_time() - c0, n


def _filters_only(array: str, meas: str) -> tuple[float, int]:
    from xrloc_core.filter import TagFilter
    from xrloc_core.geometry import load_setup
    from xrloc_core.measurement import read_measurements

    from ..replay import tag_seed

    setup = load_setup(array)
    with open(meas, encoding="utf-8") as src:
        ms = list(read_measurements(src, setup.array.n))
    filters: dict[str, Any] = {}
    n = 0
    c0 = time.process_time()
    for m in ms:
        f = filters.get(m.tag)
        if f is None:
            f = filters[m.tag] = TagFilter(setup, seed=tag_seed(0, len(filters)), tag=m.tag)
        n += f.update(m) is not None
    return time.process_time() - c0, n


def _whole(array: str, meas: str, out: str) -> tuple[float, float]:
    """Wall and CPU seconds of one ``xrloc replay`` process."""
    t0 = time.perf_counter()
    before = os.times()
    subprocess.run([sys.executable, "-m", "server.cli", "replay", "--array", array, "--input", meas,
                    "--output", out], check=True, capture_output=True)
    after = os.times()
    return time.perf_counter() - t0, (after.children_user + after.children_system
                                      - before.children_user - before.children_system)


def bench_replay(tags: int = 10, rate_hz: float = 100.0, seconds: float = 18.0, repeat: int = 3,
                 seed: int = 5) -> dict[str, Any]:
    if tags < 1 or rate_hz <= 0 or seconds <= 0 or repeat < 1:
        raise ValueError("--tags, --rate, --seconds and --repeat must be positive")
    with tempfile.TemporaryDirectory(prefix="xrloc-bench-replay-") as d:
        array, meas, blinks = write_recording(d, tags, rate_hz, seconds, seed)
        out = os.path.join(d, "fixes.jsonl")
        _steady(array, meas, out)  # loads the kernels (and warms the numba cache for the processes)
        whole, whole_cpu, steady, floor = [], [], [], []
        for _ in range(repeat):
            w, c = _whole(array, meas, out)
            whole.append(w)
            whole_cpu.append(c)
            with open(out, encoding="utf-8") as fh:
                fixes = sum(1 for _ in fh)
            s, n_s = _steady(array, meas, out)
            steady.append(s)
            f, n_f = _filters_only(array, meas)
            floor.append(f)
    med = statistics.median
    return {
        "tags": tags, "rate_hz": rate_hz, "seconds": seconds, "blinks": blinks, "fixes": fixes, "repeat": repeat,
        "whole_process_s": round(med(whole), 2), "whole_process_cpu_s": round(med(whole_cpu), 2),
        "whole_process_fixes_per_s": round(fixes / med(whole)),
        "steady_fixes_per_s": round(n_s / med(steady)), "steady_us_per_fix": round(1e6 * med(steady) / n_s, 1),
        "baseline": {"filter_only_fixes_per_s": round(n_f / med(floor)),
                     "filter_only_us_per_fix": round(1e6 * med(floor) / n_f, 1)},
    }


def run(args: argparse.Namespace) -> int:
    try:
        r = bench_replay(args.tags, args.rate, args.seconds, args.repeat, args.seed)
    except ValueError as exc:
        print(f"xrloc bench replay: {exc}")
        return 2
    b = r["baseline"]
    print(f"xrloc bench replay: {r['blinks']} blinks ({r['tags']} tags x {r['rate_hz']:g} Hz x {r['seconds']:g} s) "
          f"-> {r['fixes']} fixes, medians of {r['repeat']} runs")
    print(f"  whole xrloc replay process  {r['whole_process_fixes_per_s']:>7,} fixes/s  "
          f"({r['whole_process_s']:g} s wall, {r['whole_process_cpu_s']:g} s CPU, start-up included)")
    print(f"  steady state (parse, filter, write)  {r['steady_fixes_per_s']:>7,} fixes/s  "
          f"({r['steady_us_per_fix']:g} us a fix)")
    print(f"  baseline: the filters alone  {b['filter_only_fixes_per_s']:>7,} fixes/s  "
          f"({b['filter_only_us_per_fix']:g} us a fix)")
    if args.json:
        print(json.dumps(r, separators=(",", ":")))
    return 0
