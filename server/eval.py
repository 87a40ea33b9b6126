"""``xrloc eval``: the paper's evaluation in simulation, beside its published figures and the bound.

    xrloc eval [--quick] [--config ARRAY.toml] --out DIR [--json] [--sections S,...] [--workers N]

The computations are :mod:`xrloc_core.evaluation` (pure, seeded); this module runs its tasks over
the cores (a process pool, longest tasks first, a progress bar on stderr), adds the filter latency
of ``xrloc bench core`` (measured first, before the pool loads the machine), and writes
``DIR/report.md`` (:mod:`server.eval_report`), ``DIR/eval.json`` (every figure, CDFs and maps
included) and the PNG plots (:mod:`server.eval_plots`, matplotlib: the ``eval`` extra). With
``--json`` the last line of stdout is one JSON object with the figures (CDFs, maps and series
left out; they are in ``DIR/eval.json``). docs/eval.md says what each section computes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

from xrloc_core.errors import XrlocError

QUICK_CORE = {"updates": 1000, "tags": 16}
FULL_CORE = {"updates": 3000, "tags": 64}
"""Sizes of the core benchmark in each mode (``xrloc bench core`` defaults in the full run)."""


def configure(parser: argparse.ArgumentParser) -> None:
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="smaller runs (about 2-5 minutes on 2 cores)")
    mode.add_argument("--full", action="store_true", help="the full run (the default; about 15-30 minutes on 2 cores)")
    parser.add_argument("--config", metavar="ARRAY.toml",
                        help="your array, room and noise ([array], [room], [noise] tables; default: the paper's module)")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for report.md, eval.json and the plots")
    parser.add_argument("--json", action="store_true", help="end stdout with one JSON object of the figures")
    parser.add_argument("--sections", metavar="S,...",
                        help="comma-separated subset of: accuracy, channels, geometry, calibration, range, "
                             "section2, mac, latency (default: all)")
    parser.add_argument("--scale", type=float, default=1.0, metavar="F",
                        help="shrink runs, trials and durations by F in (0, 1] (a smoke run; default 1)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _sections(text: str | None) -> list[str]:
    from xrloc_core.evaluation import SECTIONS

    if not text:
        return list(SECTIONS)
    got = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in got if s not in SECTIONS]
    if bad or not got:
        raise XrlocError(f"--sections: unknown {', '.join(bad) or '(empty)'}; choose from {', '.join(SECTIONS)}")
    return [s for s in SECTIONS if s in got]


def _progress(total: float, enabled: bool):
    """A cost-weighted progress bar (tqdm) on stderr, or None."""
    if not enabled:
        return None
    from tqdm import tqdm

    # on a terminal the bar redraws in place; in a log file one line a minute is enough
    interval = 0.5 if sys.stderr.isatty() else 60.0
    return tqdm(total=total, unit="cpu-s", file=sys.stderr, dynamic_ncols=True, smoothing=0.05,
                mininterval=interval, maxinterval=max(interval, 10.0),
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} est. cpu-s [{elapsed}<{remaining}]")


def run_tasks(tasks: list, workers: int, progress: bool = True) -> dict:
    """Run :class:`xrloc_core.evaluation.Task`\\ s in ``workers`` processes (forkserver: the
    workers do not inherit this process's threads); returns ``{key: result}`` and ``{key: CPU s}``."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from xrloc_core.evaluation import run_task

    bar = _progress(sum(t.cost for t in tasks), progress)
    results: dict = {}
    cpu: dict = {}

    def done(t, key, value, seconds) -> None:
        results[key] = value
        cpu[key] = seconds
        if bar is not None:
            bar.update(t.cost)

    try:
        if workers <= 1:
            for t in tasks:
                done(t, *run_task(t))
        else:
            ctx = multiprocessing.get_context("forkserver")
            with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
                futures = {pool.submit(run_task, t): t for t in tasks}
                for fut in as_completed(futures):
                    done(futures[fut], *fut.result())
    finally:
        if bar is not None:
            bar.close()
    return results, cpu


def _latency(quick: bool) -> dict[str, Any]:
    from server.bench.core import bench_core

    size = QUICK_CORE if quick else FULL_CORE
    r = bench_core(size["updates"], size["tags"])
    from xrloc_core.evaluation import PAPER_LATENCY_MS

    r["paper_ms"] = PAPER_LATENCY_MS
    return r


def _strip(obj: Any) -> Any:
    """The figures without CDFs, maps and series (the stdout JSON)."""
    drop = ("cdf_m", "bound_cdf_m", "map_median_cm", "xrloc_crlb_map_cm", "over_time_pct", "per_tag_over_time_pct",
            "x_m", "y_m", "per_tag_pct")
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in drop}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _clean(obj: Any) -> Any:
    """JSON-safe: numpy scalars to floats, non-finite floats to None, tuples to lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def evaluate(quick: bool, out_dir: str, sections: list[str], scale: float = 1.0, config: str | None = None,
             workers: int | None = None, progress: bool = True, log=print) -> dict[str, Any]:
    """Run the evaluation and write its outputs; returns the figures."""
    from xrloc_core import evaluation as ev
    from xrloc_core.files import write_text
    from xrloc_core.geometry import load_setup

    base = load_setup(config) if config else None
    cfg = ev.mode_config("quick" if quick else "full", scale)
    workers = workers or os.cpu_count() or 1
    os.makedirs(out_dir, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    log(f"xrloc eval: {cfg['mode']} run{'' if scale == 1 else f' x{scale:g}'}, sections {', '.join(sections)}, "
        f"{workers} workers, load average {load0[0]:.2f} on {os.cpu_count()} cores")
    figs: dict[str, Any] = {}
    if "latency" in sections:
        log("  filter latency (xrloc bench core, before the pool starts) ...")
        figs["latency"] = _latency(quick)
    t_lat = time.perf_counter() - t0
    tasks = ev.plan(cfg, sections, base)
    log(f"  {len(tasks)} tasks, about {sum(t.cost for t in tasks) / 60:.0f} cpu-minutes estimated")
    results, cpu = run_tasks(tasks, workers, progress)
    figs.update(ev.assemble(tasks, results, cfg, base))
    per_section: dict[str, float] = {}
    for key, seconds in cpu.items():
        sec = ev.section_of(key)
        per_section[sec] = per_section.get(sec, 0.0) + seconds
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()
    figs["meta"] = {"mode": cfg["mode"], "scale": scale, "sections": sections, "config": config,
                    "workers": workers, "cores": os.cpu_count(), "wall_s": round(wall, 1),
                    "latency_s": round(t_lat, 1), "tasks": len(tasks),
                    "cpu_s": {k: round(v, 1) for k, v in sorted(per_section.items())},
                    "load_average_start": [round(v, 2) for v in load0],
                    "load_average_end": [round(v, 2) for v in load1],
                    "sizes": {k: v for k, v in cfg.items() if k not in ("mode", "scale")},
                    "seeds": f"report set, run seeds from {ev.run_seed('report', 0)}"}
    figs = _clean(figs)
    from server import eval_plots, eval_report

    plots = eval_plots.write_plots(figs, out_dir)
    figs["meta"]["plots"] = plots
    write_text(os.path.join(out_dir, "report.md"), eval_report.render(figs, plots))
    write_text(os.path.join(out_dir, "eval.json"), json.dumps(figs, indent=1) + "\n")
    return figs


def run(args: argparse.Namespace) -> int:
    try:
        import matplotlib  # noqa: F401  (checked before minutes of computing)
        import tqdm  # noqa: F401
    except ModuleNotFoundError as exc:
        raise XrlocError(f"xrloc eval needs {exc.name}: pip install 'xrloc[eval]'") from None
    if not 0 < args.scale <= 1:
        raise XrlocError(f"--scale must be in (0, 1], got {args.scale}")
    if args.workers is not None and args.workers < 1:
        raise XrlocError("--workers must be at least 1")
    sections = _sections(args.sections)
    figs = evaluate(args.quick, args.out, sections, args.scale, args.config, args.workers,
                    progress=not args.no_progress)
    from server.eval_report import headline

    for line in headline(figs):
        print(line)
    m = figs["meta"]
    print(f"wrote {os.path.join(args.out, 'report.md')}, eval.json and {len(m['plots'])} plots in {m['wall_s']:.0f} s "
          f"(load average {m['load_average_start'][0]:.2f} -> {m['load_average_end'][0]:.2f})")
    if args.json:
        print(json.dumps(_strip(figs), separators=(",", ":")))
    return 0
