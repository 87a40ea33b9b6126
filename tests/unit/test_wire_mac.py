"""LoRa MAC air messages: CRC choice, hand-laid packets, round trips, corruption."""

from __future__ import annotations

import binascii

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.errors import FrameError
from xrloc_core.wire.mac import (
    ACCEPT_MAX, JOIN_SLOTS_FLAG_8BIT, POLL_MAX, AcceptEntry, JoinAccept, JoinRequest, JoinSlots, Leave,
    LeaveReason, Reslot, SlotAssignment, TimeSync, decode_mac,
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
    # version 2, type 1, EUI 00..77, 100 Hz = 1000 x 0.1 Hz, 3000 mV
    (JoinRequest(0x0011223344556677, 100.0, 3000), "02" "01" "0011223344556677" "03e8" "0bb8"),
    (SlotAssignment(0x0011223344556677, 5, 3, 10, 42),
     "02" "02" "0011223344556677" "0005" "0003" "000a" "0000002a"),
    (TimeSync(123_456_789, 123), "02" "03" "00000000075bcd15" "0000007b" "03e8" "03e8"),
    (Reslot(775, 7, 10, 50), "02" "04" "0307" "0007" "000a" "00000032"),
    (Leave(5), "02" "05" "0005" "00"),
    (Leave(0xFFFF, LeaveReason.REJOIN), "02" "05" "ffff" "03"),
    (JoinAccept(100_000_000, 100, 102, (AcceptEntry(0x0011223344556677, 0x6677, 3, 1000),
                                        AcceptEntry(0x0011223344550042, 0x0042, 4, 1000))),
     "02" "06" "0000000005f5e100" "00000064" "03e8" "03e8" "00000066"
     "0011223344556677" "6677" "0003" "03e8" "0011223344550042" "0042" "0004" "03e8"),
    (JoinSlots(100_000_000, 100, 54, 2, (0x6677, 0x0042)),
     "02" "07" "0000000005f5e100" "00000064" "36" "02" "00" "6677" "0042"),
    (JoinSlots(5, 0, 54, 4, (), JOIN_SLOTS_FLAG_8BIT), "02" "07" "0000000000000005" "00000000" "36" "04" "01"),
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
    _with_crc(bytes.fromhex("01" "05" "05" "00")),      # version 1 (8-bit short ids)
    _with_crc(bytes.fromhex("02" "09" "0005" "00")),    # unknown type
    _with_crc(bytes.fromhex("02" "05" "0005")),         # LEAVE too short
    _with_crc(bytes.fromhex("02" "05" "0000" "00")),    # short id 0 is "unassigned"
    _with_crc(bytes.fromhex("02" "04" "0005" "000a" "000a" "00000032")),  # offset >= period
    _with_crc(bytes.fromhex("02" "06" "0000000005f5e100" "00000064" "03e8" "03e8" "00000066")),  # no entry
    _with_crc(bytes.fromhex("02" "06" "0000000005f5e100" "00000064" "03e8" "03e8" "00000066" "00")),
    _with_crc(bytes.fromhex("02" "07" "0000000005f5e100" "00000064" "36" "00" "00")),  # no slot at all
    _with_crc(bytes.fromhex("02" "07" "0000000005f5e100" "00000064" "36" "01" "00" "66")),  # half address
])
def test_bad_packets_raise_frame_error(packet):
    with pytest.raises(FrameError):
        decode_mac(packet)


def test_encoders_reject_bad_fields():
    with pytest.raises(ValueError):
        SlotAssignment(1, 0xFFFF, 0, 10, 0).encode()   # 65535 is broadcast, not an id
    with pytest.raises(ValueError):
        JoinAccept(0, 0, 0, tuple(AcceptEntry(i, i + 1, i, 1000) for i in range(ACCEPT_MAX + 1))).encode()
    with pytest.raises(ValueError):
        JoinSlots(0, 0, 54, 0, tuple(range(POLL_MAX + 1))).encode()
    with pytest.raises(ValueError):
        Reslot(5, 0, 0, 0).encode()
    with pytest.raises(ValueError):
        JoinRequest(1, 0.01, 3000).encode()
    with pytest.raises(ValueError):
        JoinRequest(1 << 64, 10, 3000).encode()


@settings(max_examples=150, deadline=None)
@given(st.integers(0, (1 << 64) - 1), st.integers(1, 0xFFFE), st.integers(1, 2000), st.data())
def test_round_trips(eui, short, period, data):
    offset = data.draw(st.integers(0, period - 1))
    epoch = data.draw(st.integers(0, 0xFFFFFFFF))
    rate = data.draw(st.integers(1, 0xFFFF)) / 10
    for m in (JoinRequest(eui, rate, 3300), SlotAssignment(eui, short, offset, period, epoch),
              TimeSync(eui, epoch), Reslot(short, offset, period, epoch), Leave(short),
              JoinAccept(eui, epoch, epoch, (AcceptEntry(eui, short, offset, period),) * data.draw(
                  st.integers(1, ACCEPT_MAX))),
              JoinSlots(eui, epoch, 54, data.draw(st.integers(0, 255)),
                        tuple(data.draw(st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=POLL_MAX))))):
        assert decode_mac(m.encode()) == m
        assert len(m.encode()) <= 245  # fits the gateway's TX_AT packet


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=30))
def test_random_packets_decode_or_raise_frame_error(packet):
    try:
        msg = decode_mac(packet)
    except FrameError as exc:
        assert exc.raw == packet
    else:
        assert msg.encode() == packet


def test_join_slots_addresses_match_16_or_8_bits():
    wide = JoinSlots(0, 0, 54, 1, (0x6677, 0x0042))
    assert wide.slot_for(0x0011223344556677 & 0xFFFF) == 0 and wide.slot_for(0x0142) is None
    narrow = JoinSlots(0, 0, 54, 1, (0x77, 0x42), JOIN_SLOTS_FLAG_8BIT)
    assert narrow.slot_for(0x6677) == 0 and narrow.slot_for(0x0142) == 1
    assert wide.slots == 3
