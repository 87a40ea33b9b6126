"""Onboarding: short ids, join rounds, batched accepts (pure), and the MAC study in the simulated room."""

from __future__ import annotations

import argparse
import json

import pytest

from server.bench import mac as bench_mac
from xrloc_core.onboarding import (
    JOIN_GAP_S,
    AcceptPlan,
    Onboarding,
    RoundPlan,
    ShortIds,
    join_slot_s,
)
from xrloc_core.schedule import Schedule
from xrloc_core.sim.controller import mac_study
from xrloc_core.wire.airtime import lora_airtime_s
from xrloc_core.wire.mac import ACCEPT_MAX, SHORT_ID_MAX_COMPACT

EUI = 0x70B3D59000000000


def _ob(**kw) -> Onboarding:
    return Onboarding(Schedule(), airtime=lora_airtime_s, **kw)


def test_join_slot_is_the_request_airtime_plus_guard_in_whole_ms():
    assert lora_airtime_s(16) == pytest.approx(0.051456, abs=1e-6)
    assert join_slot_s(lora_airtime_s) == pytest.approx(0.054)


def test_short_ids_keep_the_factory_address_when_free():
    ids = ShortIds(16)
    assert ids.take(EUI + 0x1234) == 0x1234
    assert ids.take(EUI + 0x1234) == 0x1234                 # the same tag again
    assert ids.take(0xAB00000000001234, avoid={1}) == 2     # taken: lowest free id nobody blinks with
    narrow = ShortIds(8)
    assert narrow.take(EUI + 0x0155) == 0x55
    for i in range(1, 300):
        narrow.take(i << 8)                                 # factory byte 0 is no id
    assert len(narrow.owner) == SHORT_ID_MAX_COMPACT and narrow.take(0xFFFF00) is None


def test_a_round_polls_heard_addresses_then_accepts_in_batches_of_15():
    ob = _ob(poll_round=50, poll_settle_s=0.2)
    for a in range(1, 21):
        ob.address_heard(a, 0.0)
    assert ob.next_downlink(0.1) is None                    # more may be coming: settle first
    plan = ob.next_downlink(0.25)
    assert isinstance(plan, RoundPlan) and plan.polled == tuple(range(1, 21)) and plan.open_slots == 2
    ob.sent(plan, 0.25, 0.1)
    end = 0.35 + JOIN_GAP_S + 22 * plan.slot_s + JOIN_GAP_S
    assert ob.listening_until() == pytest.approx(end)
    assert ob.next_downlink(end - 0.01) is None             # the gateway listens during the round
    for a in range(1, 21):
        assert ob.join_heard(EUI + a, 1.0, 0.4 + a * 0.054) is not None
    first = ob.next_downlink(end)
    assert isinstance(first, AcceptPlan) and len(first.tags) == ACCEPT_MAX
    ob.sent(first, end, 0.37)
    second = ob.next_downlink(end + 0.4)
    assert len(second.tags) == 5
    ob.sent(second, end + 0.4, 0.16)
    assert ob.next_downlink(end + 0.6) is None
    # short ids are the factory addresses; slots are disjoint
    assert sorted(g.short_id for g in ob.tags.values()) == list(range(1, 21))
    assert len({g.alloc.slot for g in ob.tags.values()}) == 20


def test_unconfirmed_accepts_repeat_and_confirmed_ones_do_not():
    ob = _ob(assign_retry_s=1.0)
    ob.join_heard(EUI + 1, 100.0, 0.0)
    ob.join_heard(EUI + 2, 100.0, 0.0)
    plan = ob.next_downlink(0.0)
    ob.sent(plan, 0.0, 0.1)
    ob.confirmed(EUI + 1)
    assert ob.next_downlink(1.0) is None                    # retry after 1 s + two blink periods
    again = ob.next_downlink(1.2)
    assert [g.eui for g in again.tags] == [EUI + 2]
    ob.sent(again, 1.2, 0.08)
    assert ob.counters.repeats == 1


def test_a_known_tag_asking_again_is_answered_at_once():
    ob = _ob()
    ob.join_heard(EUI + 7, 10.0, 0.0)
    ob.sent(ob.next_downlink(0.0), 0.0, 0.08)
    ob.confirmed(EUI + 7)
    assert ob.next_downlink(5.0) is None
    ob.join_heard(EUI + 7, 10.0, 6.0)                       # it lost its slot (released, rebooted)
    assert [g.eui for g in ob.next_downlink(6.0).tags] == [EUI + 7]


def test_assigned_addresses_are_never_polled_and_silent_ones_are_forgotten():
    ob = _ob(poll_settle_s=0.0)
    ob.join_heard(EUI + 3, 1.0, 0.0)
    ob.sent(ob.next_downlink(0.0), 0.0, 0.08)
    ob.confirmed(EUI + 3)
    ob.address_heard(3, 0.5)                                # the joining tag still blinks its address
    ob.address_heard(9, 0.5)
    assert ob.next_downlink(0.6).polled == (9,)
    ob.address_heard(11, 1.0)
    assert ob.next_downlink(10.0) is None                   # 11 unheard for 9 s: gone


def test_full_schedule_refuses_the_join():
    ob = _ob()
    for i in range(10):
        assert ob.join_heard(EUI + 1 + i, 100.0, 0.0) is not None
    assert ob.join_heard(EUI + 99, 1.0, 0.0) is None and ob.counters.refused == 1


# -- the simulated room ---------------------------------------------------------------------------

def test_ten_tags_at_100_hz_join_within_two_seconds_and_then_lose_nothing():
    s = mac_study(10, 100.0, 20.0, mac=True, seed=3)
    assert s.joined == 10 and s.join_s_max < 2.0
    assert s.success_pct > 99.5 and min(s.per_tag.values()) > 0.99
    off = mac_study(10, 100.0, 20.0, mac=False, seed=3)
    assert off.success_pct < 90.0                           # unscheduled: burst collisions
    assert [b for b, _, _ in s.over_time[:3]] == [0.0, 1.0, 2.0]


def test_two_hundred_tags_need_several_rounds_with_16_bit_addresses():
    s = mac_study(200, 2.0, 45.0, mac=True, seed=4, address_bits=16)
    ob = s.onboarding
    assert s.joined == 200 and ob["rounds"] >= 4 and ob["refused"] == 0
    # four rounds of 50: about 4.2 s each (docs/mac.md), plus the first few seconds of listening
    assert s.join_s_max < 30.0
    assert s.success_pct > 99.5


def test_bench_mac_prints_one_json_object_last(capsys):
    parser = argparse.ArgumentParser()
    bench_mac.configure(parser)
    assert bench_mac.run(parser.parse_args(["--tags", "4", "--rate", "20", "--minutes", "0.2", "--json"])) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["tags"] == 4 and doc["rate_hz"] == 20.0
    assert doc["with"]["joined"] == 4 and doc["with"]["success_pct"] > 99.0
    assert set(doc["with"]) >= {"success_pct", "joined", "join_s_p95"} and "success_pct" in doc["without"]
    assert bench_mac.run(parser.parse_args(["--tags", "0"])) == 2


def test_the_superframe_holds_exactly_1000_tags_at_1_hz_with_16_bit_ids():
    ob = _ob(address_bits=16)
    for i in range(1000):
        assert ob.join_heard(EUI + 0x100 + i, 1.0, 0.0) is not None
    assert len({g.alloc.slot for g in ob.tags.values()}) == 1000
    assert len({g.short_id for g in ob.tags.values()}) == 1000
    assert max(g.short_id for g in ob.tags.values()) > SHORT_ID_MAX_COMPACT   # beyond the 8-bit report
    assert ob.join_heard(EUI + 5000, 1.0, 0.0) is None and ob.counters.refused == 1
