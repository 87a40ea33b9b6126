"""DW1000 quantisation: stamps, the 40-bit wrap, RCPHASE and first-path I/Q, power registers."""

import math

import numpy as np
import pytest

from xrloc_core.constants import DW_STAMP_WRAP_S, DW_TICK_S
from xrloc_core.model import wrap_pi
from xrloc_core.sim.receiver import (CIR_FIRST_PATH_TAP, PRF64_POWER_CONSTANT_DB, RCPHASE_STEPS, carrier_phase,
                                     first_path_registers, reports, stamp_ticks)


def test_stamp_counts_ticks_and_wraps_at_40_bits():
    assert stamp_ticks(1000 * DW_TICK_S) == 1000
    assert stamp_ticks(DW_STAMP_WRAP_S - DW_TICK_S) == (1 << 40) - 1
    for t in (0.5, 3.25, 17.0):
        assert stamp_ticks(DW_STAMP_WRAP_S + t) == pytest.approx(stamp_ticks(t), abs=2)
    assert DW_STAMP_WRAP_S == pytest.approx(17.2074, abs=1e-4)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_host_formula_recovers_the_phase_within_rcphase_resolution(seed):
    rng = np.random.default_rng(seed)
    phases = rng.uniform(-math.pi, math.pi, 500)
    amplitudes = rng.uniform(200.0, 20000.0, 500)
    errors, codes = [], set()
    for ph, a in zip(phases, amplitudes):
        rc, i, q = first_path_registers(ph, a, rng)
        assert 0 <= rc < RCPHASE_STEPS and -32768 <= i <= 32767 and -32768 <= q <= 32767
        assert math.hypot(i, q) == pytest.approx(a, abs=1.0)
        codes.add(rc)
        errors.append(float(wrap_pi(carrier_phase(rc, i, q) - ph)))
    errors = np.abs(errors)
    # Half an RCPHASE step, plus the I/Q rounding of the weakest samples.
    assert errors.max() <= math.pi / RCPHASE_STEPS + 1.0 / 200.0
    # The quantisation error is really there (uniform over the step), not zero.
    assert errors.mean() == pytest.approx(math.pi / RCPHASE_STEPS / 2, rel=0.2)
    assert len(codes) > 120


def test_registers_give_back_the_levels_through_the_manual_formulas():
    rng = np.random.default_rng(5)
    rx = np.array([-80.0, -72.5, -90.0])
    fp = rx - np.array([1.0, 2.5, 14.0])
    reps = reports(0x21, 300, np.array([1.0, 1.0 + 1e-9, 1.0 + 2e-9]), np.zeros(3), rx, fp, 4.0, rng, cir=True)
    a = PRF64_POWER_CONSTANT_DB
    for r, rx_dbm, fp_dbm in zip(reps, rx, fp):
        n = r.rxpacc
        assert 10 * math.log10(r.cir_pwr * 2 ** 17 / n ** 2) - a == pytest.approx(rx_dbm, abs=0.05)
        f = r.fp_ampl1 ** 2 + r.fp_ampl2 ** 2 + r.fp_ampl3 ** 2
        assert 10 * math.log10(f / n ** 2) - a == pytest.approx(fp_dbm, abs=0.05)
        assert r.address == 0x21 and r.seq == 300 % 256
        assert r.cir.shape == (32, 2) and r.cir.dtype == np.int16
        assert tuple(r.cir[CIR_FIRST_PATH_TAP]) == (r.fp_i, r.fp_q)
        assert r.drx_car_int != 0  # a 4 ppm offset shows in the carrier integrator
    assert [r.receiver for r in reps] == [0, 1, 2]
