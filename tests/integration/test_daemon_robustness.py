"""The daemon keeps going through what clients, loops and ports throw at it, and says so plainly.

A binary WebSocket frame, a background loop that fails once, seeds across processes, the filter
pool at a bias change and at shutdown, /metrics types, start-up and port messages, store-before-air
ordering of MAC downlinks, a 405, and the deployment files agreeing with each other. Daemons run on
real ptys, without a MAC.
"""

import asyncio
import json

import pytest
import websockets

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_daemon_api import Feeder, wait_for


@pytest.fixture
async def daemon(pty_receivers, tmp_path):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), seed=1)
    await d.start()
    yield d
    await d.stop()


@pytest.fixture
async def feeding(daemon, pty_receivers):
    f = Feeder(pty_receivers, {7: (1.2, 1.6)})
    task = daemon.tasks.spawn("test-feeder", f.run())
    yield f
    task.cancel()


async def _locations(ws, n: int) -> list[dict]:
    out: list[dict] = []
    while len(out) < n:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
        out += [m for m in (msg if isinstance(msg, list) else [msg]) if m["type"] == "location"]
    return out


async def test_binary_frame_from_a_client_is_ignored(daemon, feeding):
    url = daemon.url.replace("http", "ws") + "v1/stream"
    async with websockets.connect(url) as ws:
        assert json.loads(await ws.recv())["type"] == "hello"
        first = await _locations(ws, 3)
        await ws.send(b"\x89\x00ping")  # a binary frame, as some clients send for keep-alive
        await ws.send("hello server")  # text is read and ignored as before
        later = await _locations(ws, 10)
        assert later[-1]["seq"] > first[-1]["seq"]
        assert daemon.tasks.crashes == 0
        assert any(n.endswith(":recv") for n in daemon.tasks.names()), "the reader of that client died"


SEEDED_FILTER = """
import sys
from server.daemon import Daemon
from tests.conftest import daemon_config
d = Daemon(daemon_config([f"/dev/null{i}" for i in range(6)], sys.argv[1]), seed=5)
print(d._make_filter("addr-7")._seed, d._make_filter("70b3d5499a1c0001")._seed)
"""


def test_seeded_filters_are_the_same_in_every_process(tmp_path):
    import os
    import subprocess
    import sys

    seeds = set()
    for hash_seed in ("1", "2", "3"):
        r = subprocess.run([sys.executable, "-c", SEEDED_FILTER, str(tmp_path)], capture_output=True, text=True,
                           timeout=60, env={**os.environ, "PYTHONHASHSEED": hash_seed}, check=True)
        seeds.add(r.stdout.strip())
    assert len(seeds) == 1, seeds
    a, b = seeds.pop().split()
    assert a != b  # and still one stream per tag


class FailOnce:
    """Wraps ``fn``; its first call raises, the later ones pass through."""

    def __init__(self, fn):
        self.fn = fn
        self.calls = 0

    def __call__(self, *args, **kw):
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("injected failure")
        return self.fn(*args, **kw)


class RotatingGap(Feeder):
    """Each blink misses a different receiver: none misses enough in a row to stop being waited for,
    so every blink stays incomplete until the assembly timer expires it."""

    @property
    def skip(self):
        return (self.k % 6,)

    @skip.setter
    def skip(self, value):
        pass


async def test_background_loops_survive_a_failing_step(pty_receivers, tmp_path, caplog):
    import httpx

    from server.demo import serve_truth

    truth = FailOnce(lambda: [("addr-7", (1.2, 1.6, 0.0))])
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), seed=1)
    serve_truth(d, truth)
    await d.start()
    try:
        d.pipeline.expire = FailOnce(d.pipeline.expire)
        d.status.brief = FailOnce(d.status.brief)
        f = RotatingGap(pty_receivers, {7: (1.2, 1.6)})  # every blink incomplete: only the timer emits it
        feeder = d.tasks.spawn("test-feeder", f.run())
        url = d.url.replace("http", "ws") + "v1/stream?truth=1"
        async with websockets.connect(url) as ws:
            types: set[str] = set()
            while not {"status", "truth", "location"} <= types:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
                types |= {m["type"] for m in (msg if isinstance(msg, list) else [msg])}
        feeder.cancel()
        timeouts = d.pipeline.assembler.stats.timeouts
        assert timeouts > 10, "incomplete blinks were not flushed after the timer's failure"
        async with httpx.AsyncClient(base_url=d.url, timeout=5.0) as c:
            st = (await c.get("/v1/status")).json()
            text = (await c.get("/metrics")).text
        assert st["loop_errors"] == {"assembly-timer": 1, "truth-stream": 1, "status-stream": 1}
        assert st["task_crashes"] == 0
        assert {"xrloc:assembly-timer", "xrloc:truth-stream", "xrloc:status-stream"} <= set(st["tasks"])
        assert 'xrloc_loop_errors_total{loop="assembly-timer"} 1' in text
        warned = [r for r in caplog.records if "injected failure" in r.getMessage()]
        assert len(warned) == 3 and all(r.levelname == "WARNING" for r in warned)
    finally:
        await d.stop()


# -- pool dispatch ---------------------------------------------------------------------------------

def _pool_pipeline(filter_factory):
    from server.metrics import Metrics
    from server.pipeline import Pipeline
    from server.stream import StreamHub
    from xrloc_core.geometry import paper_setup

    return Pipeline(paper_setup(), assembler=None, filter_factory=filter_factory,
                    hub=StreamHub(), metrics=Metrics(), dispatch="pool", pool_workers=1)


def _measurement(tag: str, seq: int):
    import numpy as np

    from xrloc_core.measurement import Measurement

    return Measurement(tag, seq, 0.01 * seq, np.zeros(6), np.zeros(6))


async def test_pool_close_waits_for_running_updates_off_the_loop():
    import threading
    import time

    entered, release = threading.Event(), threading.Event()
    released_in_time: list[bool] = []

    class HeldFilter:
        def update(self, m):
            entered.set()
            released_in_time.append(release.wait(5))  # set by the loop while close() waits
            return None

    pipe = _pool_pipeline(lambda tag: HeldFilter())
    pipe.start()
    pipe.measurement_received(_measurement("a", 0), time.perf_counter_ns())
    assert await asyncio.to_thread(entered.wait, 5)
    closing = asyncio.create_task(pipe.close())
    await asyncio.sleep(0)
    assert not closing.done()  # the running update holds it...
    release.set()  # ...and the loop is free to let it go
    await asyncio.wait_for(closing, 10)
    assert released_in_time == [True]
    pipe.measurement_received(_measurement("a", 1), time.perf_counter_ns())  # after close: dropped
    assert len(released_in_time) == 1


async def test_pool_bias_change_waits_for_the_running_update():
    import threading
    import time

    entered, release = threading.Event(), threading.Event()
    events: list[str] = []

    class RecordingFilter:
        inside = False

        def update(self, m):
            self.inside = True
            events.append(f"update{m.seq}")
            entered.set()
            release.wait(5)
            self.inside = False
            return None

        def set_bias(self, bias):
            events.append("set_bias" + ("-inside" if self.inside else ""))
            self.bias = bias

    pipe = _pool_pipeline(lambda tag: RecordingFilter())
    pipe.start()
    try:
        pipe.measurement_received(_measurement("a", 0), time.perf_counter_ns())
        assert await asyncio.to_thread(entered.wait, 5)
        pipe.set_bias("bias-1")
        pipe.set_bias("bias-2")  # the newest wins
        assert events == ["update0"]
        release.set()
        await wait_for(lambda: not pipe.tags["a"].busy, timeout_s=5)
        assert events == ["update0", "set_bias"] and pipe.tags["a"].filter.bias == "bias-2"
        pipe.set_bias("bias-3")  # idle filter: at once
        assert events[-1] == "set_bias" and pipe.tags["a"].filter.bias == "bias-3"
        pipe.measurement_received(_measurement("a", 1), time.perf_counter_ns())
        await wait_for(lambda: not pipe.tags["a"].busy, timeout_s=5)
        assert events == ["update0", "set_bias", "set_bias", "update1"]
    finally:
        release.set()
        await pipe.close()


async def test_metrics_export_counts_as_counters_each_with_help(daemon, feeding):
    import httpx

    from tests.unit.test_metrics import families

    await wait_for(lambda: daemon.pipeline.c_fixes.value > 10)
    async with httpx.AsyncClient(base_url=daemon.url, timeout=5.0) as c:
        r = await c.get("/metrics")
    fam = families(r.text)
    kinds = {name: f["type"] for name, f in fam.items()}
    for name in ("xrloc_port_bytes_total", "xrloc_port_frames_total", "xrloc_port_min_crc_errors_total",
                 "xrloc_port_min_bytes_in_total", "xrloc_assembly_emitted_total", "xrloc_fixes_total"):
        assert kinds.get(name) == "counter", name
    assert kinds["xrloc_port_open"] == "gauge" and kinds["xrloc_stream_clients"] == "gauge"
    assert not [n for n, k in kinds.items() if k == "counter" and not n.endswith("_total")]
    assert not [n for n, k in kinds.items() if k != "counter" and n.endswith("_total")]
    assert all(f["help"] for f in fam.values())
    rx0 = [s for s in fam["xrloc_port_bytes_total"]["samples"] if 'port="rx0"' in s]
    assert len(rx0) == 1 and float(rx0[0].split()[-1]) > 0


# -- start-up line and port messages ---------------------------------------------------------------

async def test_serve_prints_where_it_serves_and_warns_of_a_missing_receiver(pty_receivers, tmp_path):
    import re
    import signal
    import socket
    import sys

    from xrloc_core.geometry import paper_setup, setup_to_toml

    missing = str(tmp_path / "no-such-rx")
    paths = pty_receivers.paths[:5] + [missing]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "xrloc.toml"
    cfg.write_text(setup_to_toml(paper_setup()) + "".join(f'[[receivers]]\nport = "{p}"\n' for p in paths)
                   + f'[server]\nport = {port}\nstate_dir = "{tmp_path / "state"}"\n', encoding="utf-8")
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "server.cli", "serve", "--config", str(cfg),
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 60)).decode()
        m = re.fullmatch(rf"xrloc \S+ serving on http://127\.0\.0\.1:{port}/ \((\d) of 6 receivers open, MAC off\)\n",
                         line)
        assert m, line
        proc.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(proc.wait(), 15) == 0
        err = (await proc.stderr.read()).decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert int(m.group(1)) <= 5
    warned = [ln for ln in err.splitlines() if "receivers open" in ln]
    assert len(warned) == 1 and "WARNING" in warned[0] and "rx5" in warned[0], err
    assert f"rx5: cannot open {missing}: [Errno 2] No such file or directory" in err, err
    assert "could not open port" not in err and err.count("Errno") == 1, err


async def test_port_errors_are_short_and_a_lost_port_says_when_it_is_back(pty_receivers, caplog):
    import logging

    from server.ports import PortSupervisor
    from xrloc_core.wire.receive import ReceiverChannel

    caplog.set_level(logging.INFO, logger="server.ports")
    pty_receivers.unplug(0)
    sup = PortSupervisor("rx0", pty_receivers.paths[0], 115200, ReceiverChannel("rx0"), lambda f, t: None, seed=0)
    task = asyncio.create_task(sup.run())
    try:
        await wait_for(lambda: sup.stats.last_error != "", timeout_s=5)
        assert sup.stats.last_error == "open failed: [Errno 2] No such file or directory"
        pty_receivers.replug(0)
        await wait_for(lambda: sup.stats.state == "open", timeout_s=5)
        assert sup.stats.last_error == ""
        pty_receivers.unplug(0)
        await wait_for(lambda: sup.stats.state != "open", timeout_s=5)
        assert sup.stats.last_error.startswith("lost: ") and "could not" not in sup.stats.last_error
        pty_receivers.replug(0)
        await wait_for(lambda: sup.stats.state == "open", timeout_s=5)
        assert sup.stats.last_error == ""
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    msgs = [r.getMessage() for r in caplog.records if r.name == "server.ports"]
    assert sum("opened" in m for m in msgs) == 1
    again = [m for m in msgs if "open again after" in m]
    assert len(again) == 1 and again[0].startswith("rx0: open again after "), msgs


# -- assignments reach the store before the air ------------------------------------------------------

async def test_an_assignment_is_committed_before_its_downlink_is_sent(pty_receivers, tmp_path):
    import threading

    from server.records import TagAssignment
    from server.store import Store
    from server.tags import StoreFirstGateway

    sent: list[tuple[bytes, list]] = []

    class AirGateway:
        ready = True
        on_packet = None

        async def transmit(self, packet, *, at_us=None):
            sent.append((packet, [a.eui for a in store.assignments()]))  # what a kill -9 now would keep
            return "ok"

    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"))
    store = d.store = await asyncio.to_thread(Store.open, str(tmp_path / "state"))
    await d.tags.load(store)
    try:
        slow = threading.Event()
        save = store.save_assignment

        def slow_save(*args, **kw):
            slow.wait(5)  # an fsync that takes its time
            return save(*args, **kw)

        store.save_assignment = slow_save
        inner = AirGateway()
        gw = StoreFirstGateway(inner, d.tags.writes_committed)
        gw.on_packet = print
        assert inner.on_packet is print and gw.ready  # the rest is the gateway's own
        d.tags.assignment_changed(TagAssignment("70b3d5499a1c0001", 1, 3, 20, 50.0, 7))
        tx = asyncio.create_task(gw.transmit(b"assignment", at_us=None))
        await asyncio.sleep(0.05)
        assert not sent and not tx.done()  # held while the write is pending
        slow.set()
        assert await asyncio.wait_for(tx, 5) == "ok"
        assert sent == [(b"assignment", ["70b3d5499a1c0001"])]
        assert await gw.transmit(b"sync") == "ok"  # nothing pending: straight through
    finally:
        slow.set()
        await asyncio.to_thread(store.close)


async def test_a_method_the_path_does_not_have_is_a_405_naming_the_allowed_ones(daemon):
    import httpx

    async with httpx.AsyncClient(base_url=daemon.url, timeout=5.0) as c:
        r = await c.put("/v1/tags", json={"id": "70b3d5499a1c0001"})
        spec = (await c.get("/openapi.json")).json()
        docs = (await c.get("/docs")).text
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed" and r.json()["message"]
    assert "GET" in r.headers["allow"]  # Starlette names the first route's methods only
    assert "/v1/tags" in spec["paths"]
    # /docs loads Swagger UI from the daemon itself, never from a CDN (the browser test renders it offline)
    assert "/docs-assets/swagger-ui-bundle.js" in docs and "http" not in docs.split("<script", 1)[1].split(">")[0]
    assert "cdn." not in docs


# -- deployment files agree ------------------------------------------------------------------------

def test_udev_rules_cover_the_devices_the_example_config_names():
    import pathlib
    import re
    import tomllib

    root = pathlib.Path(__file__).resolve().parents[2] / "deploy"
    rules = [ln for ln in (root / "99-xrloc.rules").read_text(encoding="utf-8").replace("\\\n", " ").splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    cfg = tomllib.loads((root / "xrloc.toml").read_text(encoding="utf-8"))
    assert len(rules) == 2 and all('ENV{ID_MM_DEVICE_IGNORE}="1"' in r and 'GROUP="dialout"' in r for r in rules)
    rx_rule = next(r for r in rules if 'ATTRS{idVendor}=="0483"' in r and 'ATTRS{idProduct}=="5740"' in r)
    assert 'SYMLINK+="xrloc-rx-$attr{serial}"' in rx_rule
    gw_rule = next(r for r in rules if r is not rx_rule)
    vendor = re.search(r'ENV\{ID_VENDOR\}=="([^"]+)"', gw_rule).group(1)
    model = re.search(r'ENV\{ID_MODEL\}=="([^"]+)"', gw_rule).group(1)
    assert cfg["gateway"]["port"] == f"/dev/serial/by-id/usb-{vendor}_{model}-if00"
    ports = [r["port"] for r in cfg["receivers"]]
    assert ports == [f"/dev/serial/by-id/usb-XRLoc_EVB1000_RX{i}-if00" for i in range(6)]
