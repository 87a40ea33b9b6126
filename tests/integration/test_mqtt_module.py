"""A demo publishing to a real mosquitto: hello, status, every tag's locations at the configured
rate, zone events with hysteresis on the stream and on MQTT, Home Assistant discovery; the broker
killed and restarted: publishing resumes, the pipeline's latency unaffected; a clean stop leaves
``offline``."""

import asyncio
import json
import statistics
import time

import pytest
import websockets

from tests.mqtt_tools import Mosquitto, Recorder, XrlocProcess, script

RATE_HZ = 50.0
MAX_RATE_HZ = 10.0
ZONE = [[0.5, 1.0], [1.5, 1.0], [1.5, 2.0], [0.5, 2.0]]


def walker():
    """Back and forth across the zone's right border (x = 1.5) every 6 s at 0.8 m/s, pausing 1 s at each end."""
    pts, t = [], 0.0
    while t < 600:
        pts += [(t, 0.8, 1.5), (t + 2.0, 2.4, 1.5), (t + 3.0, 2.4, 1.5), (t + 5.0, 0.8, 1.5)]
        t += 6.0
    return pts


@pytest.fixture(scope="module")
def module(tmp_path_factory):
    d = tmp_path_factory.mktemp("mqtt-module")
    broker = Mosquitto(d)
    cfg = d / "extra.toml"
    cfg.write_text(f"""
[mqtt]
max_rate_hz = {MAX_RATE_HZ}
home_assistant = true
[site]
x = 4.0
y = 1.0
yaw_deg = 90.0
[[zones]]
name = "sofa"
polygon = {ZONE}
""")
    path = script(d / "tags.jsonl", {"walker": (None, walker()),
                                     "still": ("70b3d59000000077", [(0.0, 2.0, 2.5), (600.0, 2.0, 2.5)])})
    rec = Recorder(broker.port, ["xrloc/#", "homeassistant/#"])
    demo = XrlocProcess(d, "demo", ["demo", "--port", "0", "--rate", str(RATE_HZ), "--seed", "5", "--script", path,
                                    "--mqtt", broker.url, "--module", "living", "--config", str(cfg)])
    try:
        demo.wait_url()
        demo.tags = demo.wait_tracking(2)
        time.sleep(2.0)  # the MAC settles the slots of freshly joined tags (a second without fixes)
        yield broker, demo, rec
    finally:
        demo.stop()
        rec.close()
        broker.stop()


def test_hello_status_and_every_tags_locations_at_the_configured_rate(module):
    broker, demo, rec = module
    hello = rec.wait(lambda: rec.docs("xrloc/living/hello"), 10, "the hello")[-1]
    assert hello["type"] == "hello" and hello["protocol"] == "xrloc/1" and hello["module"] == "living"
    assert hello["frame"] == "array" and len(hello["array"]["antennas"]) == 6 and hello["array"]["room"]["max"] == [3.0, 3.0]
    assert hello["site"] == {"x": 4.0, "y": 1.0, "yaw_deg": 90.0, "z": 0.0}
    assert hello["zones"] == [{"name": "sofa", "polygon": ZONE}] and hello["max_rate_hz"] == MAX_RATE_HZ
    t0 = time.monotonic()
    time.sleep(3.0)
    window = time.monotonic() - t0
    for tag in demo.tags:
        locs = rec.docs(f"xrloc/living/tags/{tag}/location", t0)
        assert abs(len(locs) - MAX_RATE_HZ * window) <= 4, (tag, len(locs))  # 10 Hz of the 50 Hz fixes
        f = locs[-1]
        assert f["type"] == "location" and f["tag"] == tag and len(f["pos"]) == 3 and len(f["cov"]) == 3
        assert f["state"] in ("tracking", "converging") and f["latency_us"] > 0 and f["sent_us"] > f["t_us"]
        seqs = [x["seq"] for x in locs]
        assert len(set(seqs)) == len(seqs)  # thinned, never repeated
    statuses = rec.docs("xrloc/living/status", t0)
    assert 2 <= len(statuses) <= 5 and statuses[-1]["state"] == "online" and statuses[-1]["module"] == "living"
    st = demo.get("v1/status")["mqtt"]
    assert st["state"] == "connected" and st["published"] > 0 and st["thinned_max_rate"] > 0
    # retained: a subscriber that comes later gets hello and status at once
    late = Recorder(broker.port, ["xrloc/living/hello", "xrloc/living/status"])
    try:
        got = late.wait(lambda: {m[1] for m in late.since() if m[3]} >= {"xrloc/living/hello", "xrloc/living/status"},
                        5, "retained hello and status")
        assert got
    finally:
        late.close()


async def test_zone_events_with_hysteresis_on_the_stream_and_on_mqtt(module):
    broker, demo, rec = module
    walker_id = next(t for t in demo.tags if t != "70b3d59000000077")
    t0 = time.monotonic()
    got = []
    async with websockets.connect(demo.stream + "?types=zone") as ws:
        json.loads(await ws.recv())  # hello
        end = time.monotonic() + 13.0
        while time.monotonic() < end:
            try:
                got.append(json.loads(await asyncio.wait_for(ws.recv(), end - time.monotonic())))
            except asyncio.TimeoutError:
                break
    stream = [(m["event"], m["tag"], m["t_us"]) for m in got if m["type"] == "zone"]
    # the walker crosses the border twice every 6 s: 4 events in 13 s, alternating, never a flicker
    assert 3 <= len(stream) <= 5, stream
    assert all(e[1] == walker_id for e in stream)
    kinds = [e[0] for e in stream]
    assert all(a != b for a, b in zip(kinds, kinds[1:]))
    gaps = [(b[2] - a[2]) / 1e6 for a, b in zip(stream, stream[1:])]
    assert all(1.5 < g < 4.5 for g in gaps), gaps  # 2.75 s inside, 3.25 s outside per lap
    await asyncio.sleep(0.3)
    mq = [(m["event"], m["tag"], m["t_us"]) for m in rec.docs("xrloc/living/events", t0 - 0.5) if m["type"] == "zone"]
    assert [e for e in mq if e in stream] == stream  # the same events on the broker
    # the still tag (in no zone) is at home; the walker's retained zone follows its events
    states = {m[1]: m[2].decode() for m in rec.since() if m[1].endswith("/zone")}
    assert states["xrloc/living/tags/70b3d59000000077/zone"] == "home"
    assert states[f"xrloc/living/tags/{walker_id}/zone"] == ("sofa" if kinds[-1] == "enter" else "home")
    tags = {t["id"]: t for t in demo.get("v1/tags")}
    assert tags["70b3d59000000077"]["zone"] is None and "zones" in tags[walker_id]


def test_home_assistant_discovery_makes_each_tag_a_device_tracker(module):
    broker, demo, rec = module
    configs = {m[1]: json.loads(m[2]) for m in rec.since() if m[1].startswith("homeassistant/")}
    for tag in demo.tags:
        topic = f"homeassistant/device_tracker/xrloc_living/{tag}/config"
        assert topic in configs, sorted(configs)
        c = configs[topic]
        assert c["state_topic"] == f"xrloc/living/tags/{tag}/zone" and c["availability_topic"] == "xrloc/living/status"
        assert c["unique_id"].endswith(tag) and c["payload_home"] == "home" and c["payload_not_home"] == "not_home"
        assert c["device"]["identifiers"] == [f"xrloc_{tag}"]


async def test_broker_killed_and_restarted_publishing_resumes_pipeline_latency_unaffected(module):
    broker, demo, rec = module

    async def latencies(seconds):
        out = []
        async with websockets.connect(demo.stream + "?types=location") as ws:
            json.loads(await ws.recv())
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except asyncio.TimeoutError:
                    continue
                for x in (m if isinstance(m, list) else [m]):
                    out.append(x["latency_us"])
        return out

    before = statistics.median(await latencies(2.0))
    broker.kill()
    during = statistics.median(await latencies(3.0))  # the publisher backs off meanwhile
    st = demo.get("v1/status")["mqtt"]
    assert st["state"] in ("backoff", "connecting") and st["losses"] == 1 and st["dropped"]["offline"] > 0
    broker.start()
    t_up = time.monotonic()
    again = Recorder(broker.port, ["xrloc/living/#"])
    try:
        again.wait(lambda: again.docs("xrloc/living/hello"), 20, "the hello after the restart")
        for tag in demo.tags:
            again.wait(lambda: again.docs(f"xrloc/living/tags/{tag}/location"), 10, f"{tag}'s locations again")
        print(f"publishing resumed {time.monotonic() - t_up:.1f} s after the restart")
    finally:
        again.close()
    st = demo.get("v1/status")["mqtt"]
    assert st["state"] == "connected" and st["connects"] == 2 and st["losses"] == 1
    # the pipeline never waited for the broker: its latency is what it was (load noise aside)
    assert during < max(2.0 * before, before + 2000), (before, during)


def test_a_clean_stop_leaves_offline_on_the_status_topic(module):
    broker, demo, rec = module
    watcher = Recorder(broker.port, ["xrloc/living/status"])
    try:
        watcher.wait(lambda: watcher.docs("xrloc/living/status"), 5, "a status")
        assert demo.stop() == 0
        doc = watcher.wait(lambda: [d for d in watcher.docs("xrloc/living/status") if d["state"] == "offline"],
                           10, "offline")[-1]
        assert doc["module"] == "living" and doc["mqtt"]["published"] > 0
    finally:
        watcher.close()
