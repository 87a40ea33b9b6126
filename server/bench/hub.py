"""``xrloc bench hub``: two modules on a broker and a hub, measured.

A private mosquitto (:mod:`server.bench.broker`), two ``xrloc demo`` processes publishing to it
(modules ``a`` and ``b``, ``--tags`` tags each at ``--rate`` Hz on random walks, different EUIs and
site poses) and an ``xrloc hub`` process merging them. This process holds two WebSocket clients:
one on module ``a``'s own stream, one on the hub's. Printed:

* the hub's added latency: for every fix of module ``a``, the time from its arrival at the
  module's stream client to the arrival of the hub's fix made from it (``source`` names the module
  and its ``seq``) at the hub's client; one process, one monotonic clock;
* beside it, from the same run, the module's own latency (``latency_us``: the last report byte
  read from the pty to the send on its stream), and the hub fix's ``latency_us`` (the same read
  to the hub's send, across the broker);
* broker messages per second in and out (mosquitto's own ``$SYS/broker/messages/received`` and
  ``sent`` counters, every second);
* CPU of the hub process, the broker and each module's daemon (the demo process; its emulator runs
  in a process of its own), % of one core;
* the cost of one QoS-0 publish call with xrloc's client.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from .broker import Mosquitto, served_url  # stdlib only: no cost to the other benches

DEFAULT_TAGS = 5
DEFAULT_RATE_HZ = 100.0
DEFAULT_DURATION_S = 10.0
SETTLE_S = 3.0
"""Joining, slot settling and filter convergence before the measured window."""
START_TIMEOUT_S = 120.0
POSES = {"a": (0.0, 0.0, 0.0), "b": (6.0, 0.0, 0.0)}
"""Two rooms side by side (the site frame); the hub takes the poses from the modules' hellos."""
CLK_TCK = os.sysconf("SC_CLK_TCK")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=DEFAULT_TAGS, help=f"tags per module (default {DEFAULT_TAGS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="measured seconds (default 10)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="one JSON object instead of a table")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _q(values: list[float]) -> dict[str, float]:
    import numpy as np

    if not values:
        return {"n": 0, "p50": math.nan, "p99": math.nan}
    a = np.asarray(values)
    return {"n": len(values), "p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1)}


def _walks(module: str, n: int, seed: int) -> list[dict[str, Any]]:
    """Random-waypoint walks in the 3 x 3 m demo room, 0.5-1.5 m/s, EUIs distinct per module."""
    rng = random.Random(f"{seed}:{module}")
    lines = []
    for k in range(n):
        eui = f"70b3d590000{'ab'.index(module) + 1:01x}{k + 1:04x}"
        t, x, y = 0.0, rng.uniform(0.4, 2.6), rng.uniform(0.6, 2.6)
        while t < 3600.0:
            lines.append({"tag": f"{module}{k + 1}", "eui": eui, "t": round(t, 3), "x": round(x, 3), "y": round(y, 3)})
            nx, ny = rng.uniform(0.4, 2.6), rng.uniform(0.6, 2.6)
            t += max(0.05, math.hypot(nx - x, ny - y) / rng.uniform(0.5, 1.5))
            x, y = nx, ny
    return lines


class _Proc:
    def __init__(self, folder: str, name: str, args: list[str]) -> None:
        self.log_path = os.path.join(folder, f"{name}.log")
        self.name = name
        with open(self.log_path, "w", encoding="utf-8") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", *args], stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        self.url = ""

    def log(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    async def wait_url(self) -> str:
        t0 = time.monotonic()
        while not self.url:
            if self.proc.poll() is not None or time.monotonic() - t0 > START_TIMEOUT_S:
                raise RuntimeError(f"{self.name} did not start:\n{self.log()[-2000:]}")
            self.url = served_url(self.log())
            await asyncio.sleep(0.1)
        return self.url

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(2)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class _Sys:
    """mosquitto's ``$SYS`` message counters, through Paho's threaded loop."""

    def __init__(self, port: int) -> None:
        import paho.mqtt.client as paho

        self.values: dict[str, list[tuple[float, int]]] = {"received": [], "sent": []}
        self.lock = threading.Lock()
        c = self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id="xrloc-bench-sys")
        c.on_connect = lambda cl, *a: cl.subscribe([("$SYS/broker/messages/received", 0),
                                                    ("$SYS/broker/messages/sent", 0)])
        c.on_message = self._message
        c.connect("127.0.0.1", port, 30)
        c.loop_start()

    def _message(self, client: Any, userdata: Any, msg: Any) -> None:
        with self.lock:
            self.values[msg.topic.rsplit("/", 1)[1]].append((time.monotonic(), int(msg.payload)))

    def rate(self, t0: float, t1: float) -> float:
        with self.lock:
            out = 0.0
            for v in self.values.values():
                inside = [x for x in v if t0 <= x[0] <= t1]
                if len(inside) >= 2:
                    out += (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])
            return out

    def rates(self, t0: float, t1: float) -> dict[str, float]:
        with self.lock:
            out = {}
            for k, v in self.values.items():
                inside = [x for x in v if t0 <= x[0] <= t1]
                out[k] = (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0]) if len(inside) >= 2 else math.nan
            return out

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


async def _client(url: str, out: dict, key, stop: asyncio.Event) -> None:
    import websockets

    async with websockets.connect(url + "?types=location", max_size=None) as ws:
        await ws.recv()  # hello
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), 0.5)
            except asyncio.TimeoutError:
                continue
            now = time.perf_counter_ns()
            doc = json.loads(data)
            for m in doc if isinstance(doc, list) else [doc]:
                if m.get("type") == "location":
                    out[key(m)] = (now, m.get("latency_us"))


PUBLISH_N = 5000
PAYLOAD = b"x" * 330
"""About a JSON location message."""


async def _publish_cost(port: int) -> dict[str, float]:
    """us per QoS-0 publish call of xrloc's client (Paho on the loop)."""
    from ..mqtt import MqttClient, mqtt_settings

    out: dict[str, float] = {}
    c = MqttClient(mqtt_settings({"url": f"mqtt://127.0.0.1:{port}", "module": "cost"}, None, {}), "xrloc-bench-cost")
    await c.connect()
    try:
        t0 = time.perf_counter()
        for k in range(PUBLISH_N):
            c.publish(f"bench/cost/{k % 10}", PAYLOAD)
            if k % 50 == 49:
                await asyncio.sleep(0)  # the socket drains between bursts, as between fixes
        out["paho_on_loop_us"] = round((time.perf_counter() - t0) / PUBLISH_N * 1e6, 1)
        await c.drained()
    finally:
        await c.disconnect()
    return out


async def _bench(args: argparse.Namespace) -> dict[str, Any]:
    import httpx

    folder = tempfile.mkdtemp(prefix="xrloc-bench-hub-")
    broker = Mosquitto(folder)
    procs: dict[str, _Proc] = {}
    sysc = None
    try:
        cost = await _publish_cost(broker.port)
        for m, (x, y, yaw) in POSES.items():
            with open(os.path.join(folder, f"{m}.jsonl"), "w", encoding="utf-8") as fh:
                fh.writelines(json.dumps(line) + "\n" for line in _walks(m, args.tags, args.seed))
            with open(os.path.join(folder, f"{m}.toml"), "w", encoding="utf-8") as fh:
                fh.write(f'[mqtt]\nmodule = "{m}"\n[site]\nx = {x}\ny = {y}\nyaw_deg = {yaw}\n')
            procs[m] = _Proc(folder, m, ["demo", "--port", "0", "--rate", str(args.rate), "--seed", str(args.seed),
                                         "--script", os.path.join(folder, f"{m}.jsonl"), "--mqtt", broker.url,
                                         "--config", os.path.join(folder, f"{m}.toml")])
        with open(os.path.join(folder, "hub.toml"), "w", encoding="utf-8") as fh:
            fh.write(f'[mqtt]\nurl = "{broker.url}"\nmodule = "hub"\n[server]\nport = 0\n'
                     '[[modules]]\nname = "a"\n[[modules]]\nname = "b"\n')
        procs["hub"] = _Proc(folder, "hub", ["hub", "--config", os.path.join(folder, "hub.toml")])
        for p in procs.values():
            await p.wait_url()
        async with httpx.AsyncClient(timeout=10) as http:
            t0 = time.monotonic()
            while True:
                tags = (await http.get(procs["hub"].url + "v1/tags")).json()
                if sum(t["state"] == "tracking" and not t["id"].startswith("addr-") for t in tags) >= 2 * args.tags:
                    break
                if time.monotonic() - t0 > START_TIMEOUT_S:
                    raise RuntimeError(f"the hub never tracked all {2 * args.tags} tags: {len(tags)} seen")
                await asyncio.sleep(0.3)
        sysc = _Sys(broker.port)
        await asyncio.sleep(SETTLE_S)
        mod_rx: dict = {}
        hub_rx: dict = {}
        stop = asyncio.Event()
        tasks = [asyncio.create_task(_client(procs["a"].url.replace("http", "ws", 1) + "v1/stream", mod_rx,
                                             lambda m: (m["tag"], m["seq"]), stop)),
                 asyncio.create_task(_client(procs["hub"].url.replace("http", "ws", 1) + "v1/stream", hub_rx,
                                             lambda m: (m["tag"], m["source"]["module"], m["source"]["seq"]), stop))]
        await asyncio.sleep(1.0)
        mod_rx.clear()
        hub_rx.clear()
        pids = {"hub": procs["hub"].proc.pid, "broker": broker.proc.pid, "a": procs["a"].proc.pid,
                "b": procs["b"].proc.pid}
        cpu0 = {k: _cpu_s(p) for k, p in pids.items()}
        w0 = time.monotonic()
        await asyncio.sleep(args.duration)
        w1 = time.monotonic()
        cpu = {k: round(100.0 * (_cpu_s(p) - cpu0[k]) / (w1 - w0), 1) for k, p in pids.items()}
        await asyncio.sleep(0.5)  # the last fixes arrive at the hub's client
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        added, module_lat, hub_lat = [], [], []
        for (tag, seq), (t_mod, lat) in mod_rx.items():
            if lat is not None:
                module_lat.append(float(lat))
            h = hub_rx.get((tag, "a", seq))
            if h is not None:
                added.append((h[0] - t_mod) / 1e3)
                if h[1] is not None:
                    hub_lat.append(float(h[1]))
        rates = sysc.rates(w0, w1 + 1.0)
        return {
            "tags": 2 * args.tags, "rate_hz": args.rate, "duration_s": round(w1 - w0, 1),
            "hub_added_latency_us": _q(added), "module_stream_latency_us": _q(module_lat),
            "hub_fix_latency_us": _q(hub_lat), "matched": f"{len(added)}/{len(mod_rx)}",
            "hub_fixes_per_s": round(len(hub_rx) / (w1 - w0 + 0.5), 1),
            "broker_messages_per_s": {k: round(v, 1) for k, v in rates.items()},
            "cpu_percent_of_a_core": cpu, "publish_call_us": cost, "folder": folder,
            "hub_cpu_us_per_fix": round(cpu["hub"] * 1e4 / max(1.0, len(hub_rx) / (w1 - w0 + 0.5)), 1),
        }
    finally:
        if sysc is not None:
            sysc.close()
        for p in procs.values():
            p.stop()
        broker.stop()


def run(args: argparse.Namespace) -> int:
    if args.tags < 1 or args.tags * args.rate > 1000:
        print("xrloc bench hub: --tags x --rate must be 1..1000 blinks/s per module", file=sys.stderr)
        return 2
    r = asyncio.run(_bench(args))
    if args.json:
        print(json.dumps(r))
        return 0
    a, m, h = r["hub_added_latency_us"], r["module_stream_latency_us"], r["hub_fix_latency_us"]
    b, c = r["broker_messages_per_s"], r["cpu_percent_of_a_core"]
    print(f"xrloc bench hub: 2 modules x {args.tags} tags x {args.rate:g} Hz ({r['tags']} tags), "
          f"{r['duration_s']:g} s measured, one machine")
    print(f"  {'figure':<46} {'p50':>9} {'p99':>9}")
    print(f"  {'added latency, module client -> hub client (us)':<46} {a['p50']:>9} {a['p99']:>9}   ({r['matched']} fixes matched)")
    print(f"  {'baseline: module stream latency_us (us)':<46} {m['p50']:>9} {m['p99']:>9}")
    print(f"  {'hub fix latency_us, pty read -> hub send (us)':<46} {h['p50']:>9} {h['p99']:>9}")
    print(f"  broker messages/s: {b['received']:.0f} received, {b['sent']:.0f} sent "
          f"(hub fixes on its stream: {r['hub_fixes_per_s']:.0f}/s)")
    print(f"  CPU, % of one core: hub {c['hub']} ({r['hub_cpu_us_per_fix']:g} us per fix), broker {c['broker']}; "
          f"baseline: the daemons of modules a {c['a']}, b {c['b']} (their emulators run apart)")
    print(f"  one QoS-0 publish: {r['publish_call_us']['paho_on_loop_us']:g} us (Paho on the event loop, as xrloc runs it)")
    return 0
