"""The liberal receive path: reports of any MIN id, plain or transport, and every ignored frame counted."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xrloc_core.wire.dw1000 import CompactReport, decode_report
from xrloc_core.wire.min import MinDecoder, MinFrame, encode_frame
from xrloc_core.wire.receive import (
    GatewayChannel,
    Ignored,
    IgnoredFrames,
    ReceiverChannel,
    ReportKind,
    classify_payload,
)
from xrloc_core.wire.transport import encode_ack, encode_nack, encode_reset

COMPACT = CompactReport(7, 254, 32, 0x0123456789, 1000, -2)


def _full_payload() -> bytes:
    b = bytearray(183)
    b[1] = 9
    return bytes(b)


@pytest.mark.parametrize("payload, expected", [
    (COMPACT.encode(), ReportKind.COMPACT),
    (CompactReport(775, 1, 2, 3, 4, 5).encode(extended=True), ReportKind.EXTENDED),
    (_full_payload(), ReportKind.FULL),
    (b"", Ignored.EMPTY),
    (b"\x07" + bytes(8), Ignored.NOT_REPORT),
    (b"\x01" + bytes(12), Ignored.NOT_REPORT),      # a 13-byte payload of another type
    (bytes(20), Ignored.BAD_LENGTH),
    (bytes(12), Ignored.BAD_LENGTH),
])
def test_classification_by_type_byte_and_length(payload, expected):
    assert classify_payload(payload) is expected


def test_reports_of_every_id_plain_and_transport_are_used_and_the_rest_counted_by_reason():
    ch = ReceiverChannel("rx2")
    assert ch.open(0.0) == [encode_reset()]
    wire, expected, ignored = bytearray(), [], {}
    seq = 0
    for app_id in range(64):
        rep = CompactReport(app_id + 1, app_id, app_id & 0x7F, 1000 + app_id, app_id, -app_id)
        wire += encode_frame(app_id, rep.encode())
        expected.append(rep)
        ext = CompactReport(300 + app_id, app_id, 0, 5, 1, 1)
        wire += encode_frame(0x80 | app_id, ext.encode(extended=True), seq=seq)
        seq += 1
        expected.append(ext)
        wire += encode_frame(app_id, b"\x05hello")                         # a log line
        wire += b"\x13\x37\xaa"                                            # line noise
        ignored["not_report"] = ignored.get("not_report", 0) + 1
    wire += encode_frame(5, bytes(20))
    wire += encode_frame(0x85, b"", seq=seq)                                # empty, over transport
    wire += encode_frame(0x85, COMPACT.encode(), seq=seq - 3)               # a duplicate
    ignored.update(bad_length=1, empty=1, duplicate=1)
    # fed in random chunks
    rng = random.Random(1)
    data = bytes(wire)
    reports, send = [], []
    i = 0
    while i < len(data):
        n = rng.randint(1, 40)
        got, out = ch.feed(data[i:i + n], i * 1e-5)
        reports += got
        send += out
        i += n
    assert reports == expected
    assert ch.ignored.by_reason == ignored
    assert ch.ignored.total == sum(ignored.values())
    assert ch.kinds == {"compact": 64, "extended": 64, "full": 0}
    # every transport frame was answered; the last ACK names the next sequence wanted
    acks = MinDecoder().feed(b"".join(send))
    assert all(a.min_id == 0xFF for a in acks) and acks[-1].seq == seq + 1
    st = ch.status()
    assert st["transport"]["delivered"] == 65 and st["transport"]["plain"] == 129
    assert st["ignored"]["by_id"]["not_report:5"] == 1


def test_one_warning_per_reason_in_words_then_only_counts():
    ign = IgnoredFrames("rx2")
    for _ in range(120):
        ign.add(Ignored.NOT_REPORT, MinFrame(5, b"\x07" + bytes(8)))
    ign.add(Ignored.BAD_LENGTH, MinFrame(0, bytes(20)))
    warnings = ign.take_warnings()
    assert warnings == [
        "rx2: 1 frame with MIN id 5 ignored: not a receiver report (payload type 0x07, 9 B); "
        "further ones are counted by reason in /v1/status and /metrics",
        "rx2: 1 frame with MIN id 0 ignored: receiver report of a length no firmware sends "
        "(20 B; reports are 13, 14 or 183 B); further ones are counted by reason in /v1/status and /metrics",
    ]
    assert ign.take_warnings() == []
    ign.add(Ignored.NOT_REPORT, MinFrame(5, b"\x07"))
    assert ign.take_warnings() == []
    assert "rx2: 121 frames with MIN id 5 ignored: not a receiver report" in ign.lines()
    assert ign.as_dict()["by_reason"] == {"not_report": 121, "bad_length": 1}


def test_transport_gap_is_nacked_and_reports_come_out_in_order():
    ch = ReceiverChannel("rx0")
    ch.open(0.0)
    frames = [encode_frame(0x80, CompactReport(1, s, 0, s, 1, 1).encode(), seq=s) for s in range(4)]
    got, send = ch.feed(frames[0] + frames[2] + frames[3], 0.0)
    assert [r.seq for r in got] == [0]
    assert send == [encode_nack(1, 2)]  # the NACK at once (the ACK of 0 was delayed: the NACK carries it)
    got, send = ch.feed(frames[1], 0.01)
    assert [r.seq for r in got] == [1, 2, 3] and send == [encode_ack(4)]


def test_full_reports_get_the_diagnosis_tag():
    ch = ReceiverChannel("rx0", diag_tag=42)
    got, _ = ch.feed(encode_frame(3, _full_payload()), 0.0)
    assert got[0].tag == 42 and got[0] == decode_report(_full_payload(), 42)
    assert ch.kinds["full"] == 1


def test_gateway_channel_decodes_messages_plain_or_transport_and_counts_the_rest():
    from xrloc_core.wire.gateway import TimeReply, TimeQuery, TxResult
    ch = GatewayChannel("gw")
    assert ch.open(0.0) == [encode_reset()]
    reply = TimeReply(5, 1234).frame()
    as_transport = encode_frame(0x80 | 0x21, TxResult(6, 0, 99).encode(), seq=0)
    echoed = TimeQuery(7).frame()                              # a host command heard back
    broken = encode_frame(0x22, b"\x01")                       # RX_PACKET far too short
    msgs, send = ch.feed(reply + as_transport + echoed + broken, 0.0)
    assert msgs == [TimeReply(5, 1234), TxResult(6, 0, 99)]
    assert send == []                                          # the ACK is delayed by up to 3 ms
    assert ch.next_deadline() == pytest.approx(0.003) and ch.tick(0.003) == [encode_ack(1)]
    assert ch.ignored.by_reason == {"unexpected_id": 1, "bad_message": 1}
    warnings = ch.take_warnings()
    assert warnings[0].startswith("gw: 1 frame with MIN id 3 ignored: not a gateway message")
    assert ch.status()["messages"] == 2

_reports = st.builds(CompactReport, st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 127),
                     st.integers(0, (1 << 40) - 1), st.integers(-32768, 32767), st.integers(-32768, 32767))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(_reports, st.integers(0, 63), st.booleans(),
                          st.sampled_from(["none", "log", "short", "noise"])), min_size=1, max_size=30),
       st.lists(st.integers(1, 60), min_size=1, max_size=20))
def test_any_mix_of_ids_framings_and_junk_yields_every_report_in_order(items, cuts):
    ch = ReceiverChannel("rx")
    ch.open(0.0)
    wire, expected, ignored, seq = bytearray(), [], 0, 0
    for rep, app_id, transport, junk in items:
        payload = rep.encode(extended=rep.tag > 255)
        if transport:
            wire += encode_frame(0x80 | app_id, payload, seq=seq & 0xFF)
            seq += 1
        else:
            wire += encode_frame(app_id, payload)
        expected.append(rep)
        if junk == "log":
            wire += encode_frame(app_id, b"\x09log")
            ignored += 1
        elif junk == "short":
            wire += encode_frame(app_id, bytes(7))
            ignored += 1
        elif junk == "noise":
            wire += b"\x00\x13\x55"
    data, got, i, k = bytes(wire), [], 0, 0
    while i < len(data):
        n = cuts[k % len(cuts)]
        got += ch.feed(data[i:i + n], i * 1e-6)[0]
        i, k = i + n, k + 1
    assert got == expected
    assert ch.ignored.total == ignored
    assert ch.transport.rn == seq & 0xFF
