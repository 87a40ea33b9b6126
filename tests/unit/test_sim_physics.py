"""The engine's scalar physics against the numpy reference: the same seed gives the same room."""

import dataclasses

import numpy as np
import pytest

from xrloc_core.model import HardwareBias
from xrloc_core.sim import trajectory as tr
from xrloc_core.sim.blinks import Impairments
from xrloc_core.sim.channel import ChannelModel
from xrloc_core.sim.engine import BlinkTruth, ReceiverOutput, RoomSimulation
from xrloc_core.sim.physics import PathCursor, _interp
from xrloc_core.sim.scenario import Scenario, room_config


def _run(cfg, seed, physics, until=1.5):
    sim = RoomSimulation(cfg, seed=seed, physics=physics)
    out = []
    t = 0.0
    while t < until:  # in steps, as the emulator runs it
        t += 0.003
        out += sim.run_until(t)
    return sim, out


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert type(x) is type(y)
        if isinstance(x, ReceiverOutput):
            assert x.t == y.t
            for f in x.report._fields:
                va, vb = getattr(x.report, f), getattr(y.report, f)
                assert np.array_equal(va, vb) if f == "cir" else va == vb, f
        elif isinstance(x, BlinkTruth):
            assert (x.t, x.tag, x.seq, x.collided, x.slot, x.rx_time_s, x.address) == \
                (y.t, y.tag, y.seq, y.collided, y.slot, y.rx_time_s, y.address)
            assert np.array_equal(x.position, y.position) and np.array_equal(x.received, y.received)
        else:
            assert x == y


BIAS = HardwareBias.from_deg_mm(np.linspace(0, 250, 6), np.linspace(0.09, 1.0, 6), np.linspace(0.74, 1.0, 6),
                                np.linspace(0, 0.8e-9, 6))


@pytest.mark.parametrize("case", ["walk", "figure8-bias", "static-nlos-miss", "full-capture", "multipath",
                                  "truth-only"])
@pytest.mark.parametrize("seed", [1, 7])
def test_scalar_physics_gives_the_reference_reports_bit_for_bit(case, seed):
    kind = case.split("-")[0] if case not in ("full-capture", "multipath", "truth-only") else "walk"
    cfg = room_config(Scenario(n_tags=4, rate_hz=100.0, trajectory=kind, seed=seed, mac=False))
    if "bias" in case:
        cfg = dataclasses.replace(cfg, bias=BIAS)
    if "nlos" in case:
        cfg = dataclasses.replace(cfg, channel=ChannelModel(impair=Impairments(miss_prob=0.1, nlos_prob=0.2)))
    if case == "full-capture":
        cfg = dataclasses.replace(cfg, full_reports=True, capture_db=6.0)
    if case == "multipath":
        cfg = dataclasses.replace(cfg, channel=ChannelModel(multipath_plane_m=0.1))
    if case == "truth-only":
        cfg = dataclasses.replace(cfg, reports=False, capture_db=3.0)
    _, fast = _run(cfg, seed, "scalar")
    _, ref = _run(cfg, seed, "reference")
    kind = BlinkTruth if case == "truth-only" else ReceiverOutput
    assert sum(isinstance(o, kind) for o in ref) > 300
    _same(fast, ref)


def test_the_scalar_interpolation_is_numpys():
    rng = np.random.default_rng(3)
    xp = np.concatenate([[0.0], np.sort(rng.uniform(0, 50, 300)), [50.0, 50.0 + 1e-9]])
    fp = rng.uniform(-3, 3, len(xp))
    xs = np.concatenate([rng.uniform(-1, 51, 5000), xp, [50.0 + 5e-10]])
    for x in xs:
        assert _interp(float(x), xp.tolist(), fp.tolist()) == np.interp(x, xp, fp)
    path = tr.walk(Scenario().setup.room, rng, 30.0)
    cur = PathCursor(path)
    for t in rng.uniform(-1, 31, 500):
        assert np.array_equal(cur.position(float(t)), path.position(t)[0])


def test_physics_is_checked():
    with pytest.raises(ValueError, match="physics"):
        RoomSimulation(room_config(Scenario()), physics="fast")


@pytest.mark.parametrize("physics", ["scalar", "reference"])
def test_sixteen_bit_addresses_reach_the_reports(physics):
    """With 16-bit addresses (extended reports) 300 tags blink under 300 distinct report addresses,
    not their low bytes."""
    cfg = room_config(Scenario(n_tags=300, rate_hz=1.0, trajectory="static", seed=2, mac=False, address_bits=16))
    _, out = _run(cfg, 2, physics, until=1.2)
    addresses = {o.report.address for o in out if isinstance(o, ReceiverOutput)}
    assert len(addresses) > 256 and max(addresses) > 255, (len(addresses), max(addresses))
