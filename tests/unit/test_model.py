import math

import numpy as np
import pytest

from xrloc_core.constants import C_M_S
from xrloc_core.model import (HardwareBias, expected_pdoa, expected_phase, expected_tdoa,
                              expected_toa, ranges, wrap_pi)

ANTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def test_ranges_and_toa_hand_computed():
    p = np.array([[3.0, 4.0, 0.0]])
    np.testing.assert_allclose(ranges(p, ANTS), [[5.0, math.sqrt(20.0), math.sqrt(18.0)]])
    np.testing.assert_allclose(expected_toa(p, ANTS)[0, 0], 5.0 / 299_792_458.0)
    # 3-4-5 triangle vs sqrt(20): TDoA_01 = (5 - 4.47213595) / c = 1.760875 ns
    assert expected_tdoa(p, ANTS, 0, 1)[0] == pytest.approx(1.760875e-9, rel=1e-6)


def test_pdoa_quarter_wave_and_wrap():
    lam = 0.08
    # tag on the x axis beyond antenna 1: d0 - d1 = 1 m = 12.5 wavelengths -> pi (half a turn)
    p = np.array([[2.0, 0.0, 0.0]])
    assert abs(expected_pdoa(p, ANTS, lam, 0, 1)[0]) == pytest.approx(math.pi, abs=1e-9)
    # unwrapped phases differ by 12.5 turns; with 12.75 turns, 3/4 of a turn wraps to -pi/2
    ph = expected_phase(p, ANTS, lam)
    assert ph[0, 0] - ph[0, 1] == pytest.approx(2 * math.pi * 12.5)
    assert expected_pdoa(p, ANTS, 1.0 / 12.75, 0, 1)[0] == pytest.approx(-math.pi / 2)


@pytest.mark.parametrize("x,want", [(0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi),
                                    (3 * math.pi / 2, -math.pi / 2), (-7.0, -7.0 + 2 * math.pi),
                                    (100.0, 100.0 - 32 * math.pi)])
def test_wrap_pi(x, want):
    assert float(wrap_pi(x)) == pytest.approx(want)


def test_bias_units_deg_mm_round_trip_and_value():
    b = HardwareBias.from_deg_mm([10.0, 0.0, 0.0], [0.5, 0.09, 1.0], [0.8, 1.0, 0.74], [1e-10, 0.0, -2e-10])
    # 10 deg + 0.5 * (2000 mm)**0.8 deg at 2 m, in radians
    want = math.radians(10.0 + 0.5 * 2000.0 ** 0.8)
    assert b.phase_bias(np.array([2.0, 2.0, 2.0]))[0] == pytest.approx(want)
    a, beta, g, d = b.to_deg_mm()
    np.testing.assert_allclose(beta, [0.5, 0.09, 1.0])
    np.testing.assert_allclose(a, [10.0, 0.0, 0.0])
    np.testing.assert_allclose(g, [0.8, 1.0, 0.74])
    np.testing.assert_allclose(d, [1e-10, 0.0, -2e-10])


def test_bias_enters_model():
    p = np.array([[0.5, 2.0, 0.0]])
    b = HardwareBias(np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.0, 1.0]), np.ones(3),
                     np.array([1e-9, 0.0, 0.0]))
    d = ranges(p, ANTS)[0]
    np.testing.assert_allclose(expected_phase(p, ANTS, 0.0858, b)[0] - expected_phase(p, ANTS, 0.0858)[0],
                               [0.1 + 0.5 * d[0], 0.2, 0.3 + 1.0 * d[2]])
    np.testing.assert_allclose(expected_toa(p, ANTS, b)[0] - d / C_M_S, [1e-9, 0.0, 0.0], atol=1e-21)
    assert HardwareBias.identity(3).is_identity and not b.is_identity


def test_bias_rejects_bad_shapes():
    with pytest.raises(ValueError):
        HardwareBias(np.zeros(3), np.zeros(2), np.ones(3), np.zeros(3))
    with pytest.raises(ValueError):
        HardwareBias(np.array([np.nan, 0, 0]), np.zeros(3), np.ones(3), np.zeros(3))
