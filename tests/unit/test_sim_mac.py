"""Medium access in the simulated room: unscheduled tags collide in bursts, the MAC removes collisions."""

import numpy as np
import pytest

from xrloc_core.geometry import paper_setup
from xrloc_core.sim import trajectory as tr
from xrloc_core.sim.controller import ReferenceController, period_for_rate
from xrloc_core.sim.engine import BlinkTruth, RoomConfig, RoomSimulation, TxDoneOutput, UplinkOutput
from xrloc_core.sim.messages import SLOT_S, Release, SlotAssign, TimeSync
from xrloc_core.sim.tag import TagSpec

SETUP = paper_setup()


def _tags(n, rate_hz=100.0, seed=0):
    rng = np.random.default_rng(seed)
    return tuple(TagSpec(f"t{i}", 0x70B3D50000000000 + i, tr.walk(SETUP.room, rng, 400.0), rate_hz)
                 for i in range(n))


def _run(sim, duration_s, controller=None, step_s=0.25, after_s=0.0):
    truths, t = [], 0.0
    while t < duration_s:
        t += step_s
        outs = sim.run_until(t)
        if controller is not None:
            controller.step(outs)
        truths += [o for o in outs if isinstance(o, BlinkTruth) and o.t >= after_s]
    return truths


def _per_tag(truths):
    ok = {}
    for b in truths:
        ok.setdefault(b.tag, []).append(bool(b.received.any()))
    return {k: np.array(v) for k, v in ok.items()}


def test_unscheduled_tags_collide_in_long_bursts():
    means, spreads, after_loss, losses = [], [], [], []
    for seed in (1, 2, 3, 4):
        sim = RoomSimulation(RoomConfig(SETUP, _tags(10, seed=seed), reports=False), seed=seed)
        per = _per_tag(_run(sim, 60.0))
        rates = {k: v.mean() for k, v in per.items()}
        means.append(np.mean(list(rates.values())))
        spreads.append(max(rates.values()) - min(rates.values()))
        for v in per.values():
            lost = ~v
            losses.append(lost.mean())
            if lost[:-1].sum() > 20:
                after_loss.append(lost[1:][lost[:-1]].mean())
        assert all(len(v) == pytest.approx(6000, abs=2) for v in per.values())  # 100 Hz each, never Poisson
    # Pure ALOHA at G = 0.17 gives 71 %; the paper measured 76 % mean over 10 tags.
    assert 0.65 < np.mean(means) < 0.85
    # Wide per-tag spread (paper: 56-87 % over 30 min; over one minute it is wider still).
    assert min(spreads) > 0.2
    # Bursts: a lost blink is followed by another loss far more often than losses occur at all.
    assert np.mean(after_loss) > 0.9
    assert np.mean(after_loss) > 3 * np.mean(losses)


@pytest.mark.parametrize("seed", [5, 6])
def test_mac_with_distinct_slots_delivers_nearly_everything(seed):
    cfg = RoomConfig(SETUP, _tags(10, seed=seed), mac=True, reports=False)
    sim = RoomSimulation(cfg, seed=seed)
    ctl = ReferenceController(sim, sync_period_s=30.0)
    truths = _run(sim, 70.0, ctl, after_s=15.0)
    per = _per_tag(truths)
    assert len(per) == 10
    total = np.concatenate(list(per.values()))
    assert total.mean() > 0.995
    assert all(v.mean() > 0.99 for v in per.values())
    slotted = np.mean([b.slot is not None for b in truths])
    assert slotted > 0.99
    # Distinct slots were handed out.
    offsets = {a.offset_slots for a in ctl.assigned.values()}
    assert len(offsets) == 10


def test_synced_tag_hits_the_centre_of_its_slot_despite_20_ppm():
    spec = TagSpec("a", 0x42, tr.static((1.5, 1.5), 400.0), 100.0, ppm=10.0)
    cfg = RoomConfig(SETUP, (spec,), mac=True, reports=False, gateway_ppm_max=0.0,
                     tag_drift_ppm_per_sqrt_s=0.0)
    sim = RoomSimulation(cfg, seed=3)
    sim.gateway_clock = type(sim.gateway_clock)(-10.0)  # gateway 20 ppm slower than the tag
    ctl = ReferenceController(sim, sync_period_s=100.0)
    truths = _run(sim, 250.0, ctl, after_s=15.0)
    assert truths and all(b.slot is not None for b in truths)
    centre = (SLOT_S - cfg.blink_airtime_s) / 2
    err = np.array([sim.gateway_clock.local(b.t) - (b.slot * SLOT_S + centre) for b in truths])
    # Undisciplined, 20 ppm over 100 s would be 2 ms: two whole slots. With the rate estimate the error is
    # the sync time-stamp jitter over the baseline (tens of us at worst), well inside the 415 us margin.
    assert np.max(np.abs(err)) < 150e-6
    assert np.median(np.abs(err)) < 20e-6


def test_lost_syncs_make_a_tag_fall_back_to_unscheduled_blinks():
    spec = TagSpec("a", 0x43, tr.static((1.0, 1.0), 100.0), 50.0)
    cfg = RoomConfig(SETUP, (spec,), mac=True, reports=False, sync_timeout_s=10.0)
    sim = RoomSimulation(cfg, seed=8)
    ctl = ReferenceController(sim, sync_period_s=5.0)
    early = _run(sim, 20.0, ctl)
    assert early[-1].slot is not None
    sent = sim.counters.uplinks_sent
    late = _run(sim, 45.0, None)  # the controller stops; slots expire after the timeout
    assert late[-1].slot is None
    assert sim.counters.uplinks_sent > sent  # and the tag asks to join again
    assert period_for_rate(50.0) == 20


def test_slot_assignment_validates_fields():
    with pytest.raises(ValueError):
        SlotAssign(1, 10, 10)
    with pytest.raises(ValueError):
        SlotAssign(1, 0, 0)
    with pytest.raises(ValueError, match="low byte"):
        RoomConfig(SETUP, (TagSpec("a", 0x100, tr.static((1, 1))), TagSpec("b", 0x200, tr.static((1, 1)))))


def _joins(cfg, seed, duration_s, busy_gateway=False):
    sim = RoomSimulation(cfg, seed=seed)
    t = next_tx = 0.0
    heard = 0
    while t < duration_s:
        t += 0.01
        outs = sim.run_until(t)
        heard += sum(isinstance(o, UplinkOutput) for o in outs)
        if busy_gateway and t >= next_tx:
            _, start = sim.gateway_transmit(TimeSync(), 200)  # back-to-back long downlinks: 0.33 s at SF7
            next_tx = start + sim.lora_airtime(200) - 0.05
    return heard, sim.counters


def test_the_gateway_hears_nothing_while_it_transmits():
    # without back-off (unanswered requests repeat every 2 s on average): the channel model alone
    cfg = RoomConfig(SETUP, _tags(3, seed=1), mac=True, reports=False, join_backoff_max_s=2.0)
    quiet, c_quiet = _joins(cfg, 2, 40.0)
    busy, c_busy = _joins(cfg, 2, 40.0, busy_gateway=True)
    assert c_quiet.uplinks_sent > 40 and quiet > 0.7 * c_quiet.uplinks_sent  # ALOHA at G = 0.07: 87 %
    # The gateway is on air all the time but for its 1 ms turnarounds: nearly every join is lost.
    assert busy < 0.05 * c_busy.uplinks_sent


def test_lora_loss_and_uplink_collisions_are_counted():
    lossy = RoomConfig(SETUP, _tags(2, seed=1), mac=True, reports=False, lora_loss_prob=1.0,
                       join_backoff_max_s=2.0)
    heard, c = _joins(lossy, 3, 10.0)
    assert heard == 0 and c.uplinks_sent > 5
    # Joins at random intervals are pure ALOHA: success exp(-2 G) at offered load G.
    for seed in (3, 4):
        crowded = RoomConfig(SETUP, _tags(10, seed=seed), mac=True, reports=False, join_interval_s=1.0,
                             join_backoff_max_s=1.0)
        heard, c = _joins(crowded, seed, 30.0)
        g = c.uplinks_sent * crowded.lora_airtime(16) / 30.0
        assert 0.3 < g < 0.6
        assert heard / c.uplinks_sent == pytest.approx(np.exp(-2 * g), abs=0.1)


def test_timed_downlinks_start_on_the_gateway_clock_or_are_refused():
    sim = RoomSimulation(RoomConfig(SETUP, _tags(1), mac=True, reports=False), seed=4)
    sim.run_until(1.0)
    g = sim.gateway_time()
    status, start = sim.gateway_transmit(TimeSync(), at_gateway_s=g + 0.3)
    assert status == "sent" and sim.gateway_clock.local(start) == pytest.approx(g + 0.3, abs=1e-9)
    assert sim.gateway_transmit(TimeSync(), at_gateway_s=g + 0.31)[0] == "busy"   # overlaps the first
    assert sim.gateway_transmit(TimeSync(), at_gateway_s=g - 0.5)[0] == "too_late"
    # A short immediate downlink fits in before the booked one; a 0.4 s one has to wait until after it.
    status, now_start = sim.gateway_transmit(TimeSync())
    assert status == "sent" and now_start == pytest.approx(1.0)
    _, after = sim.gateway_transmit(TimeSync(), 255)
    assert after >= start + sim.lora_airtime(20)
    outs = sim.run_until(3.0)
    done = [o for o in outs if isinstance(o, TxDoneOutput)]
    assert len(done) == 3 and all(o.message.gateway_time_s is not None for o in done)


def test_a_released_tag_rejoins_and_gets_its_slot_back():
    spec = TagSpec("a", 0x44, tr.static((1.2, 1.4), 100.0), 100.0)
    sim = RoomSimulation(RoomConfig(SETUP, (spec,), mac=True, reports=False), seed=9)
    ctl = ReferenceController(sim, sync_period_s=10.0)
    assert _run(sim, 12.0, ctl)[-1].slot is not None
    sim.gateway_transmit(Release(spec.eui))
    sent = sim.counters.uplinks_sent
    after = []
    t = 12.0
    while t < 20.0:
        t += 0.25
        outs = sim.run_until(t)
        after += [o for o in outs if isinstance(o, BlinkTruth)]
        if t > 13.0:  # the controller answers again from here on
            ctl.step(outs)
    assert any(b.slot is None for b in after)          # unscheduled while released
    assert sim.counters.uplinks_sent > sent            # asked to join again
    assert after[-1].slot is not None and after[-1].address == 0x44  # it keeps its factory address


@pytest.mark.parametrize("capture_db", [None, 6.0])
def test_two_tags_in_one_slot_collide_unless_one_captures_the_receivers(capture_db):
    near = TagSpec("near", 0x51, tr.static((1.5, 0.5), 100.0), 100.0)
    far = TagSpec("far", 0x52, tr.static((1.4, 2.8), 100.0), 100.0)
    sim = RoomSimulation(RoomConfig(SETUP, (near, far), mac=True, reports=False, capture_db=capture_db), seed=2)
    sim.run_until(0.5)
    for spec in (near, far):  # a broken controller: both get slot 3 of every 10
        sim.gateway_transmit(SlotAssign(spec.eui, 3, 10))
    sim.gateway_transmit(TimeSync())
    truths = [b for b in _run(sim, 4.0) if b.t > 1.0]
    assert all(b.slot is not None and b.collided for b in truths)
    per = _per_tag(truths)
    assert per["far"].mean() == 0.0
    # 15 dB apart: with a 6 dB capture margin the near tag keeps every receiver; without, it is lost too.
    assert per["near"].mean() == (1.0 if capture_db else 0.0)
    assert all(b.received.all() == bool(capture_db) for b in truths if b.tag == "near")
