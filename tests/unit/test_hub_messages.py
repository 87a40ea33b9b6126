"""The hub's intake without a broker: messages fed to ``Hub.message`` as the MQTT client would.
Every skipped message is counted by reason; module states follow status, silence and goodbyes."""

import math
import time

import orjson
import pytest

from server.hub import Hub
from server.hub_config import hub_config_from_mapping
from xrloc_core.fusion import Pose


def hub(**extra):
    doc = {"mqtt": {"url": "mqtt://127.0.0.1:1", "module": "hub"}, "server": {"port": 0},
           "modules": [{"name": "living", "x": 1.0, "y": 2.0, "yaw_deg": 90.0}, {"name": "bedroom"}],
           "hub": {"module_timeout_s": 1.0}, **extra}
    return Hub(hub_config_from_mapping(doc, None, {}))


def location(tag="t1", seq=1, t_us=None, pos=(0.5, 1.0, 0.0), sent_us=None):
    now = int(time.time() * 1e6) if t_us is None else t_us
    return orjson.dumps({"type": "location", "tag": tag, "seq": seq, "t_us": now - 2000, "pos": list(pos),
                         "vel": [0.0, 0.0, 0.0], "cov": [[1e-4, 0, 0], [0, 2e-4, 0], [0, 0, 0.01]],
                         "state": "tracking", "p_static": 0.9, "quality": {"receivers": 6, "nlos": False},
                         "latency_us": 800, "sent_us": now if sent_us is None else sent_us})


async def test_fixes_are_carried_into_the_site_and_bad_input_is_counted():
    h = hub()
    h.message("xrloc/living/tags/t1/location", location())
    (t,) = h.tag_views()
    # living at (1, 2) turned by 90 degrees: array (0.5, 1.0) is site (1 - 1.0, 2 + 0.5)
    assert t["pos"][:2] == pytest.approx([0.0, 2.5]) and t["modules"] == ["living"]
    mods = {m["name"]: m for m in h.report()["modules"]}
    assert mods["living"]["state"] == "online" and mods["living"]["fixes"] == 1
    # the bedroom has no pose yet: its fixes are skipped and counted until its hello brings one
    h.message("xrloc/bedroom/tags/t2/location", location("t2"))
    assert h.report()["modules"][1]["fixes_without_pose"] == 1 and len(h.tag_views()) == 1
    h.message("xrloc/bedroom/hello", orjson.dumps({"type": "hello", "site": {"x": 4.0, "y": 0.0, "yaw_deg": 180.0,
                                                                            "z": 0.0}}))
    h.message("xrloc/bedroom/tags/t2/location", location("t2", pos=(1.0, 1.0, 0.0)))
    t2 = {v["id"]: v for v in h.tag_views()}["t2"]
    assert t2["pos"][:2] == pytest.approx([3.0, -1.0])
    # garbage: not JSON, missing fields, a non-finite position, unknown modules and topics
    h.message("xrloc/living/tags/t1/location", b"{nope")
    h.message("xrloc/living/tags/t1/location", b'{"tag": "t1"}')
    h.message("xrloc/living/tags/t1/location", location(pos=(math.nan, 1.0, 0.0)).replace(b"NaN", b"1e999"))
    h.message("xrloc/living/status", b"[1, 2]")
    h.message("xrloc/kitchen/status", b"{}")
    h.message("xrloc/living/whatever", b"{}")
    st = h.report()
    assert st["modules"][0]["bad_messages"] == 4 and st["mqtt"]["subscriber"]["unknown_topics"] == 2
    h.message("xrloc/living/status", b"")  # a cleared retained topic: nothing to count
    assert h.report()["modules"][0]["bad_messages"] == 4


async def test_module_states_offline_stale_and_back():
    h = hub()
    h.message("xrloc/living/status", orjson.dumps({"state": "online"}))
    h.message("xrloc/living/tags/t1/location", location())
    assert h.tracks["t1"].latest
    h.message("xrloc/living/status", orjson.dumps({"state": "offline"}))  # its goodbye or last will
    assert h.report()["modules"][0]["state"] == "offline" and not h.tracks["t1"].latest
    h.message("xrloc/living/tags/t1/location", location(seq=2))  # a fix: alive again
    assert h.report()["modules"][0]["state"] == "online"
    h.check_modules(time.perf_counter() + 0.5)
    assert h.report()["modules"][0]["state"] == "online"
    h.check_modules(time.perf_counter() + 1.5)  # silent beyond module_timeout_s
    assert h.report()["modules"][0]["state"] == "stale" and not h.tracks["t1"].latest
    # the modules' tag events name the tags; a tag that left a module leaves its fusion at once
    h.message("xrloc/living/tags/t1/location", location(seq=3))
    h.message("xrloc/living/events", orjson.dumps({"type": "tag", "event": "renamed", "tag": "t1", "name": "left hand"}))
    assert h.tag_views()[0]["name"] == "left hand" and h.stream_tags()[0]["name"] == "left hand"
    h.message("xrloc/living/events", orjson.dumps({"type": "tag", "event": "left", "tag": "t1"}))
    assert not h.tracks["t1"].latest


async def test_two_modules_clocks_apart_are_put_on_the_hubs_clock():
    h = hub()
    h.message("xrloc/bedroom/hello", orjson.dumps({"type": "hello", "site": Pose(1.0, 2.0, 90.0).as_dict()}))
    now = int(time.time() * 1e6)
    # the bedroom's clock runs 5 s ahead: its fix times are mapped by its own offset
    for k in range(5):
        h.message("xrloc/living/tags/t1/location", location(seq=k, t_us=now + k * 10_000))
        h.message("xrloc/bedroom/tags/t1/location", location(seq=k, t_us=now + 5_000_000 + k * 10_000 + 3000))
    t = h.tracks["t1"]
    assert abs(t.latest["living"].t_s - t.latest["bedroom"].t_s) < 0.05  # not 5 s apart
    assert t.modules == ("bedroom", "living")  # the same point in the site: fused


async def test_a_waiting_tag_identified_on_a_module_goes_on_under_its_eui():
    h = hub(zones=[{"name": "z", "polygon": [[-1, 2], [1, 2], [1, 3], [-1, 3]], "margin_m": 0.0, "dwell_s": 0.0}])
    for k in range(3):
        h.message("xrloc/living/tags/addr-5/location", location("addr-5", seq=k))
    h.message("xrloc/bedroom/hello", orjson.dumps({"type": "hello", "site": Pose(9.0, 9.0, 0.0).as_dict()}))
    h.message("xrloc/bedroom/tags/addr-5/location", location("addr-5"))  # another room's addr-5: another tag
    assert h.zones.zones_of("addr-5@living") == ["z"] and set(h.tracks) == {"addr-5@living", "addr-5@bedroom"}
    h.message("xrloc/living/events", orjson.dumps({"type": "tag", "event": "identified", "tag": "70b3d59000000005",
                                                   "was": "addr-5", "name": ""}))
    assert set(h.tracks) == {"70b3d59000000005", "addr-5@bedroom"} and h.tracks["70b3d59000000005"].latest
    h.message("xrloc/living/tags/70b3d59000000005/location", location("70b3d59000000005", seq=3))
    t = {v["id"]: v for v in h.tag_views()}["70b3d59000000005"]
    assert t["fixes"] == 4 and t["zone"] == "z"


async def test_a_tag_no_module_reports_leaves_the_hub():
    h = hub()
    h.message("xrloc/living/tags/t1/location", location())
    h.message("xrloc/living/status", orjson.dumps({"state": "online"}))
    h.check_modules()
    assert [t["id"] for t in h.tag_views()] == ["t1"]
    h.tracks["t1"].last.t_s -= 31.0  # its last fix half a minute ago
    h.check_modules(time.perf_counter())
    assert h.tag_views() == [] and h.report()["fusion"]["forgotten"] == 1


async def test_the_hub_serves_the_stream_and_refuses_a_foreign_pages_handshake():
    import json

    import httpx
    import websockets

    h = hub()
    await h.start()  # the broker is unreachable: the subscriber backs off meanwhile
    try:
        ws_url = h.url.replace("http", "ws", 1) + "v1/stream"
        async with websockets.connect(ws_url) as ws:
            hello = json.loads(await ws.recv())
            assert hello["protocol"] == "xrloc/1" and hello["role"] == "hub" and hello["array"]["frame"] == "site"
        with pytest.raises(websockets.exceptions.InvalidStatus):
            async with websockets.connect(ws_url, origin="https://elsewhere.example"):
                pass
        async with httpx.AsyncClient() as c:
            st = (await c.get(h.url + "v1/status")).json()
            assert st["mqtt"]["subscriber"]["state"] in ("connecting", "backoff")
            assert (await c.get(h.url + "v1/tags/nope")).status_code == 404
    finally:
        await h.stop()
