"""The daemon on real ptys without a MAC: REST contract, stream, port loss and malformed input.

Blinks are framed here exactly as the receiver firmware frames them (compact reports over MIN);
the full system on the emulator, with the MAC, is exercised in test_daemon_e2e.py.
"""

import asyncio
import time
import json
import signal
import socket
import subprocess
import sys

import httpx
import numpy as np
import pytest
import websockets

from server.daemon import Daemon
from tests.conftest import daemon_config
from xrloc_core.geometry import paper_setup, setup_to_toml
from xrloc_core.sim.blinks import simulate_blinks

TOKEN = "t0ken-for-tests"
SETUP = paper_setup()


class Feeder:
    """Blinks of static tags at ``rate_hz``, written to the ptys; the module time base runs with the
    host's monotonic clock (as the receivers' crystal would, within ppm)."""

    def __init__(self, rx, tags: dict[int, tuple[float, float]], rate_hz: float = 100.0, seed: int = 0):
        self.rx = rx
        self.tags = tags
        self.period = 1.0 / rate_hz
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.skip: tuple[int, ...] = ()
        self.stamps: dict[tuple[int, int], float] = {}
        """(address, k) -> the earliest receiver stamp of that blink, module time (s)."""

    async def run(self):
        t0 = time.perf_counter()
        while True:
            t_s = time.perf_counter() - t0
            for addr, pos in self.tags.items():
                toa, ph = simulate_blinks(SETUP, np.array([pos]), self.rng)
                self.stamps[(addr, self.k)] = t_s + float(np.nanmin(toa[0]))
                self.rx.write_blink(addr, self.k, t_s, toa[0], ph[0], self.skip)
            self.k += 1
            await asyncio.sleep(self.period)


@pytest.fixture
async def daemon(pty_receivers, tmp_path):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state", token=TOKEN), seed=1)
    await d.start()
    yield d
    await d.stop()


@pytest.fixture
async def feeding(daemon, pty_receivers):
    f = Feeder(pty_receivers, {7: (1.2, 1.6), 9: (2.1, 0.9)})
    task = daemon.tasks.spawn("test-feeder", f.run())
    yield f
    task.cancel()


async def wait_for(pred, timeout_s=10.0, step_s=0.05):
    t = 0.0
    while not pred():
        await asyncio.sleep(step_s)
        t += step_s
        if t > timeout_s:
            raise AssertionError("condition not met in time")


def client(d):
    return httpx.AsyncClient(base_url=d.url, timeout=5.0)


AUTH = {"Authorization": f"Bearer {TOKEN}"}


async def test_status_array_config_and_docs(daemon):
    async with client(daemon) as c:
        st = (await c.get("/v1/status")).json()
        assert len(st["receivers"]) == 6 and st["mac"] == {"enabled": False}
        assert {"event_loop_lag_ms", "crc_errors", "pipeline", "stream"} <= set(st)
        arr = (await c.get("/v1/array")).json()
        assert np.allclose(arr["antennas"], SETUP.array.antennas)
        cfg = (await c.get("/v1/config")).json()
        assert cfg["server"]["api_token"] == "***" and TOKEN not in json.dumps(cfg)
        spec = (await c.get("/openapi.json")).json()
        assert "/v1/tags/{eui}" in spec["paths"] and "/v1/status" in spec["paths"]
        assert (await c.get("/docs")).status_code == 200
        assert "<canvas" in (await c.get("/")).text


async def test_tag_crud_and_restart_keeps_tags(pty_receivers, tmp_path):
    cfg = daemon_config(pty_receivers.paths, tmp_path / "state", token=TOKEN)
    d = Daemon(cfg)
    await d.start()
    try:
        async with client(d) as c:
            r = await c.post("/v1/tags", json={"id": "70:B3:D5:49:9A:1C:00:01", "name": "left", "rate_hz": 50},
                             headers=AUTH)
            assert r.status_code == 201, r.text
            tag = r.json()
            assert tag["id"] == "70b3d5499a1c0001" and tag["slot"] is None and tag["registered"]
            r = await c.patch("/v1/tags/70b3d5499a1c0001", json={"name": "right", "enabled": False}, headers=AUTH)
            assert r.status_code == 200 and r.json()["name"] == "right" and not r.json()["enabled"]
            await c.post("/v1/tags", json={"id": "70b3d5499a1c0002"}, headers=AUTH)
            assert (await c.delete("/v1/tags/70b3d5499a1c0002", headers=AUTH)).status_code == 204
            assert (await c.get("/v1/tags/70b3d5499a1c0002")).status_code == 404
    finally:
        await d.stop()
    d = Daemon(cfg)  # same state dir: a restart
    await d.start()
    try:
        async with client(d) as c:
            tags = (await c.get("/v1/tags")).json()
            assert [(t["id"], t["name"], t["enabled"]) for t in tags] == [("70b3d5499a1c0001", "right", False)]
    finally:
        await d.stop()


@pytest.mark.parametrize("method, path, body, status, words", [
    ("post", "/v1/tags", b'{"id": "70b3d5499a1c0001", "rate_hz": ', 422, "not valid JSON"),
    ("post", "/v1/tags", {"id": "not-an-eui"}, 422, "EUI-64"),
    ("post", "/v1/tags", {"id": "70b3d5499a1c0001", "rate_hz": 5000}, 422, "rate_hz"),
    ("post", "/v1/tags", {"id": "70b3d5499a1c0001", "rate_hz": -1}, 422, "rate_hz"),
    ("post", "/v1/tags", {"id": "70b3d5499a1c0001", "colour": "red"}, 422, "colour"),
    ("post", "/v1/tags", [1, 2], 422, "body"),
    ("patch", "/v1/tags/zz", {"name": "x"}, 422, "EUI-64"),
    ("patch", "/v1/tags/70b3d5499a1c0009", {"name": "x"}, 404, "no tag"),
    ("patch", "/v1/tags/70b3d5499a1c0009", {"rate_hz": "fast"}, 422, "rate_hz"),
    ("delete", "/v1/tags/70b3d5499a1c0009", None, 404, "no tag"),
    ("get", "/v1/tags/12", None, 422, "EUI-64"),
    ("get", "/v1/nothing", None, 404, "Not Found"),
])
async def test_malformed_requests_get_4xx_that_say_why(daemon, method, path, body, status, words):
    async with client(daemon) as c:
        kw = {"headers": dict(AUTH)}
        if isinstance(body, bytes):
            kw["content"] = body
            kw["headers"]["content-type"] = "application/json"
        elif body is not None:
            kw["json"] = body
        r = await c.request(method.upper(), path, **kw)
        assert r.status_code == status, r.text
        doc = r.json()
        assert words in doc["message"], doc
        assert doc["error"]


async def test_writes_need_the_token_and_duplicates_conflict(daemon):
    async with client(daemon) as c:
        body = {"id": "70b3d5499a1c0005"}
        r = await c.post("/v1/tags", json=body)
        assert r.status_code == 401 and "Bearer" in r.json()["message"]
        r = await c.post("/v1/tags", json=body, headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 401
        assert (await c.post("/v1/tags", json=body, headers=AUTH)).status_code == 201
        r = await c.post("/v1/tags", json=body, headers=AUTH)
        assert r.status_code == 409 and r.json()["error"] == "exists"
        assert (await c.get("/v1/tags")).status_code == 200  # reads stay open


async def test_stream_hello_then_locations_with_latency(daemon, feeding):
    url = daemon.url.replace("http", "ws") + "v1/stream"
    async with websockets.connect(url) as ws:
        hello = json.loads(await ws.recv())
        assert hello["type"] == "hello" and hello["protocol"] == "xrloc/1" and not hello["truth"]
        assert len(hello["array"]["antennas"]) == 6
        seen: dict[str, dict] = {}
        while len(seen) < 2 or any(m["state"] != "tracking" for m in seen.values()):
            msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            for m in msg if isinstance(msg, list) else [msg]:
                if m["type"] == "location":
                    seen[m["tag"]] = m
    assert set(seen) == {"addr-7", "addr-9"}
    truth = {"addr-7": (1.2, 1.6), "addr-9": (2.1, 0.9)}
    for tag, m in seen.items():
        assert np.hypot(m["pos"][0] - truth[tag][0], m["pos"][1] - truth[tag][1]) < 0.05
        assert m["latency_us"] >= 0 and m["t_us"] > 1.6e15 and len(m["cov"]) == 3
    # truth is demo-only: asking for it on a real daemon is ignored, not an error
    async with websockets.connect(url + "?truth=1") as ws:
        assert json.loads(await ws.recv())["truth"] is False


async def test_receiver_lost_and_back(daemon, feeding, pty_receivers):
    pipe = daemon.pipeline
    stats = pipe.assembler.stats
    await wait_for(lambda: pipe.c_fixes.value > 50)
    pty_receivers.unplug(2)
    await wait_for(lambda: daemon.ports[2].stats.state != "open")
    fixes, partial, complete = pipe.c_fixes.value, stats.partial, stats.complete
    await asyncio.sleep(0.5)
    assert pipe.c_fixes.value > fixes + 40, "localization stopped with one receiver gone"
    assert stats.partial > partial + 40 and stats.complete <= complete + 2  # fixes from the five left
    assert stats.timeouts < 20, "every blink waited for the lost receiver"
    assert all(t.last_fix is not None and t.last_fix.state == "tracking" for t in pipe.tags.values())
    async with client(daemon) as c:
        st = (await c.get("/v1/status")).json()
    assert st["receivers"][2]["losses"] == 1 and st["receivers"][2]["state"] in ("backoff", "opening")
    assert st["receivers_open"] == 5
    reports = pipe.c_reports[2].value
    pty_receivers.replug(2)
    await wait_for(lambda: daemon.ports[2].stats.state == "open")
    await wait_for(lambda: pipe.c_reports[2].value > reports + 20)
    assert daemon.ports[2].stats.opens == 2
    complete = stats.complete
    await wait_for(lambda: stats.complete > complete + 40)  # six receivers to every blink again
    assert daemon.status.receivers_open == 6


async def test_garbage_and_bad_crc_are_counted_and_skipped(daemon, feeding, pty_receivers):
    from xrloc_core.wire.min import encode_frame

    pipe = daemon.pipeline
    await wait_for(lambda: pipe.c_fixes.value > 20)
    bad = bytearray(encode_frame(0, bytes(13)))
    bad[-3] ^= 0xFF  # corrupt the CRC
    for _ in range(5):
        pty_receivers.write(0, b"\x00\xaa\x13garbage" + bytes(bad))
        pty_receivers.write(1, encode_frame(0, b"\x00\x01\x02"))  # valid frame, malformed report
    fixes = pipe.c_fixes.value
    await wait_for(lambda: daemon.ports[0].decoder_stats().get("crc_errors", 0) >= 5)
    await wait_for(lambda: daemon.ports[1].channel.ignored.total >= 5)
    await wait_for(lambda: pipe.c_fixes.value > fixes + 20)
    async with client(daemon) as c:
        st = (await c.get("/v1/status")).json()
        text = (await c.get("/metrics")).text
    assert st["crc_errors"] >= 5
    assert st["ignored_frames"]["by_reason"] == {"bad_length": 5}
    assert st["receivers"][1]["ignored"]["by_id"] == {"bad_length:0": 5}
    assert st["ignored_frames"]["lines"] == ["rx1: 5 frames with MIN id 0 ignored: receiver report of a length no "
                                             "firmware sends"]
    assert 'xrloc_port_ignored_frames_total{port="rx1",reason="bad_length"} 5.0' in text
    assert st["receivers"][0]["state"] == "open"
    assert 'xrloc_port_min_crc_errors_total{port="rx0"}' in text
    assert "# TYPE xrloc_fixes_total counter" in text


def test_serve_refuses_a_bad_config_naming_the_key(tmp_path):
    bad = tmp_path / "xrloc.toml"
    bad.write_text(setup_to_toml(SETUP) + "".join(f'[[receivers]]\nport = "/dev/x{i}"\n' for i in range(6))
                   + '[server]\nport = "eighty"\n', encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f"{bad}: server.port: expected an integer" in r.stderr


async def test_serve_runs_and_stops_cleanly_on_sigterm(pty_receivers, tmp_path):
    cfg = tmp_path / "xrloc.toml"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg.write_text(setup_to_toml(SETUP) + "".join(f'[[receivers]]\nport = "{p}"\n' for p in pty_receivers.paths)
                   + f'[server]\nport = {port}\nstate_dir = "{tmp_path / "state"}"\n', encoding="utf-8")
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "server.cli", "serve", "--config", str(cfg),
                                                stderr=asyncio.subprocess.PIPE)
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=2.0) as c:
            for _ in range(300):
                try:
                    st = (await c.get("/v1/status")).json()
                    break
                except httpx.TransportError:
                    await asyncio.sleep(0.1)
            assert st["receivers_open"] == 6
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), 15)
        assert rc == 0, (await proc.stderr.read()).decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_port_in_use_is_a_clear_error(pty_receivers, tmp_path):
    from xrloc_core.errors import XrlocError

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = daemon_config(pty_receivers.paths, tmp_path / "state",
                            extra={"server": {"port": port, "state_dir": str(tmp_path / "state")}})
        d = Daemon(cfg)
        with pytest.raises(XrlocError, match="Address already in use"):
            await d.start()
    assert d.store is None and len(d.tasks) == 0  # the failed start cleaned up after itself


def test_port_backoff_doubles_to_the_cap_with_jitter():
    import random

    from server.ports import BACKOFF_BASE_S, BACKOFF_JITTER, BACKOFF_MAX_S, backoff_delay

    rng = random.Random(4)
    for n in range(12):
        nominal = min(BACKOFF_BASE_S * 2 ** n, BACKOFF_MAX_S)
        delays = [backoff_delay(n, rng) for _ in range(200)]
        assert all(nominal * (1 - BACKOFF_JITTER) <= v <= nominal * (1 + BACKOFF_JITTER) for v in delays)
        assert max(delays) - min(delays) > nominal * BACKOFF_JITTER  # really jittered
    assert backoff_delay(10_000, rng) <= BACKOFF_MAX_S * (1 + BACKOFF_JITTER)
