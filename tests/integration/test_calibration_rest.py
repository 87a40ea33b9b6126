"""The live calibration workflow through the real daemon on pseudo-terminals (MAC off).

Biased blinks (``random_bias``, the hardware magnitudes) are framed as the receiver firmware frames
them and written to the ptys; a tag is "held" at the surveyed points by moving where the feeder
simulates it. Captures, solves, applies, rollbacks, refusals, auth and restarts all go through
HTTP, as an operator's client would.
"""

import asyncio
import dataclasses
import math

import httpx
import numpy as np
import pytest

from server.daemon import Daemon
from tests.conftest import daemon_config
from xrloc_core.calibration import PointSamples, calibration_to_toml, solve_calibration
from xrloc_core.geometry import paper_setup
from xrloc_core.sim.bias import random_bias
from xrloc_core.sim.blinks import simulate_blinks

TOKEN = "cal-t0ken"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SETUP = paper_setup()
POINTS = {"p1": [0.7, 1.0, 0.0], "p2": [2.3, 1.4, 0.0], "p3": [1.4, 2.6, 0.0]}
HELD = 7          # address of the tag carried to the points
WATCHED = 9       # a second tag that stays put: its running filter must pick up the new bias
WATCHED_AT = (2.1, 0.9)
RATE_HZ = 200.0   # fast blinks keep the captures short
BLINKS = 60


class BiasedFeeder:
    """Blinks of tags at positions that can be changed while running, with the receivers' bias."""

    def __init__(self, rx, bias, positions: dict[int, tuple[float, float]], seed: int = 0):
        self.rx = rx
        self.bias = bias
        self.positions = dict(positions)
        self.rng = np.random.default_rng(seed)
        self.k = 0

    async def run(self):
        period = 1.0 / RATE_HZ
        while True:
            for addr, pos in list(self.positions.items()):
                toa, ph = simulate_blinks(SETUP, np.array([pos]), self.rng, bias=self.bias)
                self.rx.write_blink(addr, self.k, self.k * period, toa[0], ph[0])
            self.k += 1
            await asyncio.sleep(period)


def config(rx, state, **kw):
    return daemon_config(rx.paths, state, token=TOKEN, **kw)


@pytest.fixture
def bias(request):
    return random_bias(6, np.random.default_rng(getattr(request, "param", 11)))


@pytest.fixture
async def daemon(pty_receivers, tmp_path):
    d = Daemon(config(pty_receivers, tmp_path / "state"), seed=3)
    await d.start()
    yield d
    await d.stop()


@pytest.fixture
async def feeder(daemon, pty_receivers, bias):
    f = BiasedFeeder(pty_receivers, bias, {HELD: (1.5, 1.5), WATCHED: WATCHED_AT})
    task = daemon.tasks.spawn("test-feeder", f.run())
    yield f
    task.cancel()


def client(d):
    return httpx.AsyncClient(base_url=d.url, timeout=10.0, headers=AUTH)


async def wait_for(pred, timeout_s=10.0, step_s=0.05):
    t = 0.0
    while True:
        v = await pred()
        if v:
            return v
        await asyncio.sleep(step_s)
        t += step_s
        if t > timeout_s:
            raise AssertionError("condition not met in time")


async def capture(c, feeder, sid, name, blinks=BLINKS, position=None):
    """Hold the tag at ``name``, capture it, wait until complete; returns the progress seen."""
    pos = POINTS[name] if position is None else position
    feeder.positions[HELD] = tuple(pos[:2])
    await asyncio.sleep(0.05)  # blinks from the way there are still being assembled
    r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                     json={"name": name, "position": pos, "tag": f"addr-{HELD}", "blinks": blinks})
    assert r.status_code == 202, r.text
    assert r.json()["state"] == "capturing" and r.json()["required"] == blinks
    seen = []

    async def done():
        p = next(p for p in (await c.get(f"/v1/calibration/sessions/{sid}")).json()["points"] if p["name"] == name)
        seen.append(p["captured"])
        return p if p["state"] == "complete" else None

    p = await wait_for(done)
    assert p["captured"] == blinks and seen == sorted(seen)
    return seen


def fix_error(d, addr):
    live = d.pipeline.tags.get(f"addr-{addr}")
    if live is None or live.last_fix is None:
        return math.inf
    return math.hypot(live.last_fix.x - WATCHED_AT[0], live.last_fix.y - WATCHED_AT[1])


def offline_calibration(bias, setup=SETUP, seed=5):
    """A calibration solved in process from simulated blinks at the three points."""
    rng = np.random.default_rng(seed)
    samples = []
    for name, p in POINTS.items():
        toa, ph = simulate_blinks(setup, np.tile(p, (100, 1)), rng, bias=bias)
        samples.append(PointSamples(name, np.array(p), toa, ph))
    return solve_calibration(setup, samples)


@pytest.mark.parametrize("bias", [11, 4], indirect=True)
async def test_capture_solve_apply_rollback_and_restart(daemon, feeder, bias, pty_receivers, tmp_path):
    d = daemon
    old = offline_calibration(random_bias(6, np.random.default_rng(99)))  # a calibration of other hardware
    old_rec = d.store.add_calibration(calibration_to_toml(old), old.fingerprint, name="old", activate=False)
    async with client(d) as c:
        r = await c.post("/v1/calibration/sessions", json={"name": "bench", "blinks": BLINKS})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["state"] == "open" and r.json()["points"] == [] and r.json()["array_matches"]
        await wait_for(lambda: _fixes(d, WATCHED, 20))
        uncalibrated_error = fix_error(d, WATCHED)

        progress = [await capture(c, feeder, sid, name) for name in POINTS]
        assert any(0 < v < BLINKS for seen in progress for v in seen), "no intermediate progress was visible"
        # the captures took the held tag's blinks only, each at its own point
        s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
        assert [(p["name"], p["captured"], p["position"]) for p in s["points"]] == \
               [(n, BLINKS, p) for n, p in POINTS.items()]

        r = await c.post(f"/v1/calibration/sessions/{sid}/solve", json={})
        assert r.status_code == 200, r.text
        res = r.json()["result"]
        assert r.json()["state"] == "solved"
        assert len(res["receivers"]) == 6 and [p["name"] for p in res["points"]] == list(POINTS)
        ref = res["reference"]
        assert res["receivers"][ref]["alpha_deg"] == 0.0 and res["points"][0]["phase_residual_deg"][ref] is None
        assert 0 < res["accuracy"]["predicted_position_error_m"] < 0.05
        assert any("cannot reveal a bad" in w for w in res["warnings"])

        assert (await c.get("/v1/calibration")).json()["active"] is None
        r = await c.post(f"/v1/calibration/sessions/{sid}/apply", json={})
        assert r.status_code == 200, r.text
        ov = r.json()
        new_version = ov["active"]
        assert ov["source"] == "store" and ov["calibrated"] and new_version != old_rec.id
        assert [v["version"] for v in ov["versions"]] == [old_rec.id, new_version]
        assert (await c.get("/v1/array")).json()["calibrated"]

        # the watched tag's running filter switches to the new bias and converges on its true spot
        await wait_for(lambda: _settled(d, WATCHED, 0.05), timeout_s=15.0)
        assert uncalibrated_error > 0.10, "the uncalibrated fix was already good: the test proves nothing"

        # closed once applied
        r = await c.post(f"/v1/calibration/sessions/{sid}/apply", json={})
        assert r.status_code == 409
        r = await c.post(f"/v1/calibration/sessions/{sid}/points", json={"name": "p4", "position": [1, 1],
                                                                         "tag": "addr-7"})
        assert r.status_code == 409 and "closed" in r.json()["message"]

        # rollback to the old version and forward again; the daemon's bias follows
        r = await c.put("/v1/calibration/active", json={"version": old_rec.id})
        assert r.status_code == 200 and r.json()["active"] == old_rec.id
        assert np.allclose(d.bias.alpha, old.bias.alpha)
        r = await c.put("/v1/calibration/active", json={"version": new_version})
        assert r.status_code == 200 and r.json()["active"] == new_version
        v = (await c.get(f"/v1/calibration/versions/{new_version}")).json()
        assert v["toml"].startswith("#") and v["array_matches"] and v["stored_active"]
    await d.stop()

    d2 = Daemon(config(pty_receivers, tmp_path / "state"), seed=3)  # restart on the same state
    await d2.start()
    try:
        async with client(d2) as c:
            assert (await c.get("/v1/array")).json()["calibrated"]
            ov = (await c.get("/v1/calibration")).json()
            assert ov["active"] == new_version and ov["source"] == "store"
            s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
            assert s["state"] == "applied" and s["calibration_version"] == new_version
            assert [p["captured"] for p in s["points"]] == [BLINKS] * 3
        assert np.allclose(d2.bias.alpha, d.bias.alpha)
    finally:
        await d2.stop()


async def _fixes(d, addr, n):
    live = d.pipeline.tags.get(f"addr-{addr}")
    return live is not None and live.fixes >= n


async def _settled(d, addr, tol_m):
    return fix_error(d, addr) < tol_m


async def test_a_restart_keeps_acknowledged_blinks_and_the_capture_resumes(daemon, feeder, pty_receivers,
                                                                            tmp_path):
    d = daemon
    async with client(d) as c:
        sid = (await c.post("/v1/calibration/sessions", json={})).json()["id"]
        feeder.positions[HELD] = tuple(POINTS["p1"][:2])
        r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                         json={"name": "p1", "position": POINTS["p1"][:2], "tag": f"addr-{HELD}", "blinks": 5000})
        assert r.status_code == 202 and r.json()["position"] == POINTS["p1"]  # z from the room's tag height

        async def some():
            p = (await c.get(f"/v1/calibration/sessions/{sid}")).json()["points"][0]
            return p["captured"] if p["captured"] >= 40 else None

        acked = await wait_for(some)
    await d.stop()  # mid-capture
    d2 = Daemon(config(pty_receivers, tmp_path / "state"), seed=3)
    await d2.start()
    try:
        task = d2.tasks.spawn("test-feeder", feeder.run())
        async with client(d2) as c:
            p = (await c.get(f"/v1/calibration/sessions/{sid}")).json()["points"][0]
            assert p["captured"] >= acked and p["state"] == "incomplete"
            kept = p["captured"]
            r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                             json={"name": "p1", "position": POINTS["p1"], "tag": f"addr-{HELD}", "blinks": 5000})
            assert r.status_code == 202 and r.json()["state"] == "capturing" and r.json()["captured"] == kept

            async def more():
                p = (await c.get(f"/v1/calibration/sessions/{sid}")).json()["points"][0]
                return p["captured"] > kept + 20

            await wait_for(more)
            # moving a point is refused; deleting it stops the capture and forgets its blinks
            r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                             json={"name": "p1", "position": [1.0, 1.0], "tag": f"addr-{HELD}"})
            assert r.status_code == 409 and "DELETE" in r.json()["message"]
            assert (await c.delete(f"/v1/calibration/sessions/{sid}/points/p1")).status_code == 204
            s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
            assert s["points"] == [] and not s["capturing"]
        task.cancel()
    finally:
        await d2.stop()


async def test_a_refused_solve_is_422_and_is_never_applied(daemon, feeder):
    async with client(daemon) as c:
        sid = (await c.post("/v1/calibration/sessions", json={"blinks": 20})).json()["id"]
        for name in ("p1", "p2"):
            await capture(c, feeder, sid, name, blinks=20)
        r = await c.post(f"/v1/calibration/sessions/{sid}/solve", json={})
        assert r.status_code == 422 and r.json()["error"] == "calibration_refused"
        assert "at least 3" in r.json()["message"]
        s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
        assert s["state"] == "open" and "at least 3" in s["error"] and s["result"] is None
        r = await c.post(f"/v1/calibration/sessions/{sid}/apply", json={})
        assert r.status_code == 409 and "solve" in r.json()["message"]
        # a third point 10 cm from another one: the solver's geometry check refuses it
        await capture(c, feeder, sid, "p3", blinks=20, position=[0.8, 1.0, 0.0])
        r = await c.post(f"/v1/calibration/sessions/{sid}/solve", json={})
        assert r.status_code == 422 and "apart" in r.json()["message"]
        r = await c.post(f"/v1/calibration/sessions/{sid}/solve", json={"reference": 9})
        assert r.status_code == 422 and "reference receiver 9" in r.json()["message"]
        ov = (await c.get("/v1/calibration")).json()
        assert ov["active"] is None and not ov["calibrated"] and ov["versions"] == []
    assert daemon.bias is None


async def test_calibrations_of_another_array_are_refused(pty_receivers, tmp_path):
    state = tmp_path / "state"
    d = Daemon(config(pty_receivers, state))
    await d.start()
    try:
        other = paper_setup(aperture_m=0.8)
        cal = offline_calibration(random_bias(6, np.random.default_rng(1)), setup=other)
        rec = d.store.add_calibration(calibration_to_toml(cal), cal.fingerprint, activate=False)
        async with client(d) as c:
            r = await c.put("/v1/calibration/active", json={"version": rec.id})
            assert r.status_code == 422 and r.json()["error"] == "wrong_array"
            assert cal.fingerprint in r.json()["message"]
            ov = (await c.get("/v1/calibration")).json()
            assert ov["active"] is None and ov["versions"][0]["array_matches"] is False
            sid = (await c.post("/v1/calibration/sessions", json={})).json()["id"]
            # a calibration file of the other array is refused on upload too; one of this array is taken
            r = await c.post("/v1/calibration/versions", json={"toml": calibration_to_toml(cal), "activate": True})
            assert r.status_code == 422 and "made for array" in r.json()["message"]
            mine = offline_calibration(random_bias(6, np.random.default_rng(2)))
            r = await c.post("/v1/calibration/versions", json={"toml": calibration_to_toml(mine), "name": "bench",
                                                               "activate": True})
            assert r.status_code == 201 and r.json()["name"] == "bench"
            assert np.allclose(d.bias.alpha, mine.bias.alpha)
            assert (await c.get("/v1/calibration")).json()["active"] == r.json()["version"]
            r = await c.post("/v1/calibration/versions", json={"toml": "kind = 3"})
            assert r.status_code == 422 and "not an xrloc calibration" in r.json()["message"]
    finally:
        await d.stop()
    # the module is rebuilt with another antenna spacing: the old session no longer fits it
    moved = {"array": {"antennas": other.array.antennas.tolist()}}
    d = Daemon(config(pty_receivers, state, extra=moved))
    await d.start()
    try:
        async with client(d) as c:
            s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
            assert s["array_matches"] is False
            r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                             json={"name": "p1", "position": POINTS["p1"], "tag": "addr-7"})
            assert r.status_code == 422 and r.json()["error"] == "wrong_array"
            r = await c.post(f"/v1/calibration/sessions/{sid}/solve", json={})
            assert r.status_code == 422 and r.json()["error"] == "wrong_array"
            # the version made for this array is accepted here
            r = await c.put("/v1/calibration/active", json={"version": rec.id})
            assert r.status_code == 200 and r.json()["calibrated"]
    finally:
        await d.stop()


async def test_writes_need_the_token(daemon):
    async with httpx.AsyncClient(base_url=daemon.url, timeout=5.0) as c:
        for method, path, body in [("POST", "/v1/calibration/sessions", {}),
                                   ("PUT", "/v1/calibration/active", {"version": 1}),
                                   ("POST", "/v1/calibration/versions", {"toml": "kind = 1"}),
                                   ("POST", "/v1/calibration/sessions/1/points",
                                    {"name": "p1", "position": [1, 1], "tag": "addr-7"}),
                                   ("POST", "/v1/calibration/sessions/1/solve", None),
                                   ("POST", "/v1/calibration/sessions/1/apply", None),
                                   ("DELETE", "/v1/calibration/sessions/1", None)]:
            for headers in ({}, {"Authorization": "Bearer wrong"}):
                r = await c.request(method, path, json=body, headers=headers)
                assert r.status_code == 401 and "Bearer" in r.json()["message"], (method, path)
        assert (await c.get("/v1/calibration")).status_code == 200
        assert (await c.get("/v1/calibration/sessions")).json() == []


MALFORMED = [
    ("POST", "/v1/calibration/sessions", b'{"name": ', 422, "not valid JSON"),
    ("POST", "/v1/calibration/sessions", {"blinks": 5}, 422, "blinks"),
    ("POST", "/v1/calibration/sessions", {"colour": "red"}, 422, "colour"),
    ("GET", "/v1/calibration/sessions/999", None, 404, "no calibration session 999"),
    ("GET", "/v1/calibration/sessions/zero", None, 422, "sid"),
    ("POST", "/points", {"name": "p1", "position": [1, 2, 0, 4], "tag": "addr-7"}, 422, "position"),
    ("POST", "/points", b'{"name": "p1", "position": [NaN, 1], "tag": "addr-7"}', 422, "finite"),
    ("POST", "/points", {"name": "p1", "position": [9.0, 1.0], "tag": "addr-7"}, 422, "outside the room"),
    ("POST", "/points", {"name": "p 1", "position": [1, 1], "tag": "addr-7"}, 422, "point name"),
    ("POST", "/points", {"name": "p1", "position": [1, 1], "tag": "left hand"}, 422, "EUI-64"),
    ("POST", "/points", {"name": "p1", "position": [1, 1], "tag": "addr-7", "blinks": 10}, 422, "blinks"),
    ("POST", "/points", {"name": "p1", "position": [1, 1]}, 422, "tag"),
    ("DELETE", "/points/p9", None, 404, "no point 'p9'"),
    ("POST", "/solve", {"survey_sigma_mm": -1}, 422, "survey_sigma_mm"),
    ("POST", "/solve", None, 422, "at least 3"),
    ("POST", "/apply", None, 409, "solve"),
    ("PUT", "/v1/calibration/active", {"version": "latest"}, 422, "version"),
    ("PUT", "/v1/calibration/active", {"version": 12}, 404, "no calibration version 12"),
    ("GET", "/v1/calibration/versions/12", None, 404, "no calibration version 12"),
    # ids beyond SQLite's 64-bit rowids name nothing: refused as input, never a 500
    ("GET", "/v1/calibration/versions/100000000000000000000", None, 422, "version"),
    ("GET", "/v1/calibration/versions/9223372036854775808", None, 422, "version"),
    ("GET", "/v1/calibration/versions/9223372036854775807", None, 404, "no calibration version 9223372036854775807"),
    ("GET", "/v1/calibration/versions/0", None, 422, "version"),
    ("GET", "/v1/calibration/sessions/100000000000000000000", None, 422, "sid"),
    ("GET", "/v1/calibration/sessions/9223372036854775807", None, 404, "no calibration session"),
    ("DELETE", "/v1/calibration/sessions/100000000000000000000", None, 422, "sid"),
    ("POST", "/v1/calibration/sessions/100000000000000000000/solve", None, 422, "sid"),
    ("POST", "/v1/calibration/sessions/100000000000000000000/points",
     {"name": "p1", "position": [1, 1], "tag": "addr-7"}, 422, "sid"),
    ("PUT", "/v1/calibration/active", {"version": 1e20}, 422, "version"),
    ("PUT", "/v1/calibration/active", {"version": 2**63}, 422, "version"),
    ("PUT", "/v1/calibration/active", {"version": 0}, 422, "version"),
    ("POST", "/solve", {"reference": 10**20}, 422, "reference"),
]
"""(method, path or a path below a new session, body, status, words the message must contain)."""


async def test_malformed_requests_get_4xx_that_say_why(daemon):
    async with client(daemon) as c:
        sid = (await c.post("/v1/calibration/sessions", json={})).json()["id"]
        for method, path, body, status, words in MALFORMED:
            url = path if path.startswith("/v1") else f"/v1/calibration/sessions/{sid}{path}"
            kw = {}
            if isinstance(body, bytes):
                kw = {"content": body, "headers": {**AUTH, "content-type": "application/json"}}
            elif body is not None or method in ("POST", "PUT", "PATCH"):
                kw = {"json": {} if body is None else body}  # writes are JSON, even without fields
            r = await c.request(method, url, **kw)
            case = f"{method} {url} {body!r}: {r.text}"
            assert r.status_code == status, case
            assert words in r.json()["message"] and r.json()["error"], case
        # nothing of that changed the session
        s = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
        assert s["points"] == [] and s["state"] == "open" and s["error"] is not None  # the refused solve


async def test_realistic_demo_calibrates_itself_through_the_api(tmp_path):
    """``xrloc demo --realistic`` end to end: biased emulator on ptys, MAC, REST, stream banner."""
    import json

    import websockets

    from server.calibration_demo import LocalRoom, Walkthrough, realistic_room
    from server.config import load_config
    from server.emulator import Emulator, EmulatorOptions
    from xrloc_core.sim.scenario import Scenario

    sc = Scenario(n_tags=2, rate_hz=100.0, trajectory="walk", seed=2)
    room, held = realistic_room(sc, carry_speed_m_s=3.0)
    room = dataclasses.replace(room, join_interval_s=0.5)  # tags join within a second
    emu = Emulator(EmulatorOptions(scenario=sc, run_dir=str(tmp_path / "run"), truth_port=None, server_port=0,
                                   state_dir=str(tmp_path / "state")), room=room)
    await emu.start()
    banners: list[dict] = []

    async def viewer(url):
        async with websockets.connect(url) as ws:
            while True:
                doc = json.loads(await ws.recv())
                banners.extend(m for m in (doc if isinstance(doc, list) else [doc]) if m["type"] == "calibration")

    try:
        d = Daemon(load_config(emu.config_path, env={}), seed=2)
        await d.start()
        watch = d.tasks.spawn("test-viewer", viewer(d.url.replace("http", "ws") + "v1/stream"))
        try:
            lines: list[str] = []
            w = Walkthrough(d, LocalRoom(emu, held), out=lines.append, measure_s=1.5, blinks=60, settle_s=0.2,
                            reconverge_s=1.5)
            await asyncio.wait_for(w.calibrate(), 60.0)
            await asyncio.sleep(0.1)
        finally:
            watch.cancel()
            await d.stop()
    finally:
        await emu.stop()
    assert w.before["fixes"] > 50 and w.after["fixes"] > 50
    assert w.before["median_m"] > 0.10, w.before  # 0.35 to 1.3 m over seeds: PDoA is useless uncalibrated
    assert w.after["median_m"] < 0.03 and w.after["p90_m"] < 0.10, w.after
    assert any(line.startswith("calibration demo: accuracy after calibration") for line in lines), lines
    states = [b["state"] for b in banners if b.get("topic") != "demo"]
    for s in ("session", "capturing", "captured", "solving", "solved", "applied"):
        assert s in states, states
    assert any("accuracy after" in b["text"] for b in banners if b.get("topic") == "demo")


def test_held_path_carries_the_tag_holds_it_and_lets_it_walk_on():
    from server.calibration_demo import HeldPath
    from xrloc_core.sim.trajectory import scripted

    base = scripted([0.0, 100.0], [[0.5, 0.5], [2.5, 2.5]])
    held = HeldPath(base, speed_m_s=1.0)
    assert np.allclose(held.position(10.0), base.position(10.0))
    start = held.position(10.0)[0]
    arrive = held.hold((1.5, 2.0), 10.0)
    assert arrive == pytest.approx(10.0 + np.hypot(*(np.array([1.5, 2.0]) - start)))
    assert held.holding
    assert np.allclose(held.position([arrive, arrive + 50.0]), [[1.5, 2.0], [1.5, 2.0]])
    assert np.allclose(held.velocity(arrive + 1.0), 0.0)
    assert np.linalg.norm(held.velocity(10.5)[0]) == pytest.approx(1.0)
    back = held.release(arrive + 5.0)
    assert not held.holding and back > arrive + 5.0
    assert np.allclose(held.position(back + 1.0), base.position(back + 1.0))
    # the walk back is continuous (simulation time only runs forward): it starts at the point and
    # meets the path where the path is on arrival
    assert np.allclose(held.position(arrive + 5.0), [[1.5, 2.0]])
    assert np.linalg.norm(held.position(back - 1e-6)[0] - base.position(back)[0]) < 1e-4


@pytest.mark.browser
async def test_the_viewer_shows_the_workflow(daemon, tmp_path):
    from tests.integration.test_viewer import CHROMIUM, Browser

    if CHROMIUM is None:
        pytest.fail("headless Chromium is needed (make test installs Debian's chromium)")
    b = Browser(str(tmp_path / "chromium-profile"))
    try:
        await b.open(daemon.url)
        await b.wait_for("document.body.dataset.ws === 'open'")
        assert await b.evaluate("document.getElementById('banner').hidden")  # nothing to show yet
        async with client(daemon) as c:
            sid = (await c.post("/v1/calibration/sessions", json={})).json()["id"]
        text = await b.wait_for("!document.getElementById('banner').hidden && "
                                "document.getElementById('banner').textContent", timeout_s=5)
        assert text == f"calibration session {sid} started"
    finally:
        await b.close()


async def test_an_unusable_sessions_database_is_a_503_and_the_daemon_keeps_serving(pty_receivers, tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    (state / "calibration.sqlite3").write_bytes(b"not a database" * 100)
    d = Daemon(config(pty_receivers, state))
    await d.start()
    try:
        async with client(d) as c:
            r = await c.post("/v1/calibration/sessions", json={})
            assert r.status_code == 503 and "move it aside" in r.json()["message"]
            assert (await c.get("/v1/status")).status_code == 200
    finally:
        await d.stop()
    assert (state / "calibration.sqlite3").read_bytes().startswith(b"not a database")  # left for inspection
