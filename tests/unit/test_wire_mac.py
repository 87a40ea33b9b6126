"""LoRa MAC air messages: CRC choice, hand-laid packets, round trips, corruption."""

from __future__ import annotations

import binascii

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.errors import FrameError
from xrloc_core.wire.mac import (
    JoinRequest, Leave, LeaveReason, Reslot, SlotAssignment, TimeSync, decode_mac,
)


def _crc16_ccitt_false(data: bytes) -> int:
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c


def test_crc_is_crc16_ccitt_false():
    assert _crc16_ccitt_false(b"123456789") == 0x29B1  # the catalogue check value
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1


GOLDEN = [
    # version 1, type 1, EUI 00..77, 100 Hz = 1000 x 0.1 Hz, 3000 mV
    (JoinRequest(0x0011223344556677, 100.0, 3000), "01" "01" "0011223344556677" "03e8" "0bb8"),
    (SlotAssignment(0x0011223344556677, 5, 3, 10, 42),
     "01" "02" "0011223344556677" "05" "0003" "000a" "0000002a"),
    (TimeSync(123_456_789, 123), "01" "03" "00000000075bcd15" "0000007b" "03e8" "03e8"),
    (Reslot(5, 7, 10, 50), "01" "04" "05" "0007" "000a" "00000032"),
    (Leave(5), "01" "05" "05" "00"),
    (Leave(255, LeaveReason.REJOIN), "01" "05" "ff" "03"),
]


@pytest.mark.parametrize("msg,body", GOLDEN)
def test_golden_packets(msg, body):
    raw = bytes.fromhex(body)
    wire = raw + _crc16_ccitt_false(raw).to_bytes(2, "big")
    assert msg.encode() == wire
    assert decode_mac(wire) == msg


@pytest.mark.parametrize("msg,body", GOLDEN)
def test_any_single_byte_corruption_is_rejected(msg, body):
    wire = msg.encode()
    for pos in range(len(wire)):
        for flip in (0x01, 0x80, 0xFF):
            bad = bytearray(wire)
            bad[pos] ^= flip
            with pytest.raises(FrameError):
                decode_mac(bytes(bad))


def _with_crc(body: bytes) -> bytes:
    return body + _crc16_ccitt_false(body).to_bytes(2, "big")


@pytest.mark.parametrize("packet", [
    b"", b"\x01\x05\x05",
    _with_crc(bytes.fromhex("02" "05" "05" "00")),      # version 2
    _with_crc(bytes.fromhex("01" "09" "05" "00")),      # unknown type
    _with_crc(bytes.fromhex("01" "05" "05")),           # LEAVE too short
    _with_crc(bytes.fromhex("01" "05" "00" "00")),      # short id 0 is "unassigned"
    _with_crc(bytes.fromhex("01" "04" "05" "000a" "000a" "00000032")),  # offset >= period
])
def test_bad_packets_raise_frame_error(packet):
    with pytest.raises(FrameError):
        decode_mac(packet)


def test_encoders_reject_bad_fields():
    with pytest.raises(ValueError):
        SlotAssignment(1, 255, 0, 10, 0).encode()   # 255 is broadcast, not an id
    with pytest.raises(ValueError):
        Reslot(5, 0, 0, 0).encode()
    with pytest.raises(ValueError):
        JoinRequest(1, 0.01, 3000).encode()
    with pytest.raises(ValueError):
        JoinRequest(1 << 64, 10, 3000).encode()


@settings(max_examples=150, deadline=None)
@given(st.integers(0, (1 << 64) - 1), st.integers(1, 254), st.integers(1, 2000), st.data())
def test_round_trips(eui, short, period, data):
    offset = data.draw(st.integers(0, period - 1))
    epoch = data.draw(st.integers(0, 0xFFFFFFFF))
    rate = data.draw(st.integers(1, 0xFFFF)) / 10
    for m in (JoinRequest(eui, rate, 3300), SlotAssignment(eui, short, offset, period, epoch),
              TimeSync(eui, epoch), Reslot(short, offset, period, epoch), Leave(short)):
        assert decode_mac(m.encode()) == m


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=30))
def test_random_packets_decode_or_raise_frame_error(packet):
    try:
        msg = decode_mac(packet)
    except FrameError as exc:
        assert exc.raw == packet
    else:
        assert msg.encode() == packet
