"""``xrloc bench soak``: the demo load for minutes on end, minute by minute.

The live system of ``xrloc bench e2e`` (:mod:`server.bench.live`: the emulator here, the daemon as
its own ``xrloc serve`` process, four stream clients in a process of theirs) runs ``--minutes``
minutes of ``--tags`` tags at ``--rate`` Hz. Every minute: the daemon's resident memory, end-to-end
latency p50 and p99, event-loop lag p99, fixes made and received, fixes the stream skipped for a
slow client and blinks dropped behind a busy filter, and the daemon's CPU. At the end: memory at the
start and the end (growth), and the first minute's latency beside the last's (drift).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time
from typing import Any

DEFAULT_MINUTES = 10.0
MINUTE_S = 60.0
REPORT_EVERY_S = 1.0
"""The clients hand their rows over this often: matched to the emulator's writes while the recorder
remembers them, and a minute's figures are ready two seconds after it ends."""
TARGET_RSS_GROWTH_PCT = 10.0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=DEFAULT_MINUTES, help="how long (default 10)")
    parser.add_argument("--tags", type=int, default=10, help="emulated tags (default 10)")
    parser.add_argument("--rate", type=float, default=100.0, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--clients", type=int, default=4, help="WebSocket clients (default 4)")
    parser.add_argument("--minute", type=float, default=MINUTE_S, help=argparse.SUPPRESS)  # shorter in tests
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


async def _soak(args: argparse.Namespace, out) -> dict[str, Any]:
    from .clients import Clients
    from .live import SETTLE_S, LiveSystem, Matcher, collect_into, reading, window

    minutes = max(1, math.ceil(args.minutes * MINUTE_S / args.minute - 1e-9))
    async with LiveSystem(tags=args.tags, rate_hz=args.rate, seed=args.seed) as live:
        warm = await live.wait_tracking()
        clients = Clients(live.stream_url, args.clients, minutes * args.minute + 2 * SETTLE_S + REPORT_EVERY_S,
                          report_every_s=REPORT_EVERY_S)
        await clients.start()
        matcher = Matcher(live.recorder, args.clients)
        collector = asyncio.create_task(collect_into(clients, matcher), name="soak-collect")
        await asyncio.sleep(SETTLE_S)
        start = await reading(live)
        rss_start = live.daemon_rss_mb()
        per_minute: list[dict[str, Any]] = []
        a = start
        t0 = time.monotonic()
        for k in range(minutes):
            await asyncio.sleep(max(0.0, t0 + (k + 1) * args.minute - time.monotonic()))
            b = await reading(live)
            await asyncio.sleep(2 * REPORT_EVERY_S)  # the clients' rows up to b have come in
            w = window(live, a, b, matcher)
            w["minute"] = k + 1
            per_minute.append(w)
            out(f"  minute {k + 1:>3}: e2e p50 {w['e2e_latency_us_p50']:>7g} us  p99 {w['e2e_latency_us_p99']:>8g} us"
                f"  loop lag p99 {w['loop_lag_ms_p99']:>6g} ms  RSS {w['daemon_rss_mb']:>6g} MB"
                f"  CPU {w['daemon_cpu_pct']:>5g} %  fixes {w['fixes_per_s']:>6g}/s"
                f"  delivered {w['delivered_pct_min']:>6g} %  skipped {w['skipped_for_slow_clients']}"
                f"  dropped {w['dropped_busy']}")
            a = b
        rss_end = live.daemon_rss_mb()
        collector.cancel()
        await clients.join(REPORT_EVERY_S + 30.0)
    first, last = per_minute[0], per_minute[-1]
    return {
        "minutes": minutes, "minute_s": args.minute, "tags": args.tags, "rate_hz": args.rate,
        "clients": args.clients, "warmup_s": round(warm, 1),
        "rss_mb_start": round(rss_start, 1), "rss_mb_end": round(rss_end, 1),
        "rss_growth_pct": round(100.0 * (rss_end - rss_start) / rss_start, 2),
        "e2e_latency_us_p50_first": first["e2e_latency_us_p50"], "e2e_latency_us_p50_last": last["e2e_latency_us_p50"],
        "e2e_latency_us_p99_first": first["e2e_latency_us_p99"], "e2e_latency_us_p99_last": last["e2e_latency_us_p99"],
        "loop_lag_ms_p99_max": max(w["loop_lag_ms_p99"] for w in per_minute),
        "skipped_for_slow_clients": sum(w["skipped_for_slow_clients"] for w in per_minute),
        "dropped_busy": sum(w["dropped_busy"] for w in per_minute),
        "delivered_pct_min": min(w["delivered_pct_min"] for w in per_minute),
        "per_minute": per_minute,
        "target": {"rss_growth_pct": TARGET_RSS_GROWTH_PCT},
    }


def run(args: argparse.Namespace) -> int:
    from xrloc_core.errors import XrlocError

    if args.minutes <= 0 or args.clients < 1 or args.minute <= 0:
        raise XrlocError("--minutes must be positive and --clients at least 1")
    if args.tags < 1 or args.rate <= 0 or args.tags * args.rate > 1000:
        raise XrlocError(f"--tags x --rate must fit the MAC's 1000 blinks/s (got {args.tags} x {args.rate:g})")
    print(f"xrloc bench soak: {args.tags} tags x {args.rate:g} Hz, {args.clients} WebSocket clients, "
          f"{args.minutes:g} minutes", flush=True)
    res = asyncio.run(_soak(args, lambda line: print(line, flush=True)))
    print(f"  daemon RSS: {res['rss_mb_start']:g} MB at the start, {res['rss_mb_end']:g} MB at the end "
          f"({res['rss_growth_pct']:+g} %; target <= {TARGET_RSS_GROWTH_PCT:g} %)")
    print(f"  e2e latency, first minute -> last: p50 {res['e2e_latency_us_p50_first']:g} -> "
          f"{res['e2e_latency_us_p50_last']:g} us, p99 {res['e2e_latency_us_p99_first']:g} -> "
          f"{res['e2e_latency_us_p99_last']:g} us")
    print(f"  worst minute: loop lag p99 {res['loop_lag_ms_p99_max']:g} ms, delivered {res['delivered_pct_min']:g} %; "
          f"skipped for slow clients {res['skipped_for_slow_clients']}, dropped behind busy filters "
          f"{res['dropped_busy']}")
    if args.json:
        print(json.dumps(res, separators=(",", ":")))
    return 0
