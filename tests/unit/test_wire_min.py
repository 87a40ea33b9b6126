"""MIN framing: hand-written golden frames, stuffing, errors, and property tests of the decoder."""

from __future__ import annotations

import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xrloc_core.wire.min import (
    MAX_FRAME_WIRE_B, MinDecoder, MinFrame, encode_frame,
)

# Golden frames written from the specification (FACTS.md), CRC-32 values from the zlib polynomial
# computed bit by bit (see _crc32_bitwise, checked below).
GOLDEN = [
    # id 0x01, payload 01 02: body 01 02 01 02, CRC 6D693C7A
    (MinFrame(0x01, b"\x01\x02"), bytes.fromhex("aaaaaa" "01" "02" "0102" "6d693c7a" "55")),
    # id 0x05, payload AA AA AA 00: a 0x55 is stuffed after the first AA AA pair of the body;
    # the third AA starts a new pair count. CRC over the unstuffed body 05 04 AA AA AA 00: B65EE364
    (MinFrame(0x05, b"\xaa\xaa\xaa\x00"),
     bytes.fromhex("aaaaaa" "05" "04" "aaaa55aa00" "b65ee364" "55")),
    # transport frame: id 0x81, seq 0x07, payload "hi", CRC over 81 07 02 68 69: 4DBDBABB
    (MinFrame(0x81, b"hi", 7), bytes.fromhex("aaaaaa" "81" "07" "02" "6869" "4dbdbabb" "55")),
    # transport ACK: id 0xFF, seq 3, empty payload, CRC over FF 03 00: 6AF4BE3C
    (MinFrame(0xFF, b"", 3), bytes.fromhex("aaaaaa" "ff" "03" "00" "6af4be3c" "55")),
    # CRC ending in AA AA (FCA3AAAA): the stuff byte comes after the CRC, then the EOF
    (MinFrame(0x02, b"\x2a\x55"), bytes.fromhex("aaaaaa" "02" "02" "2a55" "fca3aaaa" "55" "55")),
]


def _crc32_bitwise(data: bytes) -> int:
    c = 0xFFFFFFFF
    for b in data:
        c ^= b
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
    return c ^ 0xFFFFFFFF


def test_golden_crcs_follow_the_zlib_polynomial():
    assert _crc32_bitwise(bytes.fromhex("01020102")) == 0x6D693C7A
    assert _crc32_bitwise(bytes.fromhex("0504aaaaaa00")) == 0xB65EE364
    assert _crc32_bitwise(bytes.fromhex("02022a55")) == 0xFCA3AAAA


@pytest.mark.parametrize("frame,wire", GOLDEN)
def test_encoder_matches_golden(frame, wire):
    assert encode_frame(frame.min_id, frame.payload, frame.seq) == wire


@pytest.mark.parametrize("frame,wire", GOLDEN)
def test_decoder_matches_golden_whole_and_byte_by_byte(frame, wire):
    d = MinDecoder()
    assert d.feed(wire) == [frame]
    d2 = MinDecoder()
    got = [f for i in range(len(wire)) for f in d2.feed(wire[i:i + 1])]
    assert got == [frame]
    assert d2.stats.frames == 1 and d2.stats.bytes_skipped == 0 and d2.pending == 0


@pytest.mark.parametrize("frame,wire", GOLDEN)
def test_reference_decoder_matches_golden(frame, wire):
    from xrloc_core.wire.min import ReferenceMinDecoder
    assert ReferenceMinDecoder().feed(b"\x00\xaa" + wire + wire) == [frame, frame]


def test_frame_flags():
    ack = MinDecoder().feed(GOLDEN[3][1])[0]
    assert ack.is_transport and ack.is_ack and not ack.is_reset and ack.seq == 3
    plain = MinDecoder().feed(GOLDEN[0][1])[0]
    assert not plain.is_transport and plain.seq is None and plain.app_id == 1


def test_ack_and_reset_are_counted_and_do_not_break_the_stream():
    reset = encode_frame(0xFE, b"", seq=0)
    stream = GOLDEN[3][1] + reset + GOLDEN[0][1]
    d = MinDecoder()
    out = d.feed(stream)
    assert [f.min_id for f in out] == [0xFF, 0xFE, 0x01]
    assert d.stats.acks == 1 and d.stats.resets == 1 and d.stats.frames == 3


def test_crc_error_is_counted_and_next_frame_survives():
    bad = bytearray(GOLDEN[0][1])
    bad[6] ^= 0x01  # payload bit
    d = MinDecoder()
    out = d.feed(bytes(bad) + GOLDEN[2][1])
    assert out == [GOLDEN[2][0]]
    assert d.stats.crc_errors == 1 and d.stats.bytes_skipped == len(bad)


def test_bad_eof_and_bad_stuffing_are_counted():
    bad_eof = GOLDEN[0][1][:-1] + b"\x00"
    bad_stuff = bytes.fromhex("aaaaaa0504aaaa00")  # pair followed by neither 0x55 nor 0xAA
    d = MinDecoder()
    out = d.feed(bad_eof + bad_stuff + GOLDEN[1][1])
    assert out == [GOLDEN[1][0]]
    assert d.stats.bad_eof == 1 and d.stats.bad_stuffing == 1


def test_header_inside_a_frame_aborts_it():
    cut = GOLDEN[0][1][:7]  # a receiver reset mid-frame
    d = MinDecoder()
    assert d.feed(cut + GOLDEN[2][1]) == [GOLDEN[2][0]]
    assert d.stats.aborted + d.stats.crc_errors + d.stats.bad_eof >= 1
    assert d.stats.bytes_skipped == len(cut)


@pytest.mark.parametrize("junk", [b"\xaa", b"\xaa\xaa", b"\x01\xaa", b"\xaa\xaa\xaa", b"\xaa" * 7])
def test_trailing_0xaa_junk_does_not_swallow_the_next_header(junk):
    d = MinDecoder()
    assert d.feed(junk + GOLDEN[0][1]) == [GOLDEN[0][0]]
    assert d.stats.bytes_skipped == len(junk)


@pytest.mark.parametrize("seq", [0x01, 0xAA])
@pytest.mark.parametrize("junk", [b"", b"\xaa", b"\x00", b"\xaa\xaa\xaa\xaa"])
def test_transport_id_42_is_id_control_0xaa_and_decoded(seq, junk):
    # The reference sends transport id 42 as ID/control 0xAA: four (five, with seq 0xAA) 0xAA in a row
    f = MinFrame(0xAA, b"\x00" * 13, seq)
    wire = encode_frame(0xAA, f.payload, seq=seq)
    assert wire.startswith(b"\xaa" * (4 if seq == 1 else 5))
    for chunks in ([junk + wire + GOLDEN[0][1]], [bytes([b]) for b in junk + wire + GOLDEN[0][1]]):
        d = MinDecoder()
        assert [x for c in chunks for x in d.feed(c)] == [f, GOLDEN[0][0]]
        assert d.stats.bytes_skipped == len(junk)


def test_length_limit():
    d = MinDecoder(max_payload=20)
    out = d.feed(encode_frame(3, bytes(21)) + GOLDEN[0][1])
    assert out == [GOLDEN[0][0]] and d.stats.bad_length == 1


def test_encoder_rejects_bad_arguments():
    with pytest.raises(ValueError):
        encode_frame(1, bytes(256))
    with pytest.raises(ValueError):
        encode_frame(0x81, b"x")  # transport frame without seq
    with pytest.raises(ValueError):
        encode_frame(0x01, b"x", seq=1)
    with pytest.raises(ValueError):
        encode_frame(256, b"")


def test_pending_buffer_is_bounded():
    d = MinDecoder()
    rng = random.Random(5)
    for _ in range(2000):
        d.feed(bytes(rng.choice((0xAA, 0x55, 0x00, rng.randrange(256))) for _ in range(rng.randrange(1, 64))))
        assert d.pending <= MAX_FRAME_WIRE_B


# ---- property tests -------------------------------------------------------------------------

# bytes that matter to the framing, so that random data hits stuffing and header edge cases
tricky = st.lists(st.sampled_from([0xAA, 0xAA, 0x55, 0x00, 0x80, 0x81, 0xFE, 0xFF, 0x03]),
                  max_size=40).map(bytes)

ids = st.integers(0, 0xFF).filter(lambda i: i != 0xAA)


@st.composite
def frames(draw):
    i = draw(ids)
    payload = draw(st.binary(max_size=40) | st.lists(st.sampled_from([0xAA, 0x55, 0x00]), max_size=30)
                   .map(bytes))
    seq = draw(st.integers(0, 255)) if i & 0x80 else None
    return MinFrame(i, payload, seq)


@st.composite
def junk(draw, valid):
    kind = draw(st.sampled_from(["random", "tricky", "aa", "truncated", "flipped"]))
    if kind == "random":
        return draw(st.binary(min_size=1, max_size=30))
    if kind == "tricky":
        return draw(tricky) + b"\x00"
    if kind == "aa":
        return b"\xaa" * draw(st.integers(1, 6)) + draw(st.binary(max_size=3))
    wire = encode_frame(valid.min_id, valid.payload, valid.seq)
    if kind == "truncated":
        return wire[:draw(st.integers(1, len(wire) - 1))]
    pos = draw(st.integers(3, len(wire) - 1))  # a flip in the header could make the frame vanish
    bit = draw(st.integers(0, 7))
    flipped = bytearray(wire)
    flipped[pos] ^= 1 << bit
    return bytes(flipped)


@st.composite
def streams(draw):
    """A list of (frame or None, bytes): valid frames interleaved with junk."""
    items = []
    for _ in range(draw(st.integers(1, 8))):
        f = draw(frames())
        if draw(st.booleans()):
            items.append((None, draw(junk(f))))
        items.append((f, encode_frame(f.min_id, f.payload, f.seq)))
    return items


def _chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    pts = sorted({c % (len(data) + 1) for c in cuts})
    edges = [0, *pts, len(data)]
    return [data[a:b] for a, b in zip(edges, edges[1:])]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(streams(), st.lists(st.integers(0, 10_000), max_size=12))
def test_decoder_never_loses_a_valid_frame(items, cuts):
    data = b"".join(b for _, b in items)
    expected = [f for f, _ in items if f is not None]
    for chunks in (_chunked(data, cuts), [data], [data[i:i + 1] for i in range(len(data))]):
        d = MinDecoder()
        got = [f for c in chunks for f in d.feed(c)]
        # a bit flip can (very rarely) leave a frame valid: then it shows up too, in order
        assert [f for f in got if f in expected] == expected
        s = d.stats
        good_bytes = sum(len(encode_frame(f.min_id, f.payload, f.seq)) for f in got)
        assert good_bytes + s.bytes_skipped + d.pending == s.bytes_in == len(data)
        junk_items = sum(1 for f, _ in items if f is None)
        assert len(got) - len(expected) <= junk_items


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.lists(st.integers(0, 10_000), max_size=12))
def test_decoder_never_raises_on_random_bytes(data, cuts):
    d = MinDecoder()
    for c in _chunked(data, cuts):
        d.feed(c)
    assert d.stats.bytes_in == len(data)
    assert d.pending <= MAX_FRAME_WIRE_B
    after = encode_frame(1, b"tail")
    # whatever came before, a frame after a non-0xAA byte is decoded
    assert MinFrame(1, b"tail") in d.feed(b"\x00" + after)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(streams(), tricky | st.binary(max_size=40), st.lists(st.integers(0, 10_000), max_size=8),
       st.sampled_from([255, 5]))
def test_fast_decoder_agrees_with_the_per_byte_reference(items, tail, cuts, max_payload):
    from xrloc_core.wire.min import ReferenceMinDecoder
    data = b"".join(b for _, b in items) + tail
    fast, ref = MinDecoder(max_payload), ReferenceMinDecoder(max_payload)
    got = [f for c in _chunked(data, cuts) for f in fast.feed(c)]
    assert got == ref.feed(data)
    assert fast.stats.frames == ref.stats.frames
    assert fast.stats.acks == ref.stats.acks and fast.stats.resets == ref.stats.resets
