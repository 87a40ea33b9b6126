"""Stream messages: the same fields in JSON and MessagePack, per-send fields appended to shared bytes."""

import json

import msgpack
import numpy as np
import pytest

from server.stream_messages import (decode_client, location_message, plain_message, render, reply,
                                    truth_message)
from xrloc_core.frames import frame_maps
from xrloc_core.measurement import Fix

MAPS = frame_maps()


def fix(seq=7, p_static=0.125):
    return Fix("t", seq, 0.07, 1.007, 2.0, 0.5, 0.1, -0.2, ((1e-4, 2e-5), (2e-5, 2e-4)), "tracking", p_static)


def decode(data):
    return json.loads(data) if isinstance(data, str) else msgpack.unpackb(data)


def send(msg, frame="array", encoding="json", now_ns=1_450_000, sent_us=99):
    enc, _ = msg.encoded(MAPS[frame], encoding)
    return decode(render([(enc, msg.read_ns)], encoding, now_ns, sent_us))


def test_location_fields_in_the_array_frame():
    m = location_message(fix(), "t", 123, read_ns=1_000_000, receivers=5, nlos=False)
    m.frame, m.z_var = 42, 0.01
    doc = send(m)
    assert doc == {"type": "location", "tag": "t", "seq": 7, "frame": 42, "t_us": 123,
                   "pos": [1.007, 2.0, 0.5], "vel": [0.1, -0.2, 0.0],
                   "cov": [[1e-4, 2e-5, 0.0], [2e-5, 2e-4, 0.0], [0.0, 0.0, 0.01]], "state": "tracking",
                   "p_static": 0.125, "quality": {"receivers": 5, "nlos": False}, "latency_us": 450, "sent_us": 99}


def test_p_static_passes_through_when_the_fix_has_it():
    import dataclasses
    import types

    f = fix(p_static=0.875)
    assert send(location_message(f, "t", 1, 0))["p_static"] == 0.875
    # a fix record without the field (another filter, an older record): no p_static on the wire
    bare = types.SimpleNamespace(**{k: v for k, v in dataclasses.asdict(f).items() if k != "p_static"})
    assert "p_static" not in send(location_message(bare, "t", 1, 0))


@pytest.mark.parametrize("frame", sorted(MAPS))
def test_msgpack_carries_the_same_fields_as_json(frame):
    m = location_message(fix(), "t", 123, read_ns=1_000_000, receivers=6)
    m.z_var = 0.04
    j, b = send(m, frame, "json"), send(m, frame, "msgpack")
    assert set(j) == set(b)
    for k in j:
        if k in ("pos", "vel", "cov"):
            assert np.ravel(b[k]) == pytest.approx(np.ravel(j[k]), rel=1e-6, abs=1e-9)  # float32 on the wire
        else:
            assert b[k] == j[k], k
    assert j["pos"] == pytest.approx(list(MAPS[frame].point(1.007, 2.0, 0.5)))


def test_unreal_is_in_centimetres_with_covariance_in_cm2():
    m = location_message(fix(), "t", 1, 0)
    m.z_var = 0.01
    doc = send(m, "unreal")
    assert doc["pos"] == [200.0, 100.7, 50.0] and doc["vel"] == [-20.0, 10.0, 0.0]
    assert doc["cov"][0][0] == pytest.approx(2.0) and doc["cov"][2][2] == pytest.approx(100.0)


def test_one_encoding_per_frame_and_encoding_shared_by_every_send():
    m = location_message(fix(), "t", 1, read_ns=1_000)
    firsts = [m.encoded(MAPS[f], e)[1] for f, e in [("unity", "json"), ("unity", "json"), ("unity", "msgpack"),
                                                     ("array", "json"), ("unity", "json")]]
    assert firsts == [True, False, True, True, False]
    p = plain_message({"type": "status", "x": 1})
    assert [p.encoded(MAPS[f], "json")[1] for f in ("unity", "array")] == [True, False]  # frame-free
    # the per-send fields differ, the shared bytes do not
    a = send(m, "unity", now_ns=5_000, sent_us=10)
    b = send(m, "unity", now_ns=9_000, sent_us=20)
    assert (a["latency_us"], a["sent_us"], b["latency_us"], b["sent_us"]) == (4, 10, 8, 20)
    assert {k: v for k, v in a.items() if k not in ("latency_us", "sent_us")} == \
        {k: v for k, v in b.items() if k not in ("latency_us", "sent_us")}


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_batches_are_lists_and_messages_without_latency_get_only_sent_us(encoding):
    msgs = [location_message(fix(s), "t", s, read_ns=1000) for s in range(3)]
    msgs += [truth_message("t", 5, (1.0, 2.0, 0.0)), plain_message({"type": "status", "n": 1})]
    msgs += [plain_message({"type": "tag", "event": "lost", "tag": f"t{i}"}) for i in range(20)]  # > 15: array16
    parts = [(m.encoded(MAPS["unity"], encoding)[0], m.read_ns) for m in msgs]
    doc = decode(render(parts, encoding, 2_000_000, 7))
    assert isinstance(doc, list) and [d["type"] for d in doc[:5]] == ["location"] * 3 + ["truth", "status"]
    assert [d["seq"] for d in doc[:3]] == [0, 1, 2] and all(d["latency_us"] == 1999 for d in doc[:3])
    assert "latency_us" not in doc[3] and doc[3]["sent_us"] == 7 and doc[3]["pos"] == [1.0, 0.0, 2.0]
    assert len(doc) == 25 and doc[-1]["tag"] == "t19"


def test_wide_messages_keep_their_fields():
    doc = {"type": "status", **{f"k{i}": i for i in range(20)}}  # a map16 header in MessagePack
    enc, _ = plain_message(doc).encoded(MAPS["array"], "msgpack")
    assert decode(render([(enc, 0)], "msgpack", 0, 3)) == {**doc, "sent_us": 3}


def test_replies_and_client_messages_in_both_encodings():
    assert json.loads(reply({"type": "pong", "id": 1}, "json")) == {"type": "pong", "id": 1}
    assert msgpack.unpackb(reply({"type": "pong", "id": 1}, "msgpack")) == {"type": "pong", "id": 1}
    assert decode_client('{"type": "ping"}') == {"type": "ping"}
    assert decode_client(msgpack.packb({"type": "ping", "id": 2})) == {"type": "ping", "id": 2}
    for bad in ("{oops", b"\xc1", b"\x92\x01"):
        with pytest.raises(ValueError):
            decode_client(bad)
