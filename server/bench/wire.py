"""``xrloc bench wire``: MIN decode + report decode + blink assembly throughput on one core.

The input is what six receivers send at a chosen load: compact reports of tags blinking at a fixed
rate, MIN framed, each receiver's bytes cut the way a USB CDC port hands them to the host (a read
every millisecond, with jitter, returning what has arrived; a report's 24 bytes take 24 us on the
wire, so some reads end inside a frame). The same bytes then go through the per-byte reference
decoder with the same assembly, in the same run, so the ratio between the two is comparable on a
busy machine where absolute figures are not.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import time
from typing import Any

FULL_LOAD_REPORTS_PER_S = 6 * 1000
"""Six receivers x 1000 blinks/s (the MAC's 1000 slots of 1 ms all in use)."""
USB_POLL_S = 1e-3
"""USB full-speed frame: the host sees new CDC data at most once per millisecond."""
WIRE_BYTES_PER_S = 1e6
"""Bytes of one report spread over time at about USB full-speed payload rate."""
TARGET_HEADROOM_X = 20.0
BURST_READ_B = 4096
"""Read size after a stall (a typical tty buffer): about 170 reports in one read."""


def make_streams(n_receivers: int = 6, tags: int = 10, rate_hz: float = 100.0, duration_s: float = 10.0,
                 seed: int = 1) -> tuple[list[tuple[float, int, bytes]], int]:
    """Reads ``(time_s, receiver, bytes)`` in time order, and the number of reports in them."""
    from xrloc_core.wire.dw1000 import REPORT_MIN_ID, CompactReport
    from xrloc_core.wire.min import encode_frame

    rng = random.Random(seed)
    blink_period = 1.0 / (tags * rate_hz)
    n_blinks = int(duration_s / blink_period)
    tick_per_s = 128 * 499.2e6
    per_rx: list[list[tuple[float, bytes]]] = [[] for _ in range(n_receivers)]
    for k in range(n_blinks):
        t = k * blink_period
        tag = 1 + k % tags
        seq = (k // tags) & 0xFF
        stamp = int(t * tick_per_s)
        for r in range(n_receivers):
            rep = CompactReport(tag, seq, rng.randrange(128), (stamp + rng.randrange(200)) & ((1 << 40) - 1),
                                rng.randrange(-3000, 3000), rng.randrange(-3000, 3000))
            per_rx[r].append((t + rng.uniform(50e-6, 600e-6), encode_frame(REPORT_MIN_ID, rep.encode())))
    reads: list[tuple[float, int, bytes]] = []
    for r, frames in enumerate(per_rx):
        frames.sort(key=lambda x: x[0])
        stream = b"".join(f for _, f in frames)
        # byte offset reached at each time: frame bytes arrive evenly from their arrival instant
        starts, offsets, off = [], [], 0
        for t, f in frames:
            starts.append(t)
            offsets.append(off)
            off += len(f)
        poll = rng.uniform(0, USB_POLL_S)
        done = 0
        j = 0
        end_t = frames[-1][0] + 1e-3 if frames else 0.0
        while done < len(stream) and poll <= end_t + USB_POLL_S:
            while j < len(frames) and starts[j] <= poll:
                j += 1
            if j:
                t0, f = frames[j - 1]
                reach = offsets[j - 1] + min(len(f), int((poll - t0) * WIRE_BYTES_PER_S))
                if reach > done:
                    reads.append((poll, r, stream[done:reach]))
                    done = reach
            poll += USB_POLL_S * rng.uniform(0.9, 1.1)
        if done < len(stream):
            reads.append((poll, r, stream[done:]))
    reads.sort(key=lambda x: x[0])
    return reads, n_blinks * n_receivers


def _pipeline(reads: list[tuple[float, int, bytes]], n_receivers: int, decoder_cls: type) -> tuple[float, int, int]:
    """Seconds spent, reports decoded and measurements assembled."""
    from xrloc_core.wire.assembler import BlinkAssembler
    from xrloc_core.wire.dw1000 import decode_report

    decoders = [decoder_cls() for _ in range(n_receivers)]
    asm = BlinkAssembler(n_receivers)
    add = asm.add
    n_rep = n_meas = 0
    t0 = time.perf_counter()
    for now, r, chunk in reads:
        for frame in decoders[r].feed(chunk):
            n_rep += 1
            n_meas += len(add(r, decode_report(frame.payload), now))
    n_meas += len(asm.flush(reads[-1][0] + 1.0))
    return time.perf_counter() - t0, n_rep, n_meas


def _decode_only(reads: list[tuple[float, int, bytes]], n_receivers: int, decoder_cls: type) -> float:
    from xrloc_core.wire.dw1000 import decode_report

    decoders = [decoder_cls() for _ in range(n_receivers)]
    t0 = time.perf_counter()
    for _, r, chunk in reads:
        for frame in decoders[r].feed(chunk):
            decode_report(frame.payload)
    return time.perf_counter() - t0


def coalesce(reads: list[tuple[float, int, bytes]], n_receivers: int, size_b: int = BURST_READ_B
             ) -> list[tuple[float, int, bytes]]:
    """The same bytes in ``size_b`` reads per receiver: a host catching up after a stall."""
    streams = [bytearray() for _ in range(n_receivers)]
    for _, r, chunk in reads:
        streams[r] += chunk
    out = []
    for r, data in enumerate(streams):
        out += [(0.0, r, bytes(data[k:k + size_b])) for k in range(0, len(data), size_b)]
    return out


def bench_wire(duration_s: float = 10.0, repeat: int = 3, n_receivers: int = 6, tags: int = 10,
               rate_hz: float = 100.0, baseline_fraction: float = 0.2, seed: int = 1) -> dict[str, Any]:
    """Run the benchmark; returns the figures (rates in reports per second)."""
    from xrloc_core.wire.min import MinDecoder, ReferenceMinDecoder

    if duration_s <= 0 or repeat < 1 or not 0 < baseline_fraction <= 1:
        raise ValueError("duration_s > 0, repeat >= 1 and 0 < baseline_fraction <= 1 are required")
    reads, n_reports = make_streams(n_receivers, tags, rate_hz, duration_s, seed)
    n_bytes = sum(len(c) for _, _, c in reads)
    part = reads[:max(1, int(len(reads) * baseline_fraction))]
    runs, decode_rates = [], []
    base_runs, fast_part_runs, base_dec, fast_part_dec = [], [], [], []
    # fast and baseline alternate within each round so that load from other processes hits both
    for _ in range(repeat):
        dt, n_rep, n_meas = _pipeline(reads, n_receivers, MinDecoder)
        if n_rep != n_reports:
            raise RuntimeError(f"decoder lost reports: {n_rep} of {n_reports}")
        runs.append(n_rep / dt)
        decode_rates.append(n_reports / _decode_only(reads, n_receivers, MinDecoder))
        dt, n_part, _ = _pipeline(part, n_receivers, ReferenceMinDecoder)
        base_runs.append(n_part / dt)
        dt, _, _ = _pipeline(part, n_receivers, MinDecoder)
        fast_part_runs.append(n_part / dt)
        base_dec.append(n_part / _decode_only(part, n_receivers, ReferenceMinDecoder))
        fast_part_dec.append(n_part / _decode_only(part, n_receivers, MinDecoder))
    burst_part = coalesce(part, n_receivers)
    burst_fast, burst_base = [], []
    for _ in range(repeat):
        burst_fast.append(n_part / _decode_only(burst_part, n_receivers, MinDecoder))
        burst_base.append(n_part / _decode_only(burst_part, n_receivers, ReferenceMinDecoder))
    best = max(runs)
    base_rate = max(base_runs)
    return {
        "receivers": n_receivers, "tags": tags, "rate_hz": rate_hz, "duration_s": duration_s,
        "reports": n_reports, "measurements": n_meas, "reads": len(reads),
        "mean_read_b": n_bytes / len(reads),
        "reports_per_s": best,
        "reports_per_s_median": statistics.median(runs),
        "decode_only_reports_per_s": max(decode_rates),
        "full_load_reports_per_s": FULL_LOAD_REPORTS_PER_S,
        "headroom_x": best / FULL_LOAD_REPORTS_PER_S,
        "target_headroom_x": TARGET_HEADROOM_X,
        "baseline_reports_per_s": base_rate,
        "speedup_vs_baseline_x": max(fast_part_runs) / base_rate,
        "baseline_decode_only_reports_per_s": max(base_dec),
        "decode_speedup_vs_baseline_x": max(fast_part_dec) / max(base_dec),
        "burst_decode_only_reports_per_s": max(burst_fast),
        "burst_baseline_decode_only_reports_per_s": max(burst_base),
        "burst_decode_speedup_vs_baseline_x": max(burst_fast) / max(burst_base),
        "repeat": repeat,
    }


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=10.0, metavar="S",
                        help="seconds of simulated traffic at the chosen load (default 10)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs; the best is reported")
    parser.add_argument("--tags", type=int, default=10, help="tags blinking (default 10)")
    parser.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="blink rate per tag")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="end with one JSON object on the last line")


def run(args: argparse.Namespace) -> int:
    r = bench_wire(args.duration, args.repeat, 6, args.tags, args.rate, seed=args.seed)
    print(f"xrloc bench wire: {r['receivers']} receivers, {r['tags']} tags x {r['rate_hz']:g} Hz, "
          f"{r['reports']} compact reports in {r['reads']} reads (mean {r['mean_read_b']:.1f} B)")
    print(f"  decode + assemble     {r['reports_per_s']:>12,.0f} reports/s  "
          f"(best of {r['repeat']}, median {r['reports_per_s_median']:,.0f})")
    print(f"  full load             {r['full_load_reports_per_s']:>12,.0f} reports/s  "
          f"-> headroom {r['headroom_x']:.1f}x (target {r['target_headroom_x']:.0f}x)")
    print(f"  decode only           {r['decode_only_reports_per_s']:>12,.0f} reports/s")
    print(f"  per-byte MIN baseline {r['baseline_reports_per_s']:>12,.0f} reports/s  "
          f"-> fast path {r['speedup_vs_baseline_x']:.2f}x faster, same run (same assembly)")
    print(f"    decode only         {r['baseline_decode_only_reports_per_s']:>12,.0f} reports/s  "
          f"-> fast decoder {r['decode_speedup_vs_baseline_x']:.2f}x faster")
    print(f"  4 KiB reads (catch-up after a stall), decode only: {r['burst_decode_only_reports_per_s']:,.0f}"
          f" vs per-byte {r['burst_baseline_decode_only_reports_per_s']:,.0f} reports/s "
          f"-> {r['burst_decode_speedup_vs_baseline_x']:.1f}x")
    if args.json:
        print(json.dumps(r, separators=(",", ":")))
    return 0
