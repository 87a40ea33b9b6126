"""Medium access in the simulated room: unscheduled tags collide in bursts, the MAC removes collisions."""

import numpy as np
import pytest

from xrloc_core.geometry import paper_setup
from xrloc_core.sim import trajectory as tr
from xrloc_core.sim.controller import ReferenceController, period_for_rate
from xrloc_core.sim.engine import BlinkTruth, RoomConfig, RoomSimulation
from xrloc_core.sim.messages import SLOT_S, SlotAssign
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
    late = _run(sim, 45.0, None)  # the controller stops; slots expire after the timeout
    assert late[-1].slot is None
    assert period_for_rate(50.0) == 20


def test_slot_assignment_validates_fields():
    with pytest.raises(ValueError):
        SlotAssign(1, 10, 10)
    with pytest.raises(ValueError):
        SlotAssign(1, 0, 0)
    with pytest.raises(ValueError, match="low byte"):
        RoomConfig(SETUP, (TagSpec("a", 0x100, tr.static((1, 1))), TagSpec("b", 0x200, tr.static((1, 1)))))
