"""The simulated room end to end at register level: what the receivers report is the shared model."""

import math

import numpy as np
import pytest

from xrloc_core.constants import DW_STAMP_WRAP_S, DW_TICK_S
from xrloc_core.geometry import paper_setup
from xrloc_core.model import HardwareBias, expected_phase, expected_toa, wrap_pi
from xrloc_core.sim import trajectory as tr
from xrloc_core.sim.channel import ChannelModel
from xrloc_core.sim.engine import BlinkTruth, ReceiverOutput, RoomConfig, RoomSimulation
from xrloc_core.sim.blinks import Impairments
from xrloc_core.sim.receiver import RCPHASE_STEPS, carrier_phase
from xrloc_core.sim.tag import TagSpec

SETUP = paper_setup()
ANTS = SETUP.array.antennas
LAM = SETUP.array.wavelength_m


def _collect(cfg, seed, until):
    sim = RoomSimulation(cfg, seed=seed)
    outs = sim.run_until(until)
    reps = {}
    truths = {}
    for o in outs:
        if isinstance(o, ReceiverOutput):
            reps.setdefault(o.report.seq, {})[o.report.receiver] = o
        elif isinstance(o, BlinkTruth):
            truths[o.seq] = o
    return sim, reps, truths


@pytest.mark.parametrize("seed,start", [(1, 0.0), (2, DW_STAMP_WRAP_S - 0.3)])
def test_noise_free_registers_decode_to_the_model(seed, start):
    point = (1.1, 1.7)
    bias = HardwareBias.from_deg_mm(np.linspace(0, 250, 6), np.linspace(0.09, 1.0, 6), np.linspace(0.74, 1.0, 6),
                                    np.linspace(0, 0.8e-9, 6))
    cfg = RoomConfig(SETUP, (tr_spec(point),), bias=bias, channel=ChannelModel(noise_scale=0.0, shadowing_db=0.0),
                     rx_clock_start_s=start, rx_ppm=0.0)
    sim, reps, truths = _collect(cfg, seed, 0.6)
    p = np.array([[point[0], point[1], 0.0]])
    want_t = expected_toa(p, ANTS, bias)[0]
    want_ph = expected_phase(p, ANTS, LAM, bias)[0]
    wrapped = 0
    assert len(reps) >= 25
    for seq, by_rx in reps.items():
        assert sorted(by_rx) == list(range(6))
        stamps = np.array([by_rx[i].report.rx_stamp for i in range(6)], dtype=np.int64)
        wrapped += stamps[0] < (1 << 39) and start > 0
        diff = (stamps - stamps[0] + (1 << 39)) % (1 << 40) - (1 << 39)  # modular: the wrap changes nothing
        assert np.all(np.abs(diff * DW_TICK_S - (want_t - want_t[0])) <= DW_TICK_S)
        ph = np.array([carrier_phase(by_rx[i].report.rcphase, by_rx[i].report.fp_i, by_rx[i].report.fp_q)
                       for i in range(6)])
        err = wrap_pi((ph - ph[0]) - (want_ph - want_ph[0]))
        assert np.all(np.abs(err) <= 2 * math.pi / RCPHASE_STEPS + 0.01)
        assert by_rx[0].t > truths[seq].t  # reports leave after the blink, with USB latency
    if start > 0:
        assert wrapped > 0  # the run really crossed the 40-bit wrap


def tr_spec(point, rate=50.0, name="a", eui=0x11):
    return TagSpec(name, eui, tr.static(point, 100.0), rate)


def test_noise_matches_the_paper_model():
    cfg = RoomConfig(SETUP, (tr_spec((1.6, 1.2), rate=200.0),), rx_ppm=0.0)
    sim = RoomSimulation(cfg, seed=7)
    p = np.array([[1.6, 1.2, 0.0]])
    want_t = expected_toa(p, ANTS)[0]
    want_ph = expected_phase(p, ANTS, LAM)[0]
    tdoa, pdoa = [], []
    groups = []
    for k in range(1, 6):  # one second at a time: fewer than 256 blinks, so seq identifies a blink
        chunk = {}
        for o in sim.run_until(float(k)):
            if isinstance(o, ReceiverOutput):
                chunk.setdefault(o.report.seq, {})[o.report.receiver] = o
        groups += chunk.values()
    for by_rx in groups:
        if len(by_rx) < 6:
            continue
        st = np.array([by_rx[i].report.rx_stamp for i in range(6)], dtype=np.int64)
        tdoa.append((st[3] - st[0]) * DW_TICK_S - (want_t[3] - want_t[0]))
        ph = [carrier_phase(by_rx[i].report.rcphase, by_rx[i].report.fp_i, by_rx[i].report.fp_q) for i in (0, 3)]
        pdoa.append(float(wrap_pi(ph[1] - ph[0] - (want_ph[3] - want_ph[0]))))
    assert len(tdoa) > 900
    # Pair sigmas: 150 ps and 5 deg (plus the 7-bit RCPHASE quantisation, 0.6 deg per pair).
    assert np.std(tdoa) == pytest.approx(150e-12, rel=0.1)
    assert abs(np.mean(tdoa)) < 20e-12
    assert np.degrees(np.std(pdoa)) == pytest.approx(math.hypot(5.0, 0.6), rel=0.1)


def test_nlos_shows_in_the_power_registers_and_delays_the_stamp():
    cfg = RoomConfig(SETUP, (tr_spec((1.5, 2.0), rate=100.0),),
                     channel=ChannelModel(impair=Impairments(nlos_prob=0.3)), rx_ppm=0.0)
    sim = RoomSimulation(cfg, seed=4)
    want = expected_toa(np.array([[1.5, 2.0, 0.0]]), ANTS)[0]
    gaps, los_res, nlos_res = [], [], []
    chunk = {}
    for o in sim.run_until(2.4):  # fewer than 256 blinks: seq identifies a blink
        if isinstance(o, ReceiverOutput):
            chunk.setdefault(o.report.seq, []).append(o.report)
    for reps in chunk.values():
        gap = np.empty(len(reps))
        res = np.empty(len(reps))
        for k, r in enumerate(reps):
            n = r.rxpacc
            rx = 10 * math.log10(r.cir_pwr * 2 ** 17 / n ** 2)
            fp = 10 * math.log10((r.fp_ampl1 ** 2 + r.fp_ampl2 ** 2 + r.fp_ampl3 ** 2) / n ** 2)
            gap[k] = rx - fp
            res[k] = r.rx_stamp * DW_TICK_S - want[r.receiver]
        gaps += list(gap)
        los = gap < 6
        if len(reps) == 6 and los.sum() >= 3:
            res -= np.mean(res[los])  # the common transmit time, from the line-of-sight receivers
            los_res += list(res[los])
            nlos_res += list(res[~los])
    gaps = np.array(gaps)
    # FACTS heuristic: < 6 dB line of sight, > 10 dB likely NLOS.
    assert 0.2 < np.mean(gaps > 10) < 0.4
    assert np.all((gaps < 6) | (gaps > 10))
    # Blocked receivers report late: the mean excess path is 0.3 m (1 ns); the others are unbiased.
    assert np.mean(nlos_res) > 0.6e-9
    assert abs(np.mean(los_res)) < 30e-12


def test_multipath_biases_a_static_tag_consistently():
    cfg = RoomConfig(SETUP, (tr_spec((1.5, 0.6), rate=100.0),),
                     channel=ChannelModel(noise_scale=0.0, multipath_plane_m=0.15, multipath_reflectivity=0.6))
    sim, reps, _ = _collect(cfg, 3, 1.0)
    p = np.array([[1.5, 0.6, 0.0]])
    want = expected_phase(p, ANTS, LAM)[0]
    errs = []
    for by_rx in reps.values():
        ph = np.array([carrier_phase(by_rx[i].report.rcphase, by_rx[i].report.fp_i, by_rx[i].report.fp_q)
                       for i in range(6)])
        errs.append(wrap_pi((ph - ph[0]) - (want - want[0])))
    errs = np.array(errs)
    assert np.max(np.abs(np.mean(errs, axis=0))) > 0.1     # a real bias
    assert np.max(np.std(errs, axis=0)) < 0.03             # that does not average out
