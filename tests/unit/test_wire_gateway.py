"""LoRa gateway host protocol: hand-laid payloads, round trips through MIN, and rejection of bad input."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.errors import FrameError
from xrloc_core.wire.gateway import (
    REQ_NONE, ErrorCode, GatewayError, RadioAck, RadioSettings, RxPacket, SetRadio, TimeQuery,
    TimeReply, TxAt, TxNow, TxResult, TxStatus, decode_frame, decode_message,
)
from xrloc_core.wire.min import MinDecoder

GOLDEN = [
    (TxNow(0x0102, b"\xab\xcd"), 0x01, "0201" "abcd"),
    (TxAt(1, 0x0102030405060708, b"\xab"), 0x02, "0100" "0807060504030201" "ab"),
    (TimeQuery(0x1234), 0x03, "3412"),
    # 868.1 MHz = 0x33BE27A0, SF7, BW code 0 (125 kHz), CR 4/5, 14 dBm, preamble 8, flags: CRC on
    (SetRadio(2, RadioSettings()), 0x04, "0200" "a027be33" "07" "00" "01" "0e" "0800" "01"),
    # SF12 BW125, CR 4/8, -1 dBm, implicit header, LDRO forced on: flags 0b1110
    (SetRadio(3, RadioSettings(915_000_000, 12, 125_000, 4, -1, 12, False, False, True)), 0x04,
     "0300" "c0ca8936" "0c" "00" "04" "ff" "0c00" "0e"),
    (TxResult(5, TxStatus.TOO_LATE, 0), 0x21, "0500" "01" "0000000000000000"),
    (TxResult(6, TxStatus.SENT, 1_000_000), 0x21, "0600" "00" "40420f0000000000"),
    # RSSI -101.25 dBm = -405 quarter dB = 0xFE6B, SNR 7.5 dB = 30 quarter dB
    (RxPacket(1000, -101.25, 7.5, b"\x01"), 0x22, "ffff" "e803000000000000" "6bfe" "1e00" "01"),
    (TimeReply(9, 0x1122), 0x23, "0900" "2211000000000000"),
    (RadioAck(2, 0), 0x24, "0200" "00"),
    (GatewayError(REQ_NONE, ErrorCode.RADIO_FAULT, "pa"), 0x25, "ffff" "04" "7061"),
]


@pytest.mark.parametrize("msg,min_id,hexpayload", GOLDEN)
def test_golden_payloads(msg, min_id, hexpayload):
    assert msg.MIN_ID == min_id
    assert msg.encode() == bytes.fromhex(hexpayload)
    assert decode_message(min_id, bytes.fromhex(hexpayload)) == msg


def test_round_trip_through_min_frames_in_one_stream():
    msgs = [m for m, _, _ in GOLDEN]
    d = MinDecoder()
    frames = d.feed(b"".join(m.frame() for m in msgs))
    assert [decode_frame(f) for f in frames] == msgs


def test_reply_matches_request_by_id():
    queries = [TimeQuery(k) for k in (7, 8, 9)]
    replies = [TimeReply(9, 300), TimeReply(7, 100), TimeReply(8, 200)]
    by_req = {r.req: r for r in replies}
    assert [by_req[q.req].t_us for q in queries] == [100, 200, 300]


@pytest.mark.parametrize("min_id,payload", [
    (0x3F, b"\x00\x00"),                      # unknown id
    (0x03, b"\x01"),                          # TIME_QUERY too short
    (0x03, b"\x01\x00\x00"),                  # too long
    (0x01, b"\x01\x00"),                      # TX_NOW without a packet
    (0x02, b"\x01\x00" + bytes(8)),           # TX_AT without a packet
    (0x21, b"\x01\x00\x09" + bytes(8)),       # unknown TX status
    (0x04, bytes.fromhex("0200" "a027be33" "0d" "00" "01" "0e" "0800" "01")),  # SF13
    (0x04, bytes.fromhex("0200" "a027be33" "07" "03" "01" "0e" "0800" "01")),  # BW code 3
    (0x04, bytes.fromhex("0200" "00e1f505" "07" "00" "01" "0e" "0800" "01")),  # 100 MHz
    (0x22, bytes(14)),                        # RX_PACKET without a packet
])
def test_bad_messages_raise_frame_error(min_id, payload):
    with pytest.raises(FrameError):
        decode_message(min_id, payload)


def test_encoders_reject_bad_fields():
    with pytest.raises(ValueError):
        TxNow(70000, b"x").encode()
    with pytest.raises(ValueError):
        TxNow(1, b"").encode()
    with pytest.raises(ValueError):
        TxAt(1, -1, b"x").encode()
    with pytest.raises(ValueError):
        SetRadio(1, RadioSettings(sf=6)).encode()  # SF6 needs an implicit header
    with pytest.raises(ValueError):
        SetRadio(1, RadioSettings(bw_hz=62_500)).encode()
    with pytest.raises(ValueError):
        SetRadio(1, RadioSettings(tx_power_dbm=30)).encode()


def test_ldro_rule_applied_when_not_forced():
    assert RadioSettings(sf=12, bw_hz=125_000).ldro_on()
    assert RadioSettings(sf=11, bw_hz=125_000).ldro_on()
    assert RadioSettings(sf=12, bw_hz=250_000).ldro_on()
    assert not RadioSettings(sf=11, bw_hz=250_000).ldro_on()
    assert not RadioSettings(sf=12, bw_hz=125_000, ldro=False).ldro_on()


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 0xFFFF), st.integers(0, (1 << 64) - 1), st.binary(min_size=1, max_size=245),
       st.integers(-600, 100), st.integers(-80, 80))
def test_round_trips(req, t, packet, rssi_q, snr_q):
    for m in (TxAt(req, t, packet), TxNow(req, packet), TimeReply(req, t),
              RxPacket(t, rssi_q / 4, snr_q / 4, packet[:241], req)):
        assert decode_message(m.MIN_ID, m.encode()) == m


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0xFF), st.binary(max_size=40))
def test_random_payloads_decode_or_raise_frame_error(min_id, payload):
    try:
        msg = decode_message(min_id, payload)
    except FrameError as exc:
        assert exc.raw == payload
    else:
        assert msg.encode()  # whatever decodes can be encoded again
