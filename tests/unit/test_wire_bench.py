"""The wire benchmark's inputs and bookkeeping (no timings asserted: the figures are printed)."""

from __future__ import annotations

import argparse
import json

from server.bench import wire
from xrloc_core.wire.dw1000 import COMPACT_REPORT_B
from xrloc_core.wire.min import MinDecoder


def test_streams_are_realistic_usb_reads():
    reads, n_reports = wire.make_streams(duration_s=0.5, seed=3)
    assert n_reports == 6 * 500
    assert [t for t, _, _ in reads] == sorted(t for t, _, _ in reads)
    decoders = [MinDecoder() for _ in range(6)]
    split = 0
    frames = 0
    for _, r, chunk in reads:
        got = decoders[r].feed(chunk)
        frames += len(got)
        split += decoders[r].pending > 0
        assert all(len(f.payload) == COMPACT_REPORT_B for f in got)
    assert frames == n_reports
    assert all(d.stats.bytes_skipped == 0 and d.pending == 0 for d in decoders)
    assert split > 0  # some reads end inside a frame, as on a real port


def test_bench_wire_counts_every_report_and_blink(capsys):
    r = wire.bench_wire(duration_s=0.2, repeat=1, baseline_fraction=0.5)
    assert r["reports"] == 1200 and r["measurements"] == 200
    assert r["full_load_reports_per_s"] == 6000
    assert r["headroom_x"] == r["reports_per_s"] / 6000
    assert r["baseline_reports_per_s"] > 0 and r["speedup_vs_baseline_x"] > 0
    parser = argparse.ArgumentParser()
    wire.configure(parser)
    assert wire.run(parser.parse_args(["--duration", "0.1", "--repeat", "1", "--json"])) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    doc = json.loads(last)
    assert {"reports_per_s", "full_load_reports_per_s", "headroom_x", "baseline_reports_per_s",
            "burst_decode_only_reports_per_s"} <= set(doc)


def test_coalesced_reads_keep_every_byte_in_order():
    reads, n_reports = wire.make_streams(duration_s=0.2, seed=4)
    burst = wire.coalesce(reads, 6, size_b=1000)
    for r in range(6):
        assert b"".join(c for _, q, c in burst if q == r) == b"".join(c for _, q, c in reads if q == r)
    assert max(len(c) for _, _, c in burst) == 1000
