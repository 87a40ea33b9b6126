"""The Python client package (clients/python, import xrloc_client) against a live `xrloc demo`, and
against a daemon that restarts."""

import asyncio
import dataclasses

import pytest

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_daemon_api import Feeder
from xrloc_client import Client, ClockSync, Fix, StreamError, decode_frame


def test_frames_are_flattened_and_untyped_items_dropped():
    assert decode_frame('{"type": "hello", "protocol": "xrloc/1"}') == [{"type": "hello", "protocol": "xrloc/1"}]
    assert [m["seq"] for m in decode_frame('[{"type": "location", "seq": 1}, 3, {"seq": 2}, '
                                           '{"type": "location", "seq": 4}]')] == [1, 4]


def test_clock_sync_takes_the_lowest_round_trip():
    s = ClockSync(window=4)
    # true offset 1000 us; asymmetric paths bias each sample by at most half its round trip
    s.add(0.0, 1000.0 + 300.0, 1000.0 + 310.0, 400.0)    # rtt 390, biased
    s.add(10.0, 1000.0 + 15.0, 1000.0 + 16.0, 22.0)      # rtt 11
    assert s.rtt_us == pytest.approx(11.0) and abs(s.offset_us - 1000.0) <= s.rtt_us / 2
    for k in range(4):  # the good sample ages out of the window
        s.add(100.0 + k, 1000.0 + 200.0 + k, 1000.0 + 201.0 + k, 500.0 + k)
    assert s.rtt_us == pytest.approx(399.0)


def test_prediction_is_capped_at_100_ms():
    f = Fix("t", 1, 1, 1_000_000, (1.0, 2.0, 0.0), (1.0, -1.0, 0.0), ((0.0,) * 3,) * 3, "tracking",
            None, 6, None, 100, 1_000_200, 0.0)
    assert f.predict(1_050_000) == pytest.approx((1.05, 1.95, 0.0))
    assert f.predict(5_000_000) == pytest.approx((1.1, 1.9, 0.0))
    assert f.predict(0) == pytest.approx((0.9, 2.1, 0.0))


async def test_typed_fixes_in_the_unity_frame_with_clock_sync_and_prediction(live_demo):
    a, b, _ = live_demo.tags
    async with Client(live_demo.stream, frame="unity", tags=[a, b]) as c:
        assert c.hello["protocol"] == "xrloc/1" and c.hello["frame"]["name"] == "unity"
        tag_z = c.hello["array"]["room"]["tag_z"]
        fixes = []

        async def collect():
            async for fix in c.locations():
                fixes.append(fix)
                if len(fixes) >= 40 and c.sync.count >= 3 and {f.tag for f in fixes} == {a, b}:
                    return

        await asyncio.wait_for(collect(), 30)
        assert {f.tag for f in fixes} == {a, b}
        f = fixes[-1]
        assert f.pos[1] == pytest.approx(tag_z) and len(f.cov) == 3 and f.cov[1][1] > 0
        assert f.state in ("converging", "tracking", "lost") and 3 <= f.receivers <= 6
        assert f.t_us < f.sent_us and f.frame > 0
        # the hello's server time read on arrival is a coarse offset, late by one trip; the server
        # clock is Unix time anchored to the monotonic clock at start, so it need not equal this
        # machine's wall clock (xrloc bench stream measures the error against the true server clock)
        coarse = c.hello["server_time_us"] - c.hello_received_us
        assert abs(c.clock_offset_us - coarse) <= c.clock_rtt_us / 2 + 250_000, (c.clock_offset_us, coarse)
        assert abs(c.server_time_us() - f.sent_us) < 1_000_000
        p = c.predict(f.tag, f.t_us + 50_000)
        assert p == pytest.approx(tuple(f.pos[i] + 0.05 * f.vel[i] for i in range(3)))
        # a subscribe changes the frame for what follows (and for a reconnect's query)
        rep = await c.subscribe(frame="unreal")
        assert rep["frame"] == "unreal" and c.stream_url().count("frame=unreal") == 1
        async def in_unreal():
            async for fix in c.locations():
                if fix.pos[2] == pytest.approx(100 * tag_z) and abs(fix.pos[0]) > 10:  # centimetres, z up
                    return

        await asyncio.wait_for(in_unreal(), 30)
        with pytest.raises(StreamError, match="unknown_frame"):
            await c.subscribe(frame="blender")


async def test_msgpack_client_gets_the_same_fixes(live_demo):
    async with Client(live_demo.stream, encoding="msgpack", max_rate_hz=20) as c:
        assert c.hello["encoding"] == "msgpack"
        seen = set()

        async def collect():
            async for fix in c.locations():
                seen.add(fix.tag)
                if seen == set(live_demo.tags):
                    return

        await asyncio.wait_for(collect(), 30)
        assert c.clock_offset_us is not None or (await c.ping())["type"] == "pong"


async def test_a_refused_subscription_raises_at_connect(live_demo):
    with pytest.raises(StreamError, match="unknown_frame"):
        async with Client(live_demo.stream, frame="blender", reconnect=False):
            pass


async def test_client_survives_a_daemon_restart(pty_receivers, tmp_path):
    cfg = daemon_config(pty_receivers.paths, tmp_path / "state")
    d = Daemon(cfg, seed=1)
    await d.start()
    feeder = d.tasks.spawn("test-feeder", Feeder(pty_receivers, {7: (1.2, 1.6)}).run())
    url = d.url.replace("http://", "ws://") + "v1/stream"
    restarted = None
    try:
        async with Client(url) as c:
            hellos = []

            async def watch():
                async for m in c.messages():
                    if m["type"] == "hello":
                        hellos.append(m)

            watcher = asyncio.ensure_future(watch())
            async for fix in c.locations():
                if fix.seq > 20:
                    break
            assert fix.tag == "addr-7"
            port = d.port
            feeder.cancel()
            await d.stop()
            # the same port again: the client's back-off finds the new daemon by itself
            cfg2 = dataclasses.replace(cfg, server=dataclasses.replace(cfg.server, port=port))
            restarted = Daemon(cfg2, seed=1)
            await restarted.start()
            feeder = restarted.tasks.spawn("test-feeder", Feeder(pty_receivers, {7: (1.2, 1.6)}).run())
            async def next_fix():
                async for f in c.locations():
                    return f
            f2 = await asyncio.wait_for(next_fix(), 20.0)
            assert f2.tag == "addr-7" and c.connections == 2 and len(hellos) == 1
            watcher.cancel()
    finally:
        feeder.cancel()
        for x in (d, restarted):
            if x is not None:
                await x.stop()
