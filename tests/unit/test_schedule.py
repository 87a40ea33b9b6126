"""The TDMA schedule: rate rounding, collision freedom, exact capacity refusals, drift arithmetic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.schedule import (
    BLINK_AIRTIME_S,
    CapacityError,
    DriftBudget,
    Schedule,
    ScheduleError,
    SlotMonitor,
    divisors,
    drift_s,
    guard_s,
    main_chain,
    max_sync_period_s,
    slot_deviation_s,
)

RATES_HZ = [1000, 500, 250, 200, 125, 100, 50, 40, 25, 20, 10, 8, 5, 4, 2, 1, 60, 30, 0.5, 3.3, 75]


def slot_sets(s: Schedule) -> dict[str, set[int]]:
    return {a.key: set(a.slots(s.superframe_slots)) for a in s}


def assert_consistent(s: Schedule) -> None:
    """Disjoint slot sets, every slot's owner agrees, counts add up."""
    sets = slot_sets(s)
    seen: dict[int, str] = {}
    for key, slots in sets.items():
        a = s.get(key)
        assert 0 <= a.slot < a.period_slots and s.superframe_slots % a.period_slots == 0
        assert len(slots) == s.superframe_slots // a.period_slots
        for slot in slots:
            assert slot not in seen, f"slot {slot} shared by {seen[slot]} and {key}"
            seen[slot] = key
    assert sum(len(v) for v in sets.values()) == s.used_slots <= s.superframe_slots
    for slot in range(s.superframe_slots):
        assert s.owner(slot) == seen.get(slot)


def has_free_class(s: Schedule, period: int) -> bool:
    """Brute force: some offset whose every slot is unowned."""
    return any(all(s.owner(o + k * period) is None for k in range(s.superframe_slots // period))
               for o in range(period))


def test_divisors_of_the_superframe():
    assert divisors(1000) == [1, 2, 4, 5, 8, 10, 20, 25, 40, 50, 100, 125, 200, 250, 500, 1000]
    assert divisors(1) == [1]
    assert divisors(16) == [1, 2, 4, 8, 16]
    assert main_chain(1000) == [1, 2, 10, 20, 100, 200, 1000]
    assert main_chain(40) == [1, 2, 10, 20, 40] and main_chain(7) == [1, 7] and main_chain(1) == [1]
    assert Schedule().priority[:5] == [2, 10, 20, 100, 200]


@pytest.mark.parametrize("asked, granted, period", [
    (100, 100, 10), (1, 1, 1000), (1000, 1000, 1), (60, 100, 10), (30, 40, 25), (0.2, 1, 1000),
    (99.99, 100, 10), (100.0000000001, 100, 10), (101, 125, 8), (7, 8, 125), (501, 1000, 1),
])
def test_rates_round_up_to_a_divisor_period(asked, granted, period):
    g = Schedule().grant(asked)
    assert (g.rate_hz, g.period_slots, g.requested_rate_hz) == (granted, period, asked)
    assert g.rate_hz >= asked * (1 - 1e-9)


@pytest.mark.parametrize("bad", [0, -5, math.nan, math.inf, "fast", None, 1001, 5000])
def test_bad_rates_are_refused_clearly(bad):
    with pytest.raises(ScheduleError):
        Schedule().allocate("t", bad)


def test_ten_tags_at_100_hz_fill_it_and_the_eleventh_is_refused():
    s = Schedule()
    allocs = [s.allocate(f"tag{i}", 100) for i in range(10)]
    assert sorted(a.slot for a in allocs) == list(range(10))
    assert s.free_slots == 0 and s.max_free_rate_hz() == 0
    with pytest.raises(CapacityError) as err:
        s.allocate("tag10", 1)
    e = err.value
    assert (e.requested_rate_hz, e.rate_hz, e.period_slots, e.free_slots, e.max_free_rate_hz) == (1, 1, 1000, 0, 0)
    assert "1 Hz" in str(e) and "0 of 1000 slots are free" in str(e)
    assert len(s) == 10 and "tag10" not in s
    assert_consistent(s)


def test_thousand_tags_at_1_hz_fit_exactly():
    s = Schedule()
    for i in range(1000):
        s.allocate(f"t{i}", 1)
    assert s.free_slots == 0
    with pytest.raises(CapacityError):
        s.allocate("one-more", 1)
    assert_consistent(s)


def test_slow_tags_leave_room_for_fast_ones():
    """Lowest-offset packing would spread 100 slow tags over every class mod 10 and refuse 100 Hz."""
    s = Schedule()
    for i in range(100):
        s.allocate(f"slow{i}", 1)
    for i in range(9):
        s.allocate(f"fast{i}", 100)
    assert s.free_slots == 0
    assert_consistent(s)


def test_incompatible_periods_are_refused_although_slots_are_free():
    s = Schedule()
    s.allocate("half", 500)  # period 2
    with pytest.raises(CapacityError) as err:
        s.allocate("fifth", 200)  # period 5: gcd 1, always shares a slot
    assert err.value.free_slots == 500 and err.value.max_free_rate_hz == 500
    s.allocate("quarter", 250)
    assert_consistent(s)


def test_capacity_error_names_the_fastest_free_rate():
    s = Schedule()
    for i in range(9):
        s.allocate(f"t{i}", 100)
    s.allocate("x", 50)
    with pytest.raises(CapacityError) as err:
        s.allocate("y", 100)
    assert err.value.free_slots == 50 and err.value.max_free_rate_hz == 50
    assert "50 Hz" in str(err.value)


def test_reallocate_changes_rate_or_moves_and_failure_changes_nothing():
    s = Schedule()
    a = s.allocate("a", 100)
    b = s.allocate("b", 10)
    moved = s.reallocate("a", move=True)
    assert moved.period_slots == 10 and moved.slot != a.slot
    faster = s.reallocate("b", 100)
    assert faster.period_slots == 10 and faster.rate_hz == 100
    assert s.reallocate("b") == faster  # same rate, no move: unchanged
    for i in range(8):
        s.allocate(f"f{i}", 100)
    before = slot_sets(s)
    with pytest.raises(CapacityError):
        s.reallocate("a", 200)
    with pytest.raises(CapacityError):
        s.reallocate("a", move=True)  # full: nowhere else to go
    assert slot_sets(s) == before
    assert_consistent(s)


def test_place_restores_exactly_and_refuses_overlap():
    s = Schedule()
    s.place("a", 3, 10)
    assert s.get("a").rate_hz == 100 and s.owner(993) == "a"
    with pytest.raises(ScheduleError, match="overlaps"):
        s.place("b", 13, 20)
    with pytest.raises(ScheduleError):
        s.place("b", 3, 7)  # 7 does not divide 1000
    with pytest.raises(ScheduleError):
        s.place("b", 10, 10)
    s.place("a", 4, 10)  # moving itself is fine
    assert s.owner(3) is None and s.owner(4) == "a"
    assert_consistent(s)


def test_free_returns_slots_and_unknown_keys_are_errors():
    s = Schedule()
    s.allocate("a", 100)
    assert s.free("a").period_slots == 10 and s.used_slots == 0
    with pytest.raises(ScheduleError):
        s.free("a")
    with pytest.raises(ScheduleError):
        s.reallocate("a")
    s.allocate("b", 1)
    with pytest.raises(ScheduleError):
        s.allocate("b", 1)


def test_repack_defragments_after_frees():
    s = Schedule()
    # Fill with 1 Hz tags, then free a scattered set worth 10 ms of every superframe.
    for i in range(1000):
        s.allocate(f"t{i}", 1)
    slot_of = {a.key: a.slot for a in s}
    for key in sorted(slot_of, key=slot_of.get)[::100][:10]:
        s.free(key)
    for key in [k for k, v in slot_of.items() if v % 10 != 0][:90]:
        s.free(key)
    assert s.free_slots == 100
    if has_free_class(s, 10):
        pytest.skip("frees happened to leave a whole class")
    with pytest.raises(CapacityError):
        s.allocate("fast", 100)
    plan = s.plan_repack([("fast", 100)])
    assert plan is not None and plan["fast"].period_slots == 10
    changed = s.apply(plan)
    assert "fast" in {a.key for a in changed} and s.free_slots == 0
    assert_consistent(s)


def test_repack_can_make_room_for_a_rate_change():
    s = Schedule()
    for i in range(9):
        s.place(f"f{i}", i, 10)
    # Three 10 Hz tags in the last class mod 10, one in each half of it mod 20: no whole class
    # mod 20 is left for 'a' to speed up to 50 Hz in place, though 80 slots are free.
    s.place("b", 9, 100)
    s.place("d", 19, 100)
    s.place("a", 29, 100)
    with pytest.raises(CapacityError):
        s.reallocate("a", 50)
    plan = s.plan_repack(rates={"a": 50})
    assert plan is not None and plan["a"].period_slots == 20
    moved = {c.key for c in s.apply(plan)}
    assert "a" in moved and len(moved) <= 2  # 'a' and at most one of the others
    assert s.get("a").rate_hz == 50 and s.free_slots == 1000 - 900 - 50 - 20
    assert s.plan_repack(rates={"a": 100}) is None  # 900 + 100 + 20 slots do not fit
    with pytest.raises(ScheduleError):
        s.plan_repack(rates={"ghost": 1})
    assert_consistent(s)


def test_repack_reports_impossible_and_keeps_settled_tags():
    s = Schedule()
    s.allocate("half", 500)
    assert s.plan_repack([("fifth", 200)]) is None
    plan = s.plan_repack([("q", 250)])
    assert plan["half"] == s.get("half")


ops = st.lists(st.tuples(st.sampled_from(["add", "remove", "rerate", "move", "repack"]),
                         st.integers(0, 14), st.sampled_from(RATES_HZ)), max_size=60)


@settings(max_examples=150, deadline=None)
@given(ops, st.sampled_from([1000, 100, 40]))
def test_any_sequence_keeps_slots_disjoint_and_refuses_only_when_full(seq, frame):
    s = Schedule(frame)
    for op, k, rate in seq:
        key = f"t{k}"
        if rate > s.rate_of(1):
            rate = s.rate_of(1)
        try:
            if op == "add" and key not in s:
                period = s.grant(rate).period_slots
                possible = has_free_class(s, period)
                try:
                    s.allocate(key, rate)
                    assert possible
                except CapacityError as e:
                    assert not possible, "refused although a whole class was free"
                    assert e.free_slots == s.free_slots
            elif op == "remove" and key in s:
                s.free(key)
            elif op == "rerate" and key in s:
                before = slot_sets(s)
                try:
                    s.reallocate(key, rate)
                except CapacityError:
                    assert slot_sets(s) == before
            elif op == "move" and key in s:
                before = s.get(key)
                try:
                    after = s.reallocate(key, move=True)
                    assert after.slot != before.slot
                except CapacityError:
                    assert s.get(key) == before
            elif op == "repack":
                plan = s.plan_repack()
                assert plan is not None  # the current set always fits
                s.apply(plan)
        finally:
            assert_consistent(s)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.sampled_from([1, 5, 10, 50, 100, 500, 1000]), max_size=80))
def test_one_divisor_chain_packs_perfectly(rates):
    """Periods 1000, 500, 100, 50, 10, 5, 2 divide each other: additions fail only when slots run out."""
    s = Schedule()
    for i, r in enumerate(rates):
        need = s.superframe_slots // s.grant(r).period_slots
        if need <= s.free_slots:
            s.allocate(f"t{i}", r)
        else:
            with pytest.raises(CapacityError):
                s.allocate(f"t{i}", r)
    assert_consistent(s)


def test_occupancy_summary():
    s = Schedule()
    s.allocate("a", 100)
    s.allocate("b", 1)
    occ = s.occupancy()
    assert occ["used_slots"] == 101 and occ["free_slots"] == 899 and occ["tags"] == 2
    assert occ["fraction"] == pytest.approx(0.101)
    assert occ["max_free_rate_hz"] == 500


def test_owner_at_time_in_superframe():
    s = Schedule()
    s.place("a", 7, 10)
    assert s.owner_at(0.0075) == "a" and s.owner_at(0.0171) == "a" and s.owner_at(0.0069) is None


# -- drift arithmetic (FACTS.md, paper section 5) -----------------------------------------------

def test_drift_figures_of_the_paper():
    assert drift_s(5, 100) == pytest.approx(500e-6)  # one clock: half a slot
    assert drift_s(-5, 100) == pytest.approx(500e-6)
    assert drift_s(5 + 5, 100) == pytest.approx(1e-3)  # tag and gateway opposite: a whole slot
    assert guard_s(1e-3, BLINK_AIRTIME_S) == pytest.approx(0.415e-3)
    with pytest.raises(ScheduleError):
        guard_s(1e-4, 2e-4)


def test_undisciplined_tags_need_syncs_every_40_s_and_disciplined_ones_last_100_s():
    b = DriftBudget()
    assert b.undisciplined_drift_s > b.guard_s  # 10 ppm for 100 s spills out of the slot
    assert b.max_undisciplined_period_s == pytest.approx((0.415e-3 - 50e-6) / 10e-6)
    assert b.holds and b.disciplined_drift_s == pytest.approx(0.5e-6 * 100 + 50e-6)
    assert b.max_disciplined_period_s > 600
    assert not DriftBudget(residual_ppm=10).holds
    assert max_sync_period_s(1e-4, 0) == math.inf and max_sync_period_s(1e-4, 5, 2e-4) == 0


def test_slot_deviation_wraps_into_the_period():
    slot_s = 1e-3
    frame0 = 12.345
    # Tag in slot 3 of period 10: centres at frame0 + 3.5 ms + k * 10 ms.
    for k in (0, 1, 57, 1234):
        centre = frame0 + 3.5e-3 + k * 10e-3
        assert slot_deviation_s(centre, frame0, 3, 10, slot_s) == pytest.approx(0, abs=1e-9)
        assert slot_deviation_s(centre + 2e-4, frame0, 3, 10, slot_s) == pytest.approx(2e-4, abs=1e-9)
        assert slot_deviation_s(centre + 1e-3, frame0, 3, 10, slot_s) == pytest.approx(1e-3, abs=1e-9)
        assert slot_deviation_s(centre - 1e-3, frame0, 3, 10, slot_s) == pytest.approx(-1e-3, abs=1e-9)
    dev = slot_deviation_s(np.float64(frame0 + 8.5e-3), frame0, 3, 10, slot_s)
    assert dev == pytest.approx(-5e-3, abs=1e-9) or dev == pytest.approx(5e-3, abs=1e-9)


# -- the slot monitor --------------------------------------------------------------------------

def blink_times(slot, period, n, *, t0_gw=0.0, rx_offset=3.21, rx_ppm=0.0, tag_offset_s=0.0, slot_s=1e-3):
    """Receiver times of ``n`` blinks centred in ``slot`` every ``period`` slots of gateway time,
    seen on a receiver clock ``rx_offset`` ahead and ``rx_ppm`` fast."""
    k0 = math.ceil((t0_gw / slot_s - slot - 0.5) / period)
    gw = (slot + 0.5 + (k0 + np.arange(n)) * period) * slot_s + tag_offset_s
    return rx_offset + gw * (1 + rx_ppm * 1e-6)


def run_tags(mon, tags, duration_s, *, rx_ppm=0.0, drop=lambda key, k: False, shift=lambda key, t: 0.0):
    """Feed interleaved blinks of ``tags`` {key: (slot, period)}; returns the events."""
    streams = []
    for key, (slot, period) in tags.items():
        n = int(duration_s / (period * 1e-3))
        for k, t in enumerate(blink_times(slot, period, n, rx_ppm=rx_ppm)):
            streams.append((t, key, k))
    streams.sort()
    events = []
    for t, key, k in streams:
        if drop(key, k):
            continue
        events += mon.observe(key, k % 256, t + shift(key, t))
    return events


@pytest.mark.parametrize("rx_ppm", [-10.0, 0.0, 7.5])
def test_monitor_confirms_punctual_tags_and_follows_the_receiver_clock(rx_ppm):
    mon = SlotMonitor()
    tags = {f"t{i}": (i, 10) for i in range(6)} | {"slow": (13, 100)}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    # 40 s at 10 ppm is 400 us of receiver drift: more than the tolerance if it were not followed.
    events = run_tags(mon, tags, 40.0, rx_ppm=rx_ppm)
    assert {e.key for e in events if e.kind == "confirmed"} == set(tags)
    assert [e for e in events if e.kind != "confirmed"] == []
    assert mon.settled and all(abs(mon.residual_s(k)) < 20e-6 for k in tags)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_monitor_flags_a_tag_leaving_its_slot(seed):
    rng = np.random.default_rng(seed)
    mon = SlotMonitor()
    tags = {f"t{i}": (int(s), 10) for i, s in enumerate(rng.permutation(10)[:5])}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    bad = f"t{int(rng.integers(5))}"
    jump = float(rng.choice([-1, 1])) * rng.uniform(0.3e-3, 0.45e-3)
    events = run_tags(mon, tags, 4.0, rx_ppm=rng.uniform(-10, 10),
                      shift=lambda key, t: jump if key == bad and t > 5.21 else 0.0)
    drift = [e for e in events if e.kind == "drift"]
    assert drift and {e.key for e in drift} == {bad}
    assert all(abs(e.residual_s - jump) < 30e-6 and not e.wrong_slot for e in drift)


def test_monitor_says_wrong_slot_for_a_whole_slot_off():
    mon = SlotMonitor()
    tags = {"a": (2, 10), "b": (4, 10), "c": (6, 10)}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    events = run_tags(mon, tags, 3.0, shift=lambda key, t: 1e-3 if key == "b" and t > 4.5 else 0.0)
    drift = [e for e in events if e.kind == "drift"]
    assert drift and all(e.key == "b" and e.wrong_slot and e.residual_s == pytest.approx(1e-3) for e in drift)


def test_monitor_gives_no_verdict_before_it_settled():
    mon = SlotMonitor(recentre_period_s=0.5)
    mon.expect("a", 3, 10)
    ts = blink_times(3, 10, 30)  # 0.3 s: less than one window
    events = []
    for k, t in enumerate(ts):
        events += mon.observe("a", k, t + (0.4e-3 if k > 10 else 0.0))
    assert events == [] and not mon.settled


@pytest.mark.parametrize("loss_every", [2, 3, 4])
def test_monitor_counts_sequence_gaps_across_the_wrap(loss_every):
    mon = SlotMonitor(loss_window_s=2.0, loss_threshold=0.2, loss_min=10)
    tags = {"a": (0, 10), "b": (5, 10)}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    # a loses every n-th blink from k = 300 on (past the 8-bit sequence wrap); b loses none.
    events = run_tags(mon, tags, 6.0, drop=lambda key, k: key == "a" and k > 300 and k % loss_every == 0)
    loss = [e for e in events if e.kind == "loss"]
    assert loss and {e.key for e in loss} == {"a"}
    # The first window still holds the clean blinks from before the losses started.
    assert all(0.2 < e.loss_fraction <= 1 / loss_every + 0.05 for e in loss)
    assert loss[-1].loss_fraction == pytest.approx(1 / loss_every, abs=0.05)
    assert len(loss) >= 3


def test_monitor_ignores_rare_losses_and_unknown_tags():
    mon = SlotMonitor()
    mon.expect("a", 0, 10)
    events = run_tags(mon, {"a": (0, 10)}, 10.0, drop=lambda key, k: k % 20 == 7)  # 5 %
    assert [e.kind for e in events] == ["confirmed"]
    assert mon.observe("stranger", 1, 1.0) == []
    mon.forget("a")
    assert not mon.watching("a") and mon.observe("a", 1, 99.0) == []


@pytest.mark.parametrize("ppm", [-20.0, 15.0])
def test_monitor_catches_a_slow_drift_when_it_crosses_the_tolerance(ppm):
    """One tag's clock discipline failed: it drifts ``ppm`` against the others (and the receivers)."""
    mon = SlotMonitor()
    tags = {f"t{i}": (2 * i, 10) for i in range(5)}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    events = run_tags(mon, tags, 20.0, rx_ppm=3.0, shift=lambda key, t: ppm * 1e-6 * (t - 3.21) if key == "t3" else 0.0)
    drift = [e for e in events if e.kind == "drift"]
    assert drift and {e.key for e in drift} == {"t3"}
    first = drift[0]
    # It fires as the offset passes 0.25 ms (at 20 ppm: 12.5 s), not long before or after.
    assert 0.25e-3 <= abs(first.residual_s) < 0.27e-3 and np.sign(first.residual_s) == np.sign(ppm)


def test_monitor_sees_losses_of_slow_tags_too():
    mon = SlotMonitor(loss_window_s=2.0)
    tags = {"slow": (7, 1000), "fast": (3, 10)}
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    events = run_tags(mon, tags, 80.0, drop=lambda key, k: key == "slow" and k > 20 and k % 3 == 0)
    assert {e.key for e in events if e.kind == "loss"} == {"slow"}


def test_monitor_with_slow_tags_keeps_the_common_offset_on_the_majority():
    mon = SlotMonitor()
    tags = {f"s{i}": (250 * i + 1, 1000) for i in range(4)}  # four 1 Hz tags, spread over the second
    for key, (slot, period) in tags.items():
        mon.expect(key, slot, period)
    blinks = sorted((t, key, k) for key, (slot, period) in tags.items()
                    for k, t in enumerate(blink_times(slot, period, 30, rx_ppm=-6.0)))
    good, events = [], []
    for t, key, k in blinks:
        off = 0.4e-3 if key == "s2" and t > 15.0 else 0.0
        events += mon.observe(key, k, t + off)
        if key != "s2" and mon.settled:
            good.append(abs(mon.residual_s(key)))
    assert {e.key for e in events if e.kind == "drift"} == {"s2"}
    # The punctual majority never looks off because of the one that is: every window holds all four.
    assert max(good) < 30e-6
