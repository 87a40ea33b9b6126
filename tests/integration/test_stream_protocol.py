"""The xrloc/1 protocol over a real daemon's WebSocket: hello, frames, clock sync, subscriptions,
MessagePack, limits, the stream token, stalled clients, per-client counters."""

import asyncio
import json
import socket
import time

import httpx
import msgpack
import numpy as np
import pytest
import websockets

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_daemon_api import Feeder

TOKEN = "stream-secret"
TRUTH = {7: (1.2, 1.6), 9: (2.1, 0.9)}


async def start(pty_receivers, tmp_path, **extra):
    server = {"port": 0, "state_dir": str(tmp_path / "state"), **extra.pop("server", {})}
    cfg = daemon_config(pty_receivers.paths, tmp_path / "state", extra={"server": server, **extra})
    d = Daemon(cfg, seed=2)
    await d.start()
    return d


@pytest.fixture
async def daemon(pty_receivers, tmp_path):
    d = await start(pty_receivers, tmp_path, stream={"send_timeout_s": 0.3, "tag_z_sigma_m": 0.2})
    yield d
    await d.stop()


def feed(d, pty_receivers, feeder=None):
    return d.tasks.spawn("test-feeder", (feeder or Feeder(pty_receivers, TRUTH)).run())


def url(d, query=""):
    return d.url.replace("http", "ws") + "v1/stream" + query


async def recv_all(ws, until, timeout_s=10.0):
    """Messages (frames flattened) until ``until(messages)`` holds."""
    got = []
    end = time.monotonic() + timeout_s
    while not until(got):
        left = end - time.monotonic()
        if left <= 0:
            raise AssertionError(f"stream never satisfied the test; got {[m.get('type') for m in got][-20:]}")
        frame = await asyncio.wait_for(ws.recv(), left)
        doc = json.loads(frame) if isinstance(frame, str) else msgpack.unpackb(frame)
        got.extend(doc if isinstance(doc, list) else [doc])
    return got


def of(msgs, kind):
    return [m for m in msgs if m["type"] == kind]


async def test_hello_then_tag_events_and_fixes_in_the_engine_frame(daemon, pty_receivers):
    async with websockets.connect(url(daemon, "?frame=unity")) as ws:
        hello = json.loads(await ws.recv())
        assert hello["protocol"] == "xrloc/1" and hello["clock"] == {"epoch": "unix", "unit": "us"}
        assert abs(hello["server_time_us"] - daemon.pipeline.server_time_us()) < 1e6
        assert hello["frame"]["name"] == "unity" and hello["frame"]["handedness"] == "left"
        assert hello["frame"]["up"] == "+y" and hello["frames"] == ["array", "unity", "godot", "webxr", "unreal"]
        assert {"ping", "subscribe", "msgpack", "tag"} <= set(hello["features"]) and hello["encoding"] == "json"
        assert hello["subscription"]["frame"] == "unity" and len(hello["array"]["antennas"]) == 6
        blinks = Feeder(pty_receivers, TRUTH)
        feeder = feed(daemon, pty_receivers, blinks)
        try:
            msgs = await recv_all(ws, lambda g: len({m["tag"] for m in of(g, "location")
                                                     if m["state"] == "tracking"}) == 2 and len(of(g, "location")) > 250)
        finally:
            feeder.cancel()
        joined = [m["tag"] for m in of(msgs, "tag") if m["event"] == "joined"]
        assert sorted(joined) == ["addr-7", "addr-9"]
        last = {m["tag"]: m for m in of(msgs, "location")}
        for addr, (x, y) in TRUTH.items():
            m = last[f"addr-{addr}"]
            # unity (x, z, y): the room's tag height is y, into the room is +z
            assert np.hypot(m["pos"][0] - x, m["pos"][2] - y) < 0.05 and m["pos"][1] == 0.0
            assert m["cov"][1][1] == pytest.approx(0.04) and m["cov"][0][1] == 0.0  # z: tag_z_sigma_m**2
            assert m["cov"][0][0] > 0 and m["cov"][0][2] == m["cov"][2][0]
            assert m["quality"]["receivers"] == 6 and m["t_us"] <= m["sent_us"] and m["latency_us"] >= 0
        frames = [m["frame"] for m in of(msgs, "location")]
        assert frames == sorted(frames) and len(set(frames)) == len(frames)
        # the measurement time follows the receivers' stamps, not the reads
        fixes = of(msgs, "location")[-100:]  # after the first second, once the map has its floor
        d_us = np.diff([m["t_us"] for m in fixes])
        d_stamp = np.diff([blinks.stamps[(int(m["tag"][5:]), m["seq"])] * 1e6 for m in fixes])
        assert np.median(np.abs(d_us - d_stamp)) < 100 and np.max(np.abs(d_us - d_stamp)) < 1000


async def test_ping_gives_the_offset_to_the_server_clock_within_half_the_round_trip(daemon):
    skew_us = 5_000_000.0  # this client's clock runs 5 s behind Unix time

    def clock():
        return time.time_ns() / 1000 - skew_us

    async with websockets.connect(url(daemon)) as ws:
        await ws.recv()
        samples = []
        for k in range(20):
            t0 = clock()
            await ws.send(json.dumps({"type": "ping", "id": k, "client_time_us": t0}))
            pong = next(m for m in await recv_all(ws, lambda g: any(m["type"] == "pong" for m in g))
                        if m["type"] == "pong")
            t3 = clock()
            assert pong["id"] == k and pong["client_time_us"] == t0
            t1, t2 = pong["server_receive_us"], pong["server_send_us"]
            assert t1 <= t2
            truth = daemon.pipeline.server_time_us() - clock()
            samples.append((((t1 - t0) + (t2 - t3)) / 2, (t3 - t0) - (t2 - t1), truth))
    for offset, rtt, truth in samples:
        assert abs(offset - truth) <= rtt / 2 + 200, (offset, rtt, truth)  # 200 us: two clock reads apart
    assert np.median([abs(o - t) for o, _, t in samples]) < 500


async def test_subscribe_and_query_parameters(daemon, pty_receivers):
    feeder = feed(daemon, pty_receivers)
    try:
        async with websockets.connect(url(daemon, "?tags=addr-7,nobody&max_rate_hz=10&types=location")) as ws:
            hello = json.loads(await ws.recv())
            assert hello["subscription"] == {"tags": ["addr-7"], "types": ["location"], "max_rate_hz": 10.0,
                                             "frame": "array"}
            warn = json.loads(await ws.recv())
            assert warn["type"] == "error" and warn["code"] == "unknown_tag" and warn["tags"] == ["nobody"]
            t0 = time.monotonic()
            msgs = await recv_all(ws, lambda g: len(of(g, "location")) >= 12)
            rate = (len(of(msgs, "location")) - 1) / (time.monotonic() - t0)
            assert {m["tag"] for m in of(msgs, "location")} == {"addr-7"} and 6 < rate < 14
            # a subscribe message changes it: another tag, every fix, the Unreal frame
            await ws.send(json.dumps({"type": "subscribe", "id": "s1", "tags": ["addr-9"], "max_rate_hz": None,
                                      "frame": "unreal"}))
            msgs = await recv_all(ws, lambda g: len([m for m in of(g, "location") if m["tag"] == "addr-9"]) >= 30)
            sub = of(msgs, "subscribed")[0]
            assert sub["id"] == "s1" and sub["tags"] == ["addr-9"] and sub["frame"] == "unreal"
            assert sub["frame_info"]["unit"] == "cm" and sub["max_rate_hz"] is None
            after = msgs[msgs.index(sub) + 1:]
            assert {m["tag"] for m in of(after, "location")} == {"addr-9"}
            x, y = TRUTH[9]
            m = of(after, "location")[-1]
            assert np.hypot(m["pos"][0] - 100 * y, m["pos"][1] - 100 * x) < 5.0  # (100 y, 100 x, 100 z) cm
            # refusals are errors, not disconnects; the subscription stays as it was
            for bad, code in (({"frame": "blender"}, "unknown_frame"), ({"max_rate_hz": 0}, "bad_rate"),
                              ({"types": ["gossip"]}, "unknown_type"), ({"tags": 5}, "bad_subscription")):
                await ws.send(json.dumps({"type": "subscribe", "id": code, **bad}))
                err = [m for m in await recv_all(ws, lambda g: bool(of(g, "error"))) if m["type"] == "error"][0]
                assert err["code"] == code and err["id"] == code
            msgs = await recv_all(ws, lambda g: len(of(g, "location")) >= 5)
            assert {m["tag"] for m in of(msgs, "location")} == {"addr-9"}
        # a bad query parameter refuses the connection with a reason
        async with websockets.connect(url(daemon, "?frame=blender")) as ws:
            err = json.loads(await ws.recv())
            assert err["code"] == "unknown_frame" and "unity" in err["message"]
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await ws.recv()
            assert closed.value.rcvd.code == 1008
    finally:
        feeder.cancel()


async def test_msgpack_subprotocol_carries_the_json_fields(daemon, pty_receivers):
    feeder = feed(daemon, pty_receivers)
    try:
        async with websockets.connect(url(daemon, "?tags=addr-7"), subprotocols=["xrloc.msgpack"]) as mp, \
                websockets.connect(url(daemon, "?tags=addr-7")) as js:
            assert mp.subprotocol == "xrloc.msgpack"
            hello = msgpack.unpackb(await mp.recv())
            assert hello["encoding"] == "msgpack" and hello["protocol"] == "xrloc/1"
            await js.recv()
            a = of(await recv_all(mp, lambda g: len(of(g, "location")) >= 5), "location")[-1]
            b = of(await recv_all(js, lambda g: len(of(g, "location")) >= 5), "location")[-1]
            assert set(a) == set(b)
            raw = await mp.recv()
            assert isinstance(raw, bytes)
            await mp.send(msgpack.packb({"type": "ping", "id": 1, "client_time_us": 5}))
            pong = of(await recv_all(mp, lambda g: bool(of(g, "pong"))), "pong")[0]
            assert pong["id"] == 1 and pong["client_time_us"] == 5
    finally:
        feeder.cancel()


async def test_client_message_limits(daemon):
    async with websockets.connect(url(daemon)) as ws:
        await ws.recv()
        await ws.send("x" * 5000)
        await ws.send("{not json")
        await ws.send(json.dumps({"type": "gossip", "id": 4}))
        await ws.send(json.dumps([1, 2]))
        errs = of(await recv_all(ws, lambda g: len(of(g, "error")) >= 4), "error")
        assert [e["code"] for e in errs] == ["too_large", "bad_message", "unknown_type", "bad_message"]
        assert errs[2]["id"] == 4
    async with websockets.connect(url(daemon)) as ws:
        await ws.recv()
        for _ in range(120):  # 50 a second are allowed; the rest are refused and then the client is closed
            await ws.send(json.dumps({"type": "ping", "client_time_us": 1}))
        msgs = []
        with pytest.raises(websockets.ConnectionClosed) as closed:
            while True:
                frame = json.loads(await asyncio.wait_for(ws.recv(), 5))
                msgs.extend(frame if isinstance(frame, list) else [frame])
        assert closed.value.rcvd.code == 1008
        assert 40 <= len(of(msgs, "pong")) <= 60
        assert [e["code"] for e in of(msgs, "error")][:1] == ["rate_limited"] and of(msgs, "error")[-1]["code"] == "policy"
    async with httpx.AsyncClient(base_url=daemon.url) as http:
        st = (await http.get("/v1/status")).json()["stream"]
        assert st["client_errors"]["too_large"] == 1 and st["refused"]["policy"] == 1


async def test_token_and_client_limit(pty_receivers, tmp_path):
    d = await start(pty_receivers, tmp_path, server={"api_token": TOKEN, "stream_token": True,
                                                     "max_stream_clients": 3})
    try:
        async def refused(ws):
            err = json.loads(await ws.recv())
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await ws.recv()
            return err["code"], closed.value.rcvd.code

        async with websockets.connect(url(d)) as ws:  # no token: the first message must be auth
            assert await refused(ws) == ("unauthorized", 1008)
        async with websockets.connect(url(d, "?token=wrong")) as ws:
            assert await refused(ws) == ("unauthorized", 1008)
        a = await websockets.connect(url(d, f"?token={TOKEN}"))
        b = await websockets.connect(url(d), additional_headers={"Authorization": f"Bearer {TOKEN}"})
        c = await websockets.connect(url(d))
        await c.send(json.dumps({"type": "auth", "token": TOKEN}))  # as a browser does
        try:
            for ws in (a, b, c):
                assert json.loads(await ws.recv())["type"] == "hello"
            async with websockets.connect(url(d, f"?token={TOKEN}")) as full:
                assert await refused(full) == ("capacity", 1013)
        finally:
            for ws in (a, b, c):
                await ws.close()
        async with httpx.AsyncClient(base_url=d.url) as http:
            st = (await http.get("/v1/status")).json()["stream"]
        assert st["refused"] == {"unauthorized": 2, "capacity": 1}
    finally:
        await d.stop()


async def test_a_client_that_stops_reading_is_dropped_and_the_others_keep_their_pace(daemon, pty_receivers):
    # a raw WebSocket handshake on a socket with a tiny receive buffer, then never a read
    port = daemon.port
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.sendall(b"GET /v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    feeder = feed(daemon, pty_receivers)
    try:
        async with websockets.connect(url(daemon)) as ws:
            await ws.recv()
            t0 = time.monotonic()
            async with httpx.AsyncClient(base_url=daemon.url) as http:
                for _ in range(200):
                    st = (await http.get("/v1/status")).json()["stream"]
                    if st["send_timeouts"] == 1:
                        break
                    await asyncio.sleep(0.05)
                assert st["send_timeouts"] == 1 and st["clients"] == 1
                conns = st["connections"]
                assert len(conns) == 1 and conns[0]["sent"] > 0 and conns[0]["encoding"] == "json"
                assert {"skipped", "rate_limited", "pending", "buffered_bytes", "bytes", "pings"} <= set(conns[0])
                metrics = (await http.get("/metrics")).text
                assert "xrloc_stream_send_timeouts_total 1.0" in metrics
            assert time.monotonic() - t0 < 8
            msgs = await recv_all(ws, lambda g: len(of(g, "location")) >= 50)  # the other client never noticed
            assert max(m["latency_us"] for m in of(msgs, "location")[-20:]) < 200_000
        # the server aborted the stalled socket: reading it now ends (EOF or a reset), it never hangs
        sock.settimeout(5)
        try:
            while sock.recv(65536):
                pass
        except ConnectionResetError:
            pass
    finally:
        feeder.cancel()
        sock.close()
