"""Air time: the AN1200.13 LoRa vector from FACTS.md, the LDRO rule, UWB frame arithmetic."""

from __future__ import annotations

import pytest

from xrloc_core.wire.airtime import (
    ldro_required, lora_airtime_s, lora_payload_symbols, lora_symbol_s, uwb_frame_s,
)


@pytest.mark.parametrize("payload_b,ms", [(10, 41.216), (8, 36.096), (12, 41.216)])
def test_lora_vector(payload_b, ms):
    # SF7, BW125, CR 4/5, explicit header, CRC on, 8-symbol preamble
    assert lora_airtime_s(payload_b, 7, 125_000, 1, preamble=8) == pytest.approx(ms * 1e-3, abs=1e-9)


def test_lora_vector_parts():
    assert lora_symbol_s(7, 125_000) == pytest.approx(1.024e-3)
    assert lora_payload_symbols(10, 7) == 28
    assert (8 + 4.25) * lora_symbol_s(7, 125_000) == pytest.approx(12.544e-3)


def test_lora_options_change_symbols_as_the_formula_says():
    # CRC off removes 16 bits, an implicit header 20: 10 B at SF7 drop from 4 to 3 symbol groups
    assert lora_payload_symbols(10, 7, crc=False) == 8 + 3 * 5          # (80-28+28)/28 -> 3
    assert lora_payload_symbols(10, 7, explicit_header=False) == 8 + 3 * 5  # (80+16-20)/28 -> 3
    assert lora_payload_symbols(10, 7, cr=4) == 8 + 4 * 8
    # SF12 BW125 uses LDRO: denominator 4 (12 - 2) = 40: (80 - 48 + 44) / 40 -> 2
    assert lora_payload_symbols(10, 12, ldro=True) == 8 + 2 * 5
    assert lora_airtime_s(10, 12, 125_000) == pytest.approx((12.25 + 18) * 4096 / 125_000)
    assert lora_payload_symbols(0, 12, crc=False, explicit_header=False) == 8  # max(.., 0)


def test_ldro_rule():
    assert ldro_required(11, 125_000) and ldro_required(12, 125_000) and ldro_required(12, 250_000)
    assert not ldro_required(10, 125_000) and not ldro_required(11, 250_000)
    assert not ldro_required(12, 500_000)


def test_uwb_blink_hand_computed():
    # 12 B blink, 6.8 Mb/s, 128-symbol preamble, 64 MHz PRF, standard 8-symbol SFD:
    # (128 + 8) x 1017.63 ns + 21 x 1025.64 ns + (96 + 48) x 128.21 ns = 178.398 us
    assert uwb_frame_s(12) == pytest.approx(178.39836e-6, rel=1e-9)
    # 110 kb/s, 1024 preamble: (1024 + 64) x 1017.63 + 21 x 8205.13 + 144 x 8205.13 ns
    assert uwb_frame_s(12, data_rate_bps=110_000, preamble=1024) == pytest.approx(2461.02789e-6, rel=1e-9)
    # 50 B = 400 bits: two Reed-Solomon blocks, 96 parity bits; 16 MHz PRF, 850 kb/s, Decawave SFD 16
    assert uwb_frame_s(50, data_rate_bps=850_000, preamble=256, prf_mhz=16, standard_sfd=False) == \
        pytest.approx(((256 + 16) * 993.59 + 21 * 1025.64 + 496 * 1025.64) * 1e-9, rel=1e-9)


def test_bad_settings_raise():
    for kw in ({"data_rate_bps": 1_000_000}, {"prf_mhz": 32}, {"preamble": 100}):
        with pytest.raises(ValueError):
            uwb_frame_s(12, **kw)
    with pytest.raises(ValueError):
        lora_airtime_s(10, sf=13)
    with pytest.raises(ValueError):
        lora_airtime_s(256)
