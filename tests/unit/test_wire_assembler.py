"""Blink assembly: complete, missing, duplicate, late, out-of-order, seq wrap, timeout, dead receivers."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from xrloc_core.constants import DW_TICK_S
from xrloc_core.wire.assembler import BlinkAssembler
from xrloc_core.wire.dw1000 import CompactReport, StampUnwrapper, carrier_phase, decode_full

TIMEOUT = 0.005


def rep(tag: int, seq: int, r: int, base: int = 10_000_000) -> CompactReport:
    # stamps differ per receiver and blink so every value can be traced back
    return CompactReport(tag, seq & 0xFF, (5 * r + seq) % 128, base + 1000 * seq + r, 100 + r, -50 + 3 * r)


def test_complete_blink_is_emitted_on_the_last_report():
    a = BlinkAssembler(6, TIMEOUT)
    out = []
    for r in range(6):
        assert out == []
        out = a.add(r, rep(3, 10, r), 1.0 + r * 1e-4)
    (m,) = out
    assert (m.tag, m.seq) == ("3", 10)
    np.testing.assert_allclose(m.toa, [(10_000_000 + 10_000 + r) * DW_TICK_S for r in range(6)])
    expected = [carrier_phase(100 + r, -50 + 3 * r, (5 * r + 10) % 128) for r in range(6)]
    np.testing.assert_allclose(m.phase, expected)
    assert m.t == pytest.approx(m.toa[0])
    assert m.extra["arrival_s"] == pytest.approx(1.0005)
    assert m.extra["first_arrival_s"] == 1.0 and m.extra["reason"] == "complete"
    assert a.stats.complete == 1 and a.pending == 0 and a.next_deadline() is None


def test_missing_receiver_times_out_with_nan():
    a = BlinkAssembler(6, TIMEOUT)
    for r in (0, 1, 2, 4, 5):
        assert a.add(r, rep(1, 0, r), 2.0) == []
    assert a.next_deadline() == pytest.approx(2.0 + TIMEOUT)
    assert a.expire(2.0 + TIMEOUT / 2) == []
    (m,) = a.expire(2.0 + TIMEOUT)
    assert math.isnan(m.toa[3]) and math.isnan(m.phase[3])
    assert np.isfinite(np.delete(m.toa, 3)).all() and m.n_toa == 5
    assert a.stats.timeouts == 1 and a.stats.partial == 1
    assert m.extra["reason"] == "timeout" and m.extra["emitted_s"] == pytest.approx(2.0 + TIMEOUT)


def test_add_also_returns_expired_blinks():
    a = BlinkAssembler(6, TIMEOUT)
    a.add(0, rep(1, 0, 0), 0.0)
    out = a.add(0, rep(2, 0, 0), 1.0)
    assert [(m.tag, m.seq) for m in out] == [("1", 0)]


def test_a_silent_receiver_stops_delaying_fixes():
    a = BlinkAssembler(6, TIMEOUT, dead_after=3)
    t = 0.0
    immediate = []
    for seq in range(8):
        t += 0.01
        out = []
        for r in (0, 1, 2, 3, 4):   # receiver 5 is silent
            out += a.add(r, rep(1, seq, r), t)
        out += a.expire(t)
        immediate.append(len(out) == 1)
        out += a.expire(t + TIMEOUT)
    # the first three blinks wait for the timeout, then receiver 5 is dead for this tag
    assert immediate == [False] * 3 + [True] * 5
    assert a.stats.timeouts == 3 and a.stats.early == 5
    assert a.alive_mask(1) == 0b011111
    # one report brings it back: the next blink waits for it again
    t += 0.01
    out = a.add(5, rep(1, 8, 5), t)
    assert a.alive_mask(1) == 0b111111
    for r in range(5):
        out += a.add(r, rep(1, 8, r), t)
    assert len(out) == 1 and out[0].n_toa == 6


def test_receiver_lost_is_not_waited_for():
    a = BlinkAssembler(6, TIMEOUT)
    a.receiver_lost(2)
    out = []
    for r in (0, 1, 3, 4, 5):
        out += a.add(r, rep(1, 0, r), 0.0)
    assert len(out) == 1 and math.isnan(out[0].toa[2]) and out[0].extra["reason"] == "alive"


def test_duplicates_are_dropped_and_counted():
    a = BlinkAssembler(6, TIMEOUT)
    a.add(0, rep(1, 5, 0), 0.0)
    first = a.add(1, rep(1, 5, 1), 0.0)
    dup = CompactReport(1, 5, 0, 123, 1, 1)   # same receiver, same blink, other values
    assert a.add(1, dup, 0.0001) == [] and first == []
    out = []
    for r in range(2, 6):
        out += a.add(r, rep(1, 5, r), 0.0002)
    assert a.stats.duplicates == 1
    assert out[0].toa[1] == pytest.approx((10_000_000 + 5000 + 1) * DW_TICK_S)


def test_late_report_after_emission_is_counted():
    a = BlinkAssembler(6, TIMEOUT)
    for r in range(5):
        a.add(r, rep(1, 7, r), 0.0)
    assert len(a.expire(0.1)) == 1
    assert a.add(5, rep(1, 7, 5), 0.1001) == []
    assert a.stats.late == 1 and a.pending == 0


def test_out_of_order_reports_across_blinks_and_tags():
    rng = random.Random(11)
    reports = [(r, rep(tag, seq, r)) for seq in range(6) for tag in (1, 2) for r in range(6)]
    # shuffle within a window of 10 reports: reports of neighbouring blinks interleave
    for k in range(0, len(reports) - 10, 5):
        window = reports[k:k + 10]
        rng.shuffle(window)
        reports[k:k + 10] = window
    a = BlinkAssembler(6, TIMEOUT)
    out = []
    for k, (r, x) in enumerate(reports):
        out += a.add(r, x, k * 1e-5)
    out += a.flush(1.0)
    by_tag: dict[str, list[int]] = {}
    for m in out:
        by_tag.setdefault(m.tag, []).append(m.seq)
    for seqs in by_tag.values():
        assert seqs == sorted(seqs)  # per-tag output in sequence order
    complete = [m for m in out if m.n_toa == 6]
    assert a.stats.complete == len(complete) and a.stats.emitted == len(out)
    # no report lost or duplicated: every report is in exactly one measurement or counted late
    assert sum(m.n_toa for m in out) + a.stats.late == len(reports)
    for m in complete:
        seq = m.seq
        np.testing.assert_allclose(m.toa, [(10_000_000 + 1000 * seq + r) * DW_TICK_S for r in range(6)])


def test_sequence_wrap_unwraps_monotonically():
    a = BlinkAssembler(2, TIMEOUT)
    seqs = []
    for k in range(600):
        for r in range(2):
            out = a.add(r, CompactReport(4, k & 0xFF, 0, 1000 * k + r, 1, 0), k * 0.01)
        seqs += [m.seq for m in out]
    assert seqs == list(range(600))


def test_sequence_jump_after_silence_is_forward():
    a = BlinkAssembler(1, TIMEOUT)
    a.add(0, CompactReport(4, 250, 0, 1, 1, 0), 0.0)
    (m,) = a.add(0, CompactReport(4, 200, 0, 2, 1, 0), 1.0)   # 206 blinks unheard, wrapped
    assert m.seq == 250 + 206
    # a step back within the window is a late report, not a jump
    assert a.add(0, CompactReport(4, 195, 0, 3, 1, 0), 1.01) == []
    assert a.stats.late == 1


def test_older_open_blink_is_flushed_before_a_newer_one():
    a = BlinkAssembler(3, TIMEOUT)
    a.add(0, rep(1, 0, 0), 0.0)          # blink 0 lacks receivers 1 and 2
    out = []
    for r in range(3):
        out += a.add(r, rep(1, 1, r), 0.001)
    assert [(m.seq, m.extra["reason"]) for m in out] == [(0, "flush"), (1, "complete")]
    assert a.stats.flushed == 1


def test_stamps_unwrap_across_the_40_bit_wrap_in_measurements():
    u = StampUnwrapper()
    a = BlinkAssembler(2, TIMEOUT, unwrapper=u)
    top = (1 << 40) - 10
    a.add(0, CompactReport(1, 0, 0, top, 1, 0), 0.0)
    (m,) = a.add(1, CompactReport(1, 0, 0, 20, 1, 0), 0.0)   # receiver 1 heard it after the wrap
    assert (m.toa[1] - m.toa[0]) / DW_TICK_S == pytest.approx(30, abs=1e-3)  # float64 at 17 s


def test_pending_is_bounded():
    a = BlinkAssembler(6, TIMEOUT, max_pending=50)
    for k in range(500):
        a.add(0, rep(k % 200, k, 0), 0.0)   # never completes, time does not move
        assert a.pending <= 50
    assert a.stats.overflow > 0


def test_full_reports_add_power_and_los():
    from tests.unit.test_wire_dw1000 import _full_wire
    full = decode_full(_full_wire(), diag_tag=3)
    a = BlinkAssembler(2, TIMEOUT)
    a.add(0, full, 0.0)
    (m,) = a.add(1, CompactReport(3, full.seq, 0, full.rx_stamp + 5, 1, 0), 0.0)
    assert m.extra["los"] == ["nlos", None]
    assert m.extra["fp_power_dbm"][0] == pytest.approx(full.fp_power_dbm())
    assert m.phase[0] == pytest.approx(full.phase)


def test_bad_arguments():
    with pytest.raises(ValueError):
        BlinkAssembler(0)
    with pytest.raises(ValueError):
        BlinkAssembler(6, timeout_s=0)
    a = BlinkAssembler(6)
    with pytest.raises(ValueError):
        a.add(6, rep(1, 0, 0), 0.0)


def test_a_straggler_that_fell_behind_is_waited_for_again():
    a = BlinkAssembler(6, TIMEOUT, dead_after=2)
    t = 0.0
    # a stall: receiver 5's reports of blinks 0 and 1 come after the blinks were emitted
    for seq in (0, 1):
        t += 0.01
        for r in range(5):
            a.add(r, rep(1, seq, r), t)
        a.expire(t + TIMEOUT)
    assert a.alive_mask(1) == 0b011111  # dead for this tag after two misses
    assert a.add(5, rep(1, 0, 5), t + 2 * TIMEOUT) == []
    assert a.stats.late == 1
    assert a.alive_mask(1) == 0b111111  # its late report shows it is alive
    # so the next blink waits for it and comes out complete instead of early without it
    t += 0.01
    out = []
    for r in range(5):
        out += a.add(r, rep(1, 2, r), t)
    assert out == []
    out += a.add(5, rep(1, 2, 5), t + 0.001)
    assert len(out) == 1 and out[0].n_toa == 6
