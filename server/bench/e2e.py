"""``xrloc bench e2e``: end-to-end latency and CPU of the whole system on the emulator.

The emulator (in this process) plays ``--tags`` tags at ``--rate`` Hz onto seven ptys and notes when
each report's write returned; the daemon runs as a separate ``xrloc serve`` process on the
emulator's config (its CPU and memory are its own); the stream clients run in processes of their
own (:mod:`server.bench.clients`). A fix's end-to-end latency runs from the write of its blink's last
report to the client receiving it (one monotonic clock, shared by the processes).

Two windows of ``--duration`` seconds on the same daemon: ``--clients`` clients (default 4), then
``--many`` (default 16). Each gives the latency quantiles, the daemon's CPU (and the emulator's),
event-loop lag, delivery, and the daemon's CPU per 1000 fixes by stage (docs/daemon.md, "Where the
time goes"). Before them, onboarding: ``all_streaming_s``, from the API's first answer to the first
fix of the last tag under its EUI-64 on the stream. Printed beside them, from the same run: a raw pty (write a report frame, wake a reader
on the other side, no processing), the floor every serial-port design pays.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import time
import tty
from typing import Any

DEFAULT_TAGS = 10
DEFAULT_RATE_HZ = 100.0
DEFAULT_CLIENTS = 4
DEFAULT_MANY = 16
DEFAULT_DURATION_S = 10.0
TARGET_P50_US = 1000.0
TARGET_P99_US = 3000.0
TARGET_CPU_PCT = 25.0
TARGET_LAG_MS = 5.0
TARGET_MANY_P99_RATIO = 1.2
TARGET_ALL_STREAMING_S = 3.0
REPORT_EVERY_S = 1.0
"""The clients hand their rows over every second: matched to the emulator's writes while the
recorder still remembers them (a few seconds)."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=DEFAULT_TAGS, help=f"emulated tags (default {DEFAULT_TAGS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--clients", type=int, default=DEFAULT_CLIENTS,
                        help=f"WebSocket clients of the first window (default {DEFAULT_CLIENTS})")
    parser.add_argument("--many", type=int, default=DEFAULT_MANY,
                        help=f"WebSocket clients of the second window (default {DEFAULT_MANY}; 0: no second window)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                        help="measured seconds per window (default 10)")
    parser.add_argument("--dispatch", choices=("inline", "pool"), default="inline", help="filter dispatch")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--daemon-cwd", metavar="DIR",
                        help="run the daemon from the checkout in DIR (python -m server.cli there): "
                             "the same emulator and clients against another version")
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


async def raw_pty_us(n: int = 2000, rate_hz: float = 1000.0) -> tuple[float, float]:
    """Write 24-byte report frames into a pty at ``rate_hz``; latency until the reader's callback
    (p50, p99 in us)."""
    from xrloc_core.wire.dw1000 import CompactReport
    from xrloc_core.wire.min import encode_frame

    from .live import quantiles

    loop = asyncio.get_running_loop()
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(slave, False)
    frame = encode_frame(0, CompactReport(1, 0, 0, 0, 100, 100).encode())
    lat: list[float] = []
    sent: list[int] = []

    def readable() -> None:
        now = time.perf_counter_ns()
        data = os.read(slave, 65536)
        for _ in range(len(data) // len(frame)):
            if sent:
                lat.append((now - sent.pop(0)) / 1e3)

    loop.add_reader(slave, readable)
    try:
        for _ in range(n):
            sent.append(time.perf_counter_ns())
            os.write(master, frame)
            await asyncio.sleep(1.0 / rate_hz)
        await asyncio.sleep(0.05)
    finally:
        loop.remove_reader(slave)
        os.close(master)
        os.close(slave)
    p50, p99 = quantiles(lat)
    return p50, p99


async def measure_window(live: Any, n_clients: int, seconds: float) -> dict[str, Any]:
    """``n_clients`` stream clients for ``seconds`` (after :data:`~server.bench.live.SETTLE_S`)."""
    from .clients import Clients
    from .live import SETTLE_S, Matcher, collect_into, reading, window

    clients = Clients(live.stream_url, n_clients, seconds + 2 * SETTLE_S, report_every_s=REPORT_EVERY_S)
    await clients.start()
    matcher = Matcher(live.recorder, n_clients)
    collector = asyncio.create_task(collect_into(clients, matcher), name="bench-collect")
    try:
        await asyncio.sleep(SETTLE_S)
        a = await reading(live)
        await asyncio.sleep(seconds)
        b = await reading(live)
        matcher.add(await clients.join(seconds + 30.0))
    finally:
        collector.cancel()
    return window(live, a, b, matcher)


async def _bench(args: argparse.Namespace) -> dict[str, Any]:
    from .live import LiveSystem

    async with LiveSystem(tags=args.tags, rate_hz=args.rate, seed=args.seed, dispatch=args.dispatch,
                          daemon_cwd=args.daemon_cwd) as live:
        onboarding = await live.time_to_streaming()
        warm = await live.wait_tracking()
        few = await measure_window(live, args.clients, args.duration)
        many = await measure_window(live, args.many, args.duration) if args.many > 0 else None
    raw50, raw99 = await raw_pty_us()
    out: dict[str, Any] = {
        "tags": args.tags, "rate_hz": args.rate, "dispatch": args.dispatch, "duration_s": args.duration,
        "warmup_s": round(warm, 1), "clients": args.clients, "many": args.many,
        "e2e_latency_us_p50": few["e2e_latency_us_p50"], "e2e_latency_us_p99": few["e2e_latency_us_p99"],
        "daemon_cpu_pct": few["daemon_cpu_pct"], "loop_lag_ms_p99": few["loop_lag_ms_p99"],
        **onboarding, "window": few, "window_many": many,
        "baseline": {"raw_pty_latency_us_p50": round(raw50, 1), "raw_pty_latency_us_p99": round(raw99, 1)},
        "target": {"e2e_latency_us_p50": TARGET_P50_US, "e2e_latency_us_p99": TARGET_P99_US,
                   "daemon_cpu_pct": TARGET_CPU_PCT, "loop_lag_ms_p99": TARGET_LAG_MS,
                   "many_p99_ratio": TARGET_MANY_P99_RATIO, "all_streaming_s": TARGET_ALL_STREAMING_S},
    }
    if many is not None and few["e2e_latency_us_p99"] > 0:
        out["many_p99_ratio"] = round(many["e2e_latency_us_p99"] / few["e2e_latency_us_p99"], 2)
    return out


ROWS = (("e2e latency p50", "e2e_latency_us_p50", "us"), ("e2e latency p99", "e2e_latency_us_p99", "us"),
        ("server read->publish p50", "server_latency_us_p50", "us"),
        ("server read->publish p99", "server_latency_us_p99", "us"),
        ("outside the daemon p50", "outside_daemon_us_p50", "us"),
        ("outside the daemon p99", "outside_daemon_us_p99", "us"),
        ("first report pty hop p50", "first_report_pty_us_p50", "us"),
        ("loop lag p99", "loop_lag_ms_p99", "ms"), ("daemon CPU", "daemon_cpu_pct", "% of a core"),
        ("emulator CPU", "emulator_cpu_pct", "% of a core"), ("daemon RSS", "daemon_rss_mb", "MB"),
        ("fixes", "fixes_per_s", "/s"), ("received per client", "received_per_client_per_s", "/s"),
        ("delivered (worst client)", "delivered_pct_min", "%"), ("matched to writes", "matched", ""),
        ("unmatched", "unmatched", ""))


def _fmt(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:g}" if isinstance(v, float) else str(v)


def print_table(res: dict[str, Any]) -> None:
    few, many = res["window"], res["window_many"]
    cols = [few] + ([many] if many else [])
    head = [f"{c['clients']} clients" for c in cols]
    print(f"xrloc bench e2e: {res['tags']} tags x {res['rate_hz']:g} Hz, {res['dispatch']} dispatch, "
          f"{res['duration_s']:g} s per window (warm-up {res['warmup_s']:g} s)")
    label_w = max(len(f"{r[0]} ({r[2]})") for r in ROWS)
    print(f"  {'':<{label_w}}  " + "  ".join(f"{h:>12}" for h in head))
    for label, key, unit in ROWS:
        lab = f"{label} ({unit})" if unit else label
        print(f"  {lab:<{label_w}}  " + "  ".join(f"{_fmt(c[key]):>12}" for c in cols))
    print("  daemon CPU per 1000 fixes by stage (ms; 'other': the event loop, the kernel's reads and "
          "writes, timers, HTTP):")
    for k in few["cpu_ms_per_1000_fixes"]:
        print(f"    {k:<{label_w - 2}}  " + "  ".join(f"{_fmt(c['cpu_ms_per_1000_fixes'][k]):>12}" for c in cols))
    print(f"  onboarding: all {res['tags']} tags streaming under their EUI-64 "
          f"{_fmt(res['all_streaming_s'])} s after the API answered ({res['streaming_tags']} streaming)")
    b = res["baseline"]
    print(f"  raw pty write->read in this run, no processing: p50 {b['raw_pty_latency_us_p50']} us, "
          f"p99 {b['raw_pty_latency_us_p99']} us")
    t = res["target"]
    ratio = f", {res['many']} clients' p99 {res['many_p99_ratio']}x the {res['clients']}'s" \
        if "many_p99_ratio" in res else ""
    print(f"  targets: e2e p50 <= {t['e2e_latency_us_p50']:g} us, p99 <= {t['e2e_latency_us_p99']:g} us, "
          f"daemon <= {t['daemon_cpu_pct']:g} % of a core, loop lag p99 <= {t['loop_lag_ms_p99']:g} ms, "
          f"p99 with {res['many']} clients <= {t['many_p99_ratio']:g}x{ratio}, all tags streaming within "
          f"{t['all_streaming_s']:g} s")


def run(args: argparse.Namespace) -> int:
    from xrloc_core.errors import XrlocError

    if args.tags < 1 or args.rate <= 0 or args.tags * args.rate > 1000:
        raise XrlocError(f"--tags x --rate must fit the MAC's 1000 blinks/s (got {args.tags} x {args.rate:g})")
    if args.clients < 1 or args.many < 0 or args.duration <= 0:
        raise XrlocError("--clients must be >= 1, --many >= 0 and --duration > 0")
    res = asyncio.run(_bench(args))
    print_table(res)
    if args.json:
        print(json.dumps(res, separators=(",", ":")))
    return 0
