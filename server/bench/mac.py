"""``xrloc bench mac``: blink success and onboarding of static tags, with and without the MAC.

The room simulation runs in simulated time (minutes in seconds): tags blink, collide on the UWB air,
join over a half-duplex LoRa gateway (join rounds, batched accepts) and keep their slots through
time syncs; the same tags without the MAC blink unscheduled on their drifting crystals. Success is
per blink: heard by at least one receiver. With the MAC it is counted from the moment every tag has
joined (the steady state; ``success_all_pct`` includes onboarding). The figures come from
:func:`xrloc_core.sim.controller.mac_study`, which ``xrloc eval`` can call as well.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=10, help="number of static tags (default 10)")
    parser.add_argument("--rate", type=float, default=100.0, help="blink rate of each tag, Hz (default 100)")
    parser.add_argument("--minutes", type=float, default=5.0, help="simulated minutes (default 5)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")


def bench_mac(tags: int, rate_hz: float, minutes: float, seed: int = 1) -> dict[str, Any]:
    """Both runs' figures, JSON-able: ``{"tags", "rate_hz", "minutes", "seed", "with": {...},
    "without": {...}, "wall_s"}``."""
    from xrloc_core.sim.controller import mac_study

    if tags < 1 or rate_hz <= 0 or minutes <= 0:
        raise ValueError("--tags, --rate and --minutes must be positive")
    duration = minutes * 60.0
    t0 = time.perf_counter()
    on = mac_study(tags, rate_hz, duration, mac=True, seed=seed)
    t1 = time.perf_counter()
    off = mac_study(tags, rate_hz, duration, mac=False, seed=seed)
    t2 = time.perf_counter()
    with_ = on.summary()
    with_["onboarding"] = on.onboarding
    with_["lora"] = on.lora
    return {"tags": tags, "rate_hz": rate_hz, "minutes": minutes, "seed": seed,
            "with": with_, "without": off.summary(),
            "wall_s": {"with": round(t1 - t0, 2), "without": round(t2 - t1, 2)}}


def _pct(v: Any) -> str:
    return "-" if v is None else f"{v:.2f} %"


def run(args: argparse.Namespace) -> int:
    try:
        r = bench_mac(args.tags, args.rate, args.minutes, args.seed)
    except ValueError as exc:
        print(f"xrloc bench mac: {exc}")
        return 2
    w, wo = r["with"], r["without"]
    ob = w["onboarding"]
    print(f"xrloc bench mac: {r['tags']} static tags x {r['rate_hz']:g} Hz, {r['minutes']:g} simulated minutes, "
          f"seed {r['seed']}")
    print(f"  with the MAC     success {_pct(w['success_pct'])} once all had joined "
          f"({_pct(w['success_all_pct'])} from power-on); per tag {_pct(w.get('per_tag_min_pct'))} .. "
          f"{_pct(w.get('per_tag_max_pct'))}")
    print(f"                   joined {w['joined']} of {r['tags']}: p95 {w['join_s_p95']} s, last {w['join_s_max']} s "
          f"({ob.get('rounds', 0)} join rounds, {ob.get('accepts', 0)} accepts, {ob.get('repeats', 0)} repeats)")
    print(f"  without the MAC  success {_pct(wo['success_pct'])}; per tag {_pct(wo.get('per_tag_min_pct'))} .. "
          f"{_pct(wo.get('per_tag_max_pct'))}")
    print(f"  simulated in {r['wall_s']['with']} s + {r['wall_s']['without']} s of wall time")
    if args.json:
        print(json.dumps(r))
    return 0
