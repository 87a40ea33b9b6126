"""Faults the living room throws at the daemon, each bounded in time: line noise on every port, a
gateway that stops answering, a stream client that stops reading, and ``kill -9`` in the middle of
writes. (A receiver that vanishes and returns: test_daemon_api.py and test_emulator.py; SIGTERM
during start-up and a blocked loop's watchdog: test_service.py.)"""

import asyncio
import base64
import dataclasses
import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import sys

import httpx
import numpy as np
import websockets

from server.config import load_config
from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_calibration_rest import offline_calibration
from tests.integration.test_daemon_api import Feeder
from tests.integration.notify_listener import NotifyListener
from tests.integration.test_daemon_e2e import TRACK_TIMEOUT_S, start_emulator, tracking, wait_for
from xrloc_core.calibration import calibration_to_toml
from xrloc_core.geometry import paper_setup
from xrloc_core.sim.bias import random_bias


def slots(d: Daemon) -> dict[str, tuple[int, int, int]]:
    return {t["id"]: (t["slot"]["slot"], t["slot"]["period_slots"], t["slot"]["short_id"])
            for t in d.tags.views() if t["slot"] is not None}


async def fixes_per_s(d: Daemon, seconds: float) -> float:
    n0 = d.pipeline.c_fixes.value
    await asyncio.sleep(seconds)
    return (d.pipeline.c_fixes.value - n0) / seconds


async def test_line_noise_on_every_port_and_a_mute_gateway_cost_no_slot_and_little_localization(tmp_path):
    emu = await start_emulator(tmp_path, n_tags=3, rate_hz=50.0, trajectory="static", seed=12)
    cfg = load_config(emu.config_path, env={})
    cfg = dataclasses.replace(cfg, mac=dataclasses.replace(cfg.mac, options={**cfg.mac.options, "sync_period_s": 1.0}))
    d = Daemon(cfg, seed=4)
    noise = None
    try:
        await d.start()
        await wait_for(lambda: tracking(d, 3), TRACK_TIMEOUT_S, "3 tags joined and tracking")
        held = slots(d)
        nominal = await fixes_per_s(d, 1.0)

        # random bytes between the frames of all seven ports, ~3 kB/s each (a bad USB hub, EMI)
        for i in range(6):
            emu.line_noise(i, 3000.0)
        rng = np.random.default_rng(1)

        async def gateway_noise():
            while True:
                emu.gateway.write_frame(rng.integers(0, 256, 60, dtype=np.uint8).tobytes())
                await asyncio.sleep(0.02)

        noise = asyncio.create_task(gateway_noise(), name="test:gateway-noise")
        noisy = await fixes_per_s(d, 2.0)
        noise.cancel()
        await asyncio.gather(noise, return_exceptions=True)
        for i in range(6):
            emu.line_noise(i, 0.0)
        st = d.status.report()
        assert all(r["decoder"]["bytes_skipped"] > 1000 for r in st["receivers"]), st["receivers"]
        assert st["gateway"]["port"]["decoder"]["bytes_skipped"] > 1000, st["gateway"]
        assert noisy >= 0.85 * nominal, (noisy, nominal)
        assert slots(d) == held and st["task_crashes"] == 0 and st["receivers_open"] == 6

        # the gateway stops answering (requests time out, no uplinks), then comes back
        syncs = d.mac.status()["syncs"]
        emu.mute_gateway(2.5)
        await wait_for(lambda: d.mac.status()["counters"]["sync_failures"] >= 1, 5.0, "a failed sync")
        muted = await fixes_per_s(d, 1.0)
        assert muted >= 0.85 * nominal, (muted, nominal)  # the tags keep blinking in their slots
        await wait_for(lambda: d.mac.status()["syncs"] >= syncs + 2, 10.0, "syncs again")
        assert slots(d) == held and d.mac.status()["tags_active"] == 3
        assert d.gateway.status()["port"]["losses"] == 0 and d.gateway.counters.timeouts >= 1
        await wait_for(lambda: tracking(d, 3), 5.0, "every tag still tracking")
    finally:
        if noise is not None and not noise.done():
            noise.cancel()
        await d.stop()
        await emu.stop()


def stuck_client(host: str, port: int) -> socket.socket:
    """A WebSocket client that completes its handshake and then never reads again (a frozen headset),
    with a small receive buffer so that the server's side backs up within a second."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.settimeout(5)
    s.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(f"GET /v1/stream HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return s


async def latencies_us(ws, seconds: float) -> list[int]:
    out: list[int] = []
    end = asyncio.get_running_loop().time() + seconds
    while asyncio.get_running_loop().time() < end:
        doc = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
        out += [m["latency_us"] for m in (doc if isinstance(doc, list) else [doc]) if m["type"] == "location"]
    return out


async def test_a_stuck_stream_client_costs_the_others_nothing_and_holds_bounded_memory(pty_receivers, tmp_path):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), seed=2)
    await d.start()
    feeder = d.tasks.spawn("test-feeder", Feeder(pty_receivers, {a: (0.6 + 0.4 * a, 1.5) for a in range(1, 6)}).run())
    stuck = None
    try:
        host, port = "127.0.0.1", d.port
        async with websockets.connect(f"ws://{host}:{port}/v1/stream", max_size=None) as ws:
            await ws.recv()  # hello
            await latencies_us(ws, 1.0)  # the filters converge
            before = await latencies_us(ws, 1.5)
            stuck = await asyncio.to_thread(stuck_client, host, port)
            me = stuck.getsockname()[:2]
            conns = d.web._server.server_state.connections
            proto = next(c for c in conns if getattr(c, "client", None) and tuple(c.client[:2]) == me)

            def backed_up() -> bool:  # its sender waits for the socket to drain: nothing more is queued
                return not proto.writable.is_set()

            await wait_for(backed_up, 10.0, "the stuck client's socket to back up")
            skipped = d.hub.status()["skipped_for_slow_clients"]
            during = await latencies_us(ws, 1.5)
            buffered = [proto.transport.get_write_buffer_size()]
            await asyncio.sleep(1.0)
            buffered.append(proto.transport.get_write_buffer_size())
            assert backed_up() and d.hub.status()["skipped_for_slow_clients"] > skipped + 500
        # what waits for it is one transport buffer (asyncio's 64 KiB high-water mark plus the batch
        # that crossed it), not a queue that grows with time
        assert max(buffered) <= 64 * 1024 + 32 * 1024 and buffered[1] <= buffered[0] + 1024, buffered
        p50 = lambda v: float(np.median(v))  # noqa: E731
        p99 = lambda v: float(np.quantile(v, 0.99))  # noqa: E731
        assert len(during) >= 0.8 * len(before), (len(during), len(before))  # the fast client still gets them
        assert p50(during) <= 2 * p50(before) + 1000 and p99(during) <= 4 * p99(before) + 5000, \
            (p50(before), p50(during), p99(before), p99(during))
    finally:
        if stuck is not None:
            stuck.close()
        feeder.cancel()
        await d.stop()


# -- kill -9 in the middle of writes -----------------------------------------------------------------

class DemoProcess:
    """``xrloc demo`` (emulator with MAC + daemon) in its own process, on a state dir that outlives it."""

    def __init__(self, state_dir, log_path, env: dict | None = None) -> None:
        self.state_dir = str(state_dir)
        self.log_path = log_path
        self.env = env or {}
        self.proc = None
        self.url = ""

    async def start(self) -> None:
        self._log = open(self.log_path, "ab")
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "server.cli", "demo", "--tags", "2", "--rate", "20", "--trajectory", "static",
            "--port", "0", "--seed", "3", "--state-dir", self.state_dir,
            stdout=asyncio.subprocess.PIPE, stderr=self._log, env={**os.environ, "XRLOC_API_TOKEN": "", **self.env})
        while not self.url:
            line = (await asyncio.wait_for(self.proc.stdout.readline(), 60)).decode()
            assert line, f"the demo exited: {open(self.log_path, encoding='utf-8', errors='replace').read()[-2000:]}"
            if m := re.search(r"viewer\s+(http://\S+)", line):
                self.url = m.group(1)
        self._drain = asyncio.create_task(self._read_rest(), name="test:demo-stdout")

    async def _read_rest(self) -> None:
        while await self.proc.stdout.readline():
            pass

    async def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.returncode is None:
            self.proc.send_signal(sig)
        rc = await asyncio.wait_for(self.proc.wait(), 20)
        await asyncio.gather(self._drain, return_exceptions=True)
        self._log.close()
        return rc


def integrity(path) -> str:
    conn = sqlite3.connect(path)
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


async def test_kill_9_during_writes_loses_nothing_acknowledged(tmp_path):
    state = tmp_path / "state"
    cal_text = calibration_to_toml(offline_calibration(random_bias(6, np.random.default_rng(7))))
    acked_tags: dict[str, dict] = {}
    acked_versions: dict[int, str] = {}
    demo = DemoProcess(state, tmp_path / "demo.log")
    await demo.start()
    try:
        async with httpx.AsyncClient(base_url=demo.url, timeout=5.0) as c:
            assert (await c.get("/v1/array")).json()["fingerprint"] == paper_setup().array.fingerprint()
            await wait_for_async(c, lambda tags: sum(t["slot"] is not None for t in tags) == 2, "the demo's tags joined")
            joined = {t["id"]: t["slot"] for t in (await c.get("/v1/tags")).json()}
            sid = (await c.post("/v1/calibration/sessions", json={"name": "interrupted"})).json()["id"]
            r = await c.post(f"/v1/calibration/sessions/{sid}/points",
                             json={"name": "p1", "position": [1.5, 1.5], "tag": next(iter(joined)), "blinks": 5000})
            assert r.status_code == 202, r.text

            async def add_tags():
                for i in range(10_000):
                    eui = f"70b3d5ff{i:08x}"
                    r = await c.post("/v1/tags", json={"id": eui, "name": f"t{i}", "rate_hz": 1.0})
                    assert r.status_code == 201, r.text
                    acked_tags[eui] = r.json()

            async def add_versions():
                for i in range(10_000):
                    r = await c.post("/v1/calibration/versions", json={"toml": cal_text, "name": f"v{i}"})
                    assert r.status_code == 201, r.text
                    acked_versions[r.json()["version"]] = f"v{i}"

            async def kill_soon():
                await wait_for(lambda: len(acked_tags) >= 10 and len(acked_versions) >= 10, 20.0, "writes")
                demo.proc.send_signal(signal.SIGKILL)  # with requests in flight and captures pending

            results = await asyncio.gather(add_tags(), add_versions(), kill_soon(), return_exceptions=True)
            assert all(isinstance(e, httpx.TransportError) for e in results[:2]), results
    finally:
        rc = await demo.stop(signal.SIGKILL)
    assert rc == -signal.SIGKILL
    # what a restart will find, before it touches anything: copies with their write-ahead logs
    check = tmp_path / "check"
    check.mkdir()
    for f in state.iterdir():
        shutil.copy(f, check / f.name)
    assert integrity(check / "xrloc.sqlite3") == "ok" and integrity(check / "calibration.sqlite3") == "ok"

    with NotifyListener(str(tmp_path / "notify")) as n:  # the demo speaks to a service manager as serve does
        demo = DemoProcess(state, tmp_path / "demo2.log", env={"NOTIFY_SOCKET": n.address})
        await demo.start()
        try:
            async with httpx.AsyncClient(base_url=demo.url, timeout=5.0) as c:
                tags = {t["id"]: t for t in (await c.get("/v1/tags")).json()}
                versions = {v["version"]: v for v in (await c.get("/v1/calibration")).json()["versions"]}
                session = (await c.get(f"/v1/calibration/sessions/{sid}")).json()
            await n.wait(lambda: n.times("READY", "1"), 10)
        finally:
            assert await demo.stop() == 0
        await n.wait(lambda: n.times("STOPPING", "1"), 5)
    for eui, acked in acked_tags.items():
        assert eui in tags and tags[eui]["slot"] == acked["slot"] and tags[eui]["name"] == acked["name"], eui
    for eui, slot in joined.items():  # the slots of the tags that joined on their own, restored exactly
        assert tags[eui]["slot"] == slot, eui
    assert all(versions[v]["name"] == name for v, name in acked_versions.items())
    assert session["name"] == "interrupted" and session["points"][0]["captured"] > 0
    assert integrity(state / "xrloc.sqlite3") == "ok" and integrity(state / "calibration.sqlite3") == "ok"


async def wait_for_async(c: httpx.AsyncClient, pred, what: str, timeout_s: float = 40.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred((await c.get("/v1/tags")).json()):
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.2)
