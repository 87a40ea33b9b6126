"""Two demos (two modules with different poses) on a real mosquitto and an ``xrloc hub``: the stream
client, unchanged, sees both rooms' tags in the site frame within 3 cm of the truth carried into
it; a tag in the doorway both modules see is fused; a module that goes silent times out and the
doorway tag is handed over without a jump; a module that stops cleanly is offline at once."""

import asyncio
import math
import signal
import statistics
import time

import numpy as np
import pytest
from xrloc_client import Client

from tests.mqtt_tools import Mosquitto, Recorder, XrlocProcess, script
from xrloc_core.fusion import Pose

DOOR = "70b3d59000000042"
SOFA = "70b3d59000000011"
BED = "70b3d59000000021"
LIVING = Pose(0.0, 0.0, 0.0)
BEDROOM = Pose(4.5, 5.0, 180.0)
"""The bedroom's array looks at the living room's across an overlap x 1.5..3, y 2..3 (site)."""
DOOR_SITE = (2.2, 2.5)
SOFA_SITE = (1.2, 1.2)
MODULE_TIMEOUT_S = 1.0


def to_array(pose, x, y):
    c, s = math.cos(math.radians(pose.yaw_deg)), math.sin(math.radians(pose.yaw_deg))
    dx, dy = x - pose.x, y - pose.y
    return c * dx + s * dy, -s * dx + c * dy


def still(eui, site_xy, pose):
    x, y = to_array(pose, *site_xy)
    return eui, [(0.0, x, y), (900.0, x, y)]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("hub")
    broker = Mosquitto(d)
    (d / "living.toml").write_text("[mqtt]\nmodule = \"living\"\n[site]\nx = 100.0\n")  # the hub's pose wins
    (d / "bedroom.toml").write_text(f"[mqtt]\nmodule = \"bedroom\"\n[site]\nx = {BEDROOM.x}\ny = {BEDROOM.y}\n"
                                    f"yaw_deg = {BEDROOM.yaw_deg}\n")
    bed_path = []
    for k in range(300):  # back and forth in the bedroom, 3 s a way
        bed_path += [(6.0 * k, 1.0, 1.0), (6.0 * k + 3.0, 2.0, 1.5)]
    living = script(d / "living.jsonl", {"door": still(DOOR, DOOR_SITE, LIVING), "sofa": still(SOFA, SOFA_SITE, LIVING)})
    bedroom = script(d / "bedroom.jsonl", {"door": still(DOOR, DOOR_SITE, BEDROOM), "bed": (BED, bed_path)})
    (d / "hub.toml").write_text(f"""
[mqtt]
url = "{broker.url}"
module = "hub"
[server]
port = 0
[hub]
module_timeout_s = {MODULE_TIMEOUT_S}
[[modules]]
name = "living"
x = 0.0
y = 0.0
yaw_deg = 0.0
[[modules]]
name = "bedroom"
[[zones]]
name = "doorway"
polygon = [[1.9, 2.2], [2.5, 2.2], [2.5, 2.8], [1.9, 2.8]]
""")
    rec = Recorder(broker.port, ["xrloc/#"])
    procs = {name: XrlocProcess(d, name, ["demo", "--port", "0", "--rate", "50", "--seed", str(seed), "--script", path,
                                          "--mqtt", broker.url, "--config", str(d / f"{name}.toml")])
             for name, seed, path in (("living", 3, living), ("bedroom", 4, bedroom))}
    procs["hub"] = XrlocProcess(d, "hub", ["hub", "--config", str(d / "hub.toml")])
    try:
        for p in procs.values():
            p.wait_url()
        procs["living"].wait_tracking(2)
        procs["bedroom"].wait_tracking(2)
        time.sleep(2.0)  # freshly joined tags settle their slots
        yield broker, procs, rec
    finally:
        for p in procs.values():
            p.stop()
        rec.close()
        broker.stop()


async def collect(c, seconds, out):
    end = time.monotonic() + seconds
    it = c.messages()
    while time.monotonic() < end:
        try:
            out.append(await asyncio.wait_for(it.__anext__(), max(0.01, end - time.monotonic())))
        except asyncio.TimeoutError:
            break
    return out


def err(m, xy):
    return math.hypot(m["pos"][0] - xy[0], m["pos"][1] - xy[1])


async def test_both_rooms_in_the_site_frame_fused_in_the_doorway_then_a_handover(site):
    broker, procs, rec = site
    hub = procs["hub"]
    t_mqtt = time.monotonic()
    async with Client(hub.stream) as c:  # the client package, unchanged
        assert c.hello["protocol"] == "xrloc/1" and c.hello["role"] == "hub"
        assert c.hello["array"]["frame"] == "site" and len(c.hello["array"]["antennas"]) == 12
        msgs = await collect(c, 4.0, [])
        locs = [m for m in msgs if m["type"] == "location"]
        by = {t: [m for m in locs if m["tag"] == t and m["state"] == "tracking"] for t in (DOOR, SOFA, BED)}
        assert all(len(v) > 50 for v in by.values()), {t: len(v) for t, v in by.items()}

        # truth carried into the site frame: still tags within 3 cm
        for tag, xy in ((SOFA, SOFA_SITE), (DOOR, DOOR_SITE)):
            errors = [err(m, xy) for m in by[tag]]
            assert np.percentile(errors, 90) < 0.03, (tag, np.percentile(errors, [50, 90]))
        assert {tuple(m["modules"]) for m in by[SOFA]} == {("living",)}
        door_both = [m for m in by[DOOR] if m["modules"] == ["bedroom", "living"]]
        assert len(door_both) > 0.9 * len(by[DOOR])
        # fused: more certain than either module alone (their own fixes, from the broker)
        own = {mod: [d for d in rec.docs(f"xrloc/{mod}/tags/{DOOR}/location", t_mqtt) if d["state"] == "tracking"]
               for mod in ("living", "bedroom")}
        trace = lambda m: m["cov"][0][0] + m["cov"][1][1]  # noqa: E731 (a rotation keeps the trace)
        fused_tr = statistics.median(trace(m) for m in door_both)
        assert fused_tr < 0.9 * min(statistics.median(trace(m) for m in v) for v in own.values())

        # the moving bedroom tag: each hub fix is the bedroom's own fix, turned by 180 degrees and shifted
        bed_own = {d["seq"]: d for d in rec.docs(f"xrloc/bedroom/tags/{BED}/location", t_mqtt)}
        fm = BEDROOM.frame_map()
        matched = 0
        for m in by[BED]:
            src = bed_own.get(m["source"]["seq"])
            if m["source"]["module"] != "bedroom" or src is None:
                continue
            matched += 1
            assert m["pos"] == pytest.approx(fm.point(*src["pos"]), abs=2e-5)
            assert m["vel"][:2] == pytest.approx(fm.vector(*src["vel"])[:2], abs=2e-4)
            C = np.array(src["cov"])
            R = np.array(fm.A)
            assert np.array(m["cov"])[:2, :2] == pytest.approx((R @ C @ R.T)[:2, :2], rel=2e-3, abs=1e-9)
        assert matched > 0.8 * len(by[BED])
        # the hub's zones (site frame): the doorway tag entered before this client came, on the hub's
        # events (under its EUI, or under a module's address for it before it joined that module)
        assert any(m["type"] == "zone" and m["event"] == "enter" and m["zone"] == "doorway"
                   and (m["tag"] == DOOR or m["tag"].startswith("addr-")) for m in rec.docs("xrloc/hub/events"))

        status = hub.get("v1/status")
        mods = {m["name"]: m for m in status["modules"]}
        assert mods["living"]["state"] == mods["bedroom"]["state"] == "online"
        assert mods["living"]["pose_source"] == "config" and mods["living"]["pose"]["x"] == 0.0
        assert mods["bedroom"]["pose_source"] == "hello" and mods["bedroom"]["pose"]["yaw_deg"] == 180.0
        tags = {t["id"]: t for t in hub.get("v1/tags")}
        assert tags[DOOR]["zone"] == "doorway" and tags[DOOR]["modules"] == ["bedroom", "living"]
        # the disagreement of the two modules on the doorway tag (site frame)
        mean = lambda v, i: statistics.fmean(d["pos"][i] for d in v)  # noqa: E731
        pl = LIVING.frame_map().point(mean(own["living"], 0), mean(own["living"], 1), 0.0)
        pb = BEDROOM.frame_map().point(mean(own["bedroom"], 0), mean(own["bedroom"], 1), 0.0)
        disagreement = math.hypot(pl[0] - pb[0], pl[1] - pb[1])

        # the living room's module freezes (its connection stays open): stale after the timeout,
        # and the doorway tag goes on from the bedroom's module alone, without a jump
        procs["living"].signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            after = []
            while time.monotonic() - t_stop < 6.0:
                await collect(c, 0.25, after)
                if {m["name"]: m["state"] for m in hub.get("v1/status")["modules"]}["living"] == "stale":
                    break
            stale_s = time.monotonic() - t_stop
            assert MODULE_TIMEOUT_S - 0.1 < stale_s < MODULE_TIMEOUT_S + 2.0, stale_s
            await collect(c, 1.0, after)
        finally:
            procs["living"].signal(signal.SIGCONT)
        door = [m for m in msgs + after if m["type"] == "location" and m["tag"] == DOOR and m["state"] == "tracking"]
        assert door[-1]["modules"] == ["bedroom"]
        steps = [math.hypot(b["pos"][0] - a["pos"][0], b["pos"][1] - a["pos"][1]) for a, b in zip(door, door[1:])]
        assert max(steps) < disagreement + 0.005, (max(steps), disagreement)
        assert not [m for m in after[len(after) // 2:] if m["type"] == "location" and m["tag"] == SOFA]
        assert hub.get(f"v1/tags/{DOOR}")["handovers"] >= 1

        # back: online again and fused again
        await asyncio.sleep(0.5)
        for _ in range(40):
            if hub.get(f"v1/tags/{DOOR}")["modules"] == ["bedroom", "living"]:
                break
            await asyncio.sleep(0.25)
        assert hub.get(f"v1/tags/{DOOR}")["modules"] == ["bedroom", "living"]

        # the bedroom's module stops cleanly: offline at once (its goodbye), not after the timeout
        procs["bedroom"].stop()
        t_off = time.monotonic()
        for _ in range(40):
            if {m["name"]: m["state"] for m in hub.get("v1/status")["modules"]}["bedroom"] == "offline":
                break
            await asyncio.sleep(0.1)
        assert {m["name"]: m["state"] for m in hub.get("v1/status")["modules"]}["bedroom"] == "offline"
        assert time.monotonic() - t_off < 3.0

    # the hub publishes the site too: its retained hello, and the fused fixes in the site frame
    hello = rec.docs("xrloc/hub/hello")[-1]
    assert hello["role"] == "hub" and hello["frame"] == "site" and hello["modules"] == ["living", "bedroom"]
    fused = rec.docs(f"xrloc/hub/tags/{DOOR}/location", t_mqtt)
    assert fused and err(fused[len(fused) // 2], DOOR_SITE) < 0.03
