"""The example Python client against the real daemon: hello first, locations after, reconnects."""

import asyncio
import dataclasses
import importlib.util
import pathlib

import pytest

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_daemon_api import Feeder

CLIENT = pathlib.Path(__file__).resolve().parents[2] / "clients" / "python" / "xrloc_client.py"


def load_client():
    spec = importlib.util.spec_from_file_location("xrloc_client", CLIENT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_frames_are_flattened_and_untyped_items_dropped():
    c = load_client()
    assert c.messages('{"type": "hello", "protocol": 1}') == [{"type": "hello", "protocol": 1}]
    assert [m["seq"] for m in c.messages('[{"type": "location", "seq": 1}, 3, {"seq": 2}, '
                                         '{"type": "location", "seq": 4}]')] == [1, 4]


async def test_client_reads_hello_then_locations_and_survives_a_restart(pty_receivers, tmp_path):
    c = load_client()
    cfg = daemon_config(pty_receivers.paths, tmp_path / "state")
    d = Daemon(cfg, seed=1)
    await d.start()
    feeder = d.tasks.spawn("test-feeder", Feeder(pty_receivers, {7: (1.2, 1.6)}).run())
    base = d.url.rstrip("/")
    url = base.replace("http://", "ws://") + "/v1/stream"
    got: list[dict] = []
    restarted = None
    try:
        async def consume():
            async for m in c.stream(url, types=["location"]):
                got.append(m)
                if sum(x["type"] == "hello" for x in got) == 2 and got[-1]["type"] == "location":
                    return

        task = asyncio.ensure_future(consume())
        for _ in range(400):
            if sum(m["type"] == "location" for m in got) >= 20:
                break
            await asyncio.sleep(0.05)
        assert got[0]["type"] == "hello"
        assert {m["tag"] for m in got if m["type"] == "location"} == {"addr-7"}
        loc = next(m for m in got if m["type"] == "location")
        assert set(loc) >= {"tag", "seq", "t_us", "pos", "cov", "state", "latency_us"}
        port = int(base.rsplit(":", 1)[1])
        feeder.cancel()
        await d.stop()
        # the same port again: the client's back-off finds the new daemon by itself
        cfg2 = dataclasses.replace(cfg, server=dataclasses.replace(cfg.server, port=port))
        restarted = Daemon(cfg2, seed=1)
        await restarted.start()
        feeder = restarted.tasks.spawn("test-feeder", Feeder(pty_receivers, {7: (1.2, 1.6)}).run())
        await asyncio.wait_for(task, 20.0)
        assert sum(m["type"] == "hello" for m in got) == 2
    finally:
        feeder.cancel()
        for x in (d, restarted):
            if x is not None:
                await x.stop()
