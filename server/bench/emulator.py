"""``xrloc bench emulator``: what the emulator's room costs, beside the numpy reference physics.

The demo's room (``--tags`` walking tags at ``--rate`` Hz, joined to the MAC and blinking in their
slots) runs in simulated time in 1 ms steps, as the emulator plays it, and every report is turned
into its MIN frame; the CPU per simulated second is the share of one core the emulator's room
needs in real time (the pty writes and the event loop come on top: ``xrloc bench e2e`` prints the
live emulator process's CPU). The same room runs with the engine's scalar physics and with the
reference physics (:mod:`xrloc_core.sim.physics`), alternately, several times: the two must give the
same reports, and the ratio of their costs holds on a busy machine where absolute figures do not.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

WARMUP_S = 10.0
"""Simulated seconds for the tags to join (LoRa rounds and syncs) before the measured stretch."""
STEP_S = 1e-3
"""The emulator's tick (server.emulator.emulator.TICK_S)."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=10, help="walking tags (default 10)")
    parser.add_argument("--rate", type=float, default=100.0, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated seconds measured per run (default 10)")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each physics, alternating (default 3)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


def _run(physics: str, tags: int, rate_hz: float, seconds: float, seed: int) -> dict[str, Any]:
    from xrloc_core.sim.controller import ReferenceController
    from xrloc_core.sim.engine import BlinkTruth, ReceiverOutput, RoomSimulation
    from xrloc_core.sim.scenario import Scenario, room_config
    from xrloc_core.wire.dw1000 import REPORT_MIN_ID
    from xrloc_core.wire.min import encode_frame

    from ..emulator.adapter import compact_report

    sim = RoomSimulation(room_config(Scenario(n_tags=tags, rate_hz=rate_hz, trajectory="walk", seed=seed)),
                         seed=seed, physics=physics)
    ctrl = ReferenceController(sim)
    t = 0.0
    while t < WARMUP_S:
        t += STEP_S
        ctrl.step(sim.run_until(t))
    blinks0 = sim.counters.blinks
    reports = slotted = 0
    frames_crc = 0
    end = t + seconds
    k = round(t / STEP_S)
    c0 = time.process_time()
    while t < end:
        k += 1
        t = k * STEP_S
        for out in sim.run_until(t):
            if isinstance(out, ReceiverOutput):
                frame = encode_frame(REPORT_MIN_ID, compact_report(out.report).encode())
                frames_crc = (frames_crc * 31 + hash(frame)) & 0xFFFFFFFF
                reports += 1
            elif isinstance(out, BlinkTruth):
                slotted += out.slot is not None
    cpu = time.process_time() - c0
    blinks = sim.counters.blinks - blinks0
    return {"physics": physics, "cpu_s": cpu, "blinks": blinks, "reports": reports, "slotted": slotted,
            "frames_hash": frames_crc, "core_pct": 100.0 * cpu / seconds,
            "us_per_blink": 1e6 * cpu / max(blinks, 1)}


def bench_emulator(tags: int = 10, rate_hz: float = 100.0, seconds: float = 10.0, repeat: int = 3,
                   seed: int = 1) -> dict[str, Any]:
    if tags < 1 or rate_hz <= 0 or tags * rate_hz > 1000 or seconds <= 0 or repeat < 1:
        raise ValueError("--tags x --rate must fit 1000 blinks/s, --seconds > 0 and --repeat >= 1")
    runs: dict[str, list[dict[str, Any]]] = {"scalar": [], "reference": []}
    for _ in range(repeat):
        for physics in ("scalar", "reference"):
            runs[physics].append(_run(physics, tags, rate_hz, seconds, seed))
    fast, ref = runs["scalar"], runs["reference"]
    same = all(a["frames_hash"] == b["frames_hash"] and a["reports"] == b["reports"] for a, b in zip(fast, ref))
    med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
    return {
        "tags": tags, "rate_hz": rate_hz, "seconds": seconds, "repeat": repeat, "seed": seed,
        "blinks_per_s": round(fast[0]["blinks"] / seconds, 1), "reports_per_s": round(fast[0]["reports"] / seconds, 1),
        "slotted_pct": round(100.0 * fast[0]["slotted"] / max(fast[0]["blinks"], 1), 1),
        "core_pct": round(med(fast, "core_pct"), 2), "us_per_blink": round(med(fast, "us_per_blink"), 1),
        "baseline": {"reference_core_pct": round(med(ref, "core_pct"), 2),
                     "reference_us_per_blink": round(med(ref, "us_per_blink"), 1)},
        "speedup_x": round(med(ref, "cpu_s") / med(fast, "cpu_s"), 2),
        "same_reports": same,
    }


def run(args: argparse.Namespace) -> int:
    try:
        r = bench_emulator(args.tags, args.rate, args.seconds, args.repeat, args.seed)
    except ValueError as exc:
        print(f"xrloc bench emulator: {exc}")
        return 2
    print(f"xrloc bench emulator: {r['tags']} walking tags x {r['rate_hz']:g} Hz, {r['seconds']:g} simulated s "
          f"x {r['repeat']} runs per physics ({r['blinks_per_s']:g} blinks/s, {r['slotted_pct']:g} % in their "
          f"slots, {r['reports_per_s']:g} reports/s framed)")
    b = r["baseline"]
    print(f"  scalar physics     {r['core_pct']:6.2f} % of a core  {r['us_per_blink']:7.1f} us per blink")
    print(f"  numpy reference    {b['reference_core_pct']:6.2f} % of a core  {b['reference_us_per_blink']:7.1f} us "
          f"per blink  -> {r['speedup_x']:g}x")
    print(f"  same reports from both: {'yes' if r['same_reports'] else 'NO'} (medians of the runs; pty writes and "
          f"the event loop come on top, see xrloc bench e2e)")
    if args.json:
        print(json.dumps(r, separators=(",", ":")))
    return 0 if r["same_reports"] else 1
