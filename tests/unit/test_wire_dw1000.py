"""DW1000 reports: hand-written byte vectors, phase and power formulas, 40-bit unwrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.constants import DW_STAMP_WRAP_S, DW_TICK_S
from xrloc_core.errors import FrameError
from xrloc_core.wire.dw1000 import (
    CIR_FP_TAP_IN_WINDOW, CompactReport, FullReport, StampUnwrapper, carrier_phase,
    carrier_phase_array, decode_compact, decode_full, decode_report, first_path_power_dbm,
    los_indicator, rx_power_dbm, rxpacc_corrected,
)

# tag 7, seq 0xFE, RCPHASE 0x20, RX_STAMP 0x0123456789 (LE), I = 1000, Q = -2 (int16 LE)
COMPACT_WIRE = bytes.fromhex("00" "07" "fe" "20" "8967452301" "e803" "feff")


def test_compact_golden_decode_and_encode():
    r = decode_report(COMPACT_WIRE)
    assert r == CompactReport(tag=7, seq=0xFE, rcphase=0x20, rx_stamp=0x0123456789, fp_i=1000, fp_q=-2)
    assert r.encode() == COMPACT_WIRE


def _full_wire() -> bytes:
    """A full report laid out by hand at the offsets of docs/protocols.md."""
    b = bytearray(183)
    b[0] = 0x00                                   # type
    b[1] = 0x2A                                   # seq
    b[2:7] = bytes.fromhex("0102030405")          # SYS_STATUS
    # RX_FINFO: RXPACC = 1000 (bits 31:20), RXBR = 2 (6.8 Mb/s, bits 14:13)
    b[7:11] = ((1000 << 20) | (2 << 13)).to_bytes(4, "little")
    b[11:13] = (25).to_bytes(2, "little")         # STD_NOISE
    b[13:15] = (3000).to_bytes(2, "little")       # FP_AMPL2
    b[15:17] = (2000).to_bytes(2, "little")       # FP_AMPL3
    b[17:19] = (5000).to_bytes(2, "little")       # CIR_PWR
    b[19:23] = bytes.fromhex("0000fc01")          # RX_TTCKI 0x01FC0000: 64 MHz PRF
    b[23:26] = bytes.fromhex("fbff07")            # RXTOFS = -5 (19-bit two's complement)
    b[26] = 0x11                                  # RSMPDEL
    b[27] = 0x80 | 0x10                           # RCPHASE 16, top bit not part of it
    b[28:33] = bytes.fromhex("efcdab8967")        # RX_STAMP 0x6789ABCDEF
    b[33:35] = (750 * 64 + 32).to_bytes(2, "little")  # FP_INDEX 750.5
    b[35:37] = (4000).to_bytes(2, "little")       # FP_AMPL1
    b[37:42] = bytes.fromhex("0002ab8967")        # RX_RAWST
    b[42:45] = bytes.fromhex("18fc1f")            # DRX_CAR_INT = -1000 (21-bit)
    b[45:47] = (999).to_bytes(2, "little")        # RXPACC_NOSAT (not saturated)
    b[47:49] = (300).to_bytes(2, "little")        # LDE_THRESH
    b[49:51] = (751).to_bytes(2, "little")        # LDE_PPINDX
    b[51:53] = (9000).to_bytes(2, "little")       # LDE_PPAMPL
    b[53:55] = (7).to_bytes(2, "little")          # TC_SARL
    for k in range(32):                            # CIR taps: I = k, Q = -k; first path tap special
        i, q = (k, -k) if k != CIR_FP_TAP_IN_WINDOW else (100, 100)
        b[55 + 4 * k:57 + 4 * k] = i.to_bytes(2, "little", signed=True)
        b[57 + 4 * k:59 + 4 * k] = q.to_bytes(2, "little", signed=True)
    return bytes(b)


def test_full_golden_decode_fields():
    r = decode_report(_full_wire(), diag_tag=9)
    assert isinstance(r, FullReport)
    assert (r.tag, r.seq, r.sys_status) == (9, 0x2A, 0x0504030201)
    assert (r.rxpacc, r.data_rate_bps, r.prf_mhz) == (1000, 6_800_000, 64)
    assert (r.std_noise, r.fp_ampl2, r.fp_ampl3, r.cir_pwr) == (25, 3000, 2000, 5000)
    assert (r.rxtofs, r.rsmpdel, r.rcphase) == (-5, 0x11, 16)
    assert r.rx_stamp == 0x6789ABCDEF and r.rx_rawst == 0x6789AB0200
    assert r.fp_index == 750.5 and r.fp_ampl1 == 4000
    assert r.drx_car_int == -1000
    assert (r.rxpacc_nosat, r.lde_thresh, r.lde_ppindx, r.lde_ppampl, r.tc_sarl) == (999, 300, 751, 9000, 7)
    assert (r.fp_i, r.fp_q) == (100, 100)
    assert r.cir_i[3] == 3 and r.cir_q[3] == -3 and r.cir.shape == (32,)
    # (100 + 100j) rotated by -2 pi 16/128 = -pi/4 lies on the real axis: phase 0
    assert r.phase == pytest.approx(0.0, abs=1e-12)
    # power: N = 1000 (not saturated), 64 MHz PRF; hand computed
    assert r.fp_power_dbm() == pytest.approx(10 * math.log10(29.0) - 121.74)   # -107.116
    assert r.rx_power_dbm() == pytest.approx(10 * math.log10(655.36) - 121.74)  # -93.575
    assert r.los() == "nlos"


def test_full_round_trip_is_byte_exact_apart_from_reserved_bits():
    wire = bytearray(_full_wire())
    wire[27] &= 0x7F  # the reserved top bit of the RCPHASE byte is not kept
    r = decode_full(bytes(wire))
    assert r.encode() == bytes(wire)
    assert r.to_compact() == CompactReport(r.tag, r.seq, 16, r.rx_stamp, 100, 100)


@pytest.mark.parametrize("payload", [b"", b"\x00" * 12, b"\x00" * 15, b"\x01" + b"\x00" * 12,
                                     b"\x02" + b"\x00" * 13,
                                     b"\x00" * 182, b"\x07" + b"\x00" * 182])
def test_bad_reports_raise_frame_error(payload):
    with pytest.raises(FrameError) as err:
        decode_report(payload)
    assert err.value.raw == payload


def test_encoders_reject_out_of_range_fields():
    with pytest.raises(ValueError):
        CompactReport(256, 0, 0, 0, 0, 0).encode()
    with pytest.raises(ValueError):
        CompactReport(1, 0, 128, 0, 0, 0).encode()
    with pytest.raises(ValueError):
        CompactReport(1, 0, 0, 1 << 40, 0, 0).encode()
    with pytest.raises(ValueError):
        CompactReport(1, 0, 0, 0, 40000, 0).encode()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 255), st.integers(0, 255), st.integers(0, 127), st.integers(0, (1 << 40) - 1),
       st.integers(-32768, 32767), st.integers(-32768, 32767))
def test_compact_round_trip(tag, seq, rcp, stamp, i, q):
    r = CompactReport(tag, seq, rcp, stamp, i, q)
    assert decode_compact(r.encode()) == r


@pytest.mark.parametrize("i,q,rcp,expected", [
    (1, 0, 0, 0.0),                 # arg(conj(1)) = 0
    (0, 1, 0, -math.pi / 2),        # arg(conj(j)) = -pi/2
    (1, 0, 32, math.pi / 2),        # 1 * e^{-j pi/2} = -j, conj = j
    (1, 0, 64, math.pi),            # e^{-j pi} = -1: pi, not -pi
    (-1, 0, 0, math.pi),
    (1, 1, 16, 0.0),                # (1 + j) e^{-j pi/4} = sqrt 2
    (0, -5, 96, 0.0),               # -5j * e^{-j 3pi/2} = -5j * j = 5
    (3, 4, 0, -math.atan2(4, 3)),
])
def test_carrier_phase_hand_cases(i, q, rcp, expected):
    assert carrier_phase(i, q, rcp) == pytest.approx(expected, abs=1e-12)
    assert carrier_phase_array(np.array([i]), np.array([q]), np.array([rcp]))[0] == pytest.approx(
        expected, abs=1e-12)


def test_zero_sample_has_no_phase():
    assert math.isnan(carrier_phase(0, 0, 5))
    assert math.isnan(carrier_phase_array(np.array([0]), np.array([0]), np.array([5]))[0])


def test_phase_array_matches_scalar():
    rng = np.random.default_rng(3)
    i = rng.integers(-3000, 3000, 500)
    q = rng.integers(-3000, 3000, 500)
    r = rng.integers(0, 128, 500)
    vec = carrier_phase_array(i, q, r)
    ref = np.array([carrier_phase(int(a), int(b), int(c)) for a, b, c in zip(i, q, r)])
    np.testing.assert_allclose(vec, ref, atol=1e-12)


def test_power_formulas_hand_case():
    # F1 = F2 = F3 = 1000, C = 1000, N = 1000: FP = 10 log10(3) - A, RX = 10 log10(131.072) - A
    assert first_path_power_dbm(1000, 1000, 1000, 1000, 64) == pytest.approx(-116.9688, abs=1e-3)
    assert rx_power_dbm(1000, 1000, 64) == pytest.approx(-100.5649, abs=1e-3)
    assert first_path_power_dbm(1000, 1000, 1000, 1000, 16) == pytest.approx(-108.9988, abs=1e-3)
    assert rx_power_dbm(1000, 1000, 16) == pytest.approx(-92.5949, abs=1e-3)
    # saturated RXPACC (== RXPACC_NOSAT): 5 SFD symbols off at 6.8 Mb/s, standard SFD -> N = 995
    n = rxpacc_corrected(1000, 1000)
    assert n == 995 and rxpacc_corrected(1000, 999) == 1000
    assert rxpacc_corrected(1000, 1000, 110_000) == 936
    assert first_path_power_dbm(1000, 1000, 1000, n) == pytest.approx(-116.9252, abs=1e-3)
    assert rx_power_dbm(1000, n) == pytest.approx(-100.5214, abs=1e-3)
    assert rx_power_dbm(0, 1000) == -math.inf


@pytest.mark.parametrize("f,expected", [(6000, "los"), (2500, "uncertain"), (2000, "nlos")])
def test_los_indicator(f, expected):
    # C = 1000, N = 1000: RX - FP = 10 log10(131.072e6 / (3 f^2)) = 0.84 / 8.45 / 10.38 dB
    rx = rx_power_dbm(1000, 1000)
    fp = first_path_power_dbm(f, f, f, 1000)
    assert los_indicator(rx, fp) == expected


def test_saturated_full_report_uses_corrected_n():
    wire = bytearray(_full_wire())
    wire[45:47] = (1000).to_bytes(2, "little")  # RXPACC_NOSAT == RXPACC
    r = decode_full(bytes(wire))
    assert r.n_corrected() == 995
    assert r.fp_power_dbm() == pytest.approx(10 * math.log10(29e6 / 995 ** 2) - 121.74)


def test_unwrapper_across_the_40_bit_wrap():
    u = StampUnwrapper()
    top = (1 << 40) - 100
    assert u.unwrap(top) == top
    assert u.unwrap(50) == (1 << 40) + 50          # wrapped forward
    assert u.unwrap(top + 10) == top + 10           # a late report from before the wrap
    assert u.unwrap(60) == (1 << 40) + 60
    assert u.wraps == 1
    assert u.seconds(70) == pytest.approx(DW_STAMP_WRAP_S + 70 * DW_TICK_S, abs=1e-15)
    assert DW_STAMP_WRAP_S == pytest.approx(17.2074, abs=1e-4)


def test_unwrapper_many_wraps_stays_monotone():
    u = StampUnwrapper()
    step = 3 << 37  # 0.375 of a wrap per report
    raw = [(k * step) & ((1 << 40) - 1) for k in range(40)]
    got = [u.unwrap(s) for s in raw]
    assert got == [k * step for k in range(40)]
    assert u.wraps == (39 * step) >> 40
    u.reset()
    assert u.unwrap(5) == 5


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([13, 14, 183, 0, 12, 15, 100]).flatmap(lambda n: st.binary(min_size=n, max_size=n)))
def test_random_report_payloads_decode_or_raise_frame_error(payload):
    try:
        r = decode_report(payload)
    except FrameError:
        assert len(payload) not in (13, 14, 183) or payload[0] != 0
    else:
        assert payload[0] == 0
        assert isinstance(r.phase, float)
        if isinstance(r, CompactReport):
            enc = r.encode(extended=len(payload) == 14)
            k = len(payload) - 10  # the RCPHASE byte (its top bit is not kept)
            assert enc[:k] == payload[:k] and enc[k + 1:] == payload[k + 1:]


def test_extended_report_golden():
    # tag 0x0307 (775), seq 254, RCPHASE 32, RX_STAMP 0x0123456789, I = 1000, Q = -2
    wire = bytes.fromhex("00 0703 FE 20 8967452301 E803 FEFF")
    r = decode_report(wire)
    assert r == CompactReport(775, 254, 32, 0x0123456789, 1000, -2)
    assert r.encode(extended=True) == wire
    with pytest.raises(ValueError):
        r.encode()  # 775 does not fit the 13-byte report's tag byte
    assert decode_report(CompactReport(7, 1, 2, 3, 4, 5).encode(extended=True)).tag == 7
