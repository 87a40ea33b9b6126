"""``xrloc bench stream``: the stream's encode + send cost, fan-out latency, slow clients, clock sync.

Part 1 (in this process): one fix as JSON and as MessagePack (bytes), and the CPU per 1000 fixes of
encoding once per (frame, encoding) and of the per-send fields, beside the same-run baseline of
encoding it once per client (the stdlib ``json`` and orjson).

Part 2 (live): a stream server in its own process (the daemon's :class:`~server.stream.StreamService`
and WebSocket stack behind uvicorn, fed ``--rate`` synthetic fixes per second over ``--tags`` tags,
no filters, so its CPU is the stream's) and clients in two other processes: one ``xrloc_client``
client (clock sync) and the slow readers in one, the other fast clients in the other, as plain
sockets that only timestamp what they receive and parse it after the run. Phases:
one client; ``--clients`` clients of which ``--slow`` read slowly (JSON, then MessagePack); the same
with every client encoding for itself (the baseline). Per phase: the server's CPU per 1000 fixes,
the fast clients' latency from publish to receive (one monotonic clock shared by the processes),
the server's memory and what waits for the slow clients, and the error of the clients' clock offset
estimate against the server's true clock (the client clocks run 3 s behind it on purpose).
"""


import argparse
import asyncio
import json
import math
import multiprocessing
import os
import time
from typing import Any

DEFAULT_TAGS = 10
DEFAULT_RATE = 1000.0
DEFAULT_CLIENTS = 16
DEFAULT_SLOW = 2
DEFAULT_DURATION_S = 6.0
SETTLE_S = 1.5
"""Clients connect, get their first clock samples, and the connect burst drains before measuring."""
SLOW_READ_S = 0.05
"""A slow client takes one frame every 50 ms (20 frames/s while the stream offers 1000 fixes/s)."""
CLIENT_SKEW_US = 3_000_000.0
"""The clients' clocks run 3 s behind the server's, so the offset estimate has something to find."""
CLK_TCK = os.sysconf("SC_CLK_TCK")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=DEFAULT_TAGS, help=f"tags (default {DEFAULT_TAGS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE, help="fixes per second in all (default 1000)")
    parser.add_argument("--clients", type=int, default=DEFAULT_CLIENTS, help="clients in the fan-out phases (16)")
    parser.add_argument("--slow", type=int, default=DEFAULT_SLOW, help="of which read slowly (2)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="measured seconds per phase (6)")
    parser.add_argument("--json", action="store_true", help="one JSON object instead of a table")


# -- part 1: encoding ------------------------------------------------------------------------------

def _sample_fix(k: int, tags: int) -> Any:
    from xrloc_core.measurement import Fix

    t = k * 0.001
    return Fix(f"70b3d5900000{k % tags:04x}", k // tags, t, 1.5 + 0.8 * math.cos(t), 1.7 + 0.6 * math.sin(t), 0.0,
               -0.8 * math.sin(t), 0.6 * math.cos(t), ((1.2e-5, 3e-7), (3e-7, 4.1e-5)), "tracking")


def encode_costs(n: int = 5000, clients: int = 16) -> dict[str, Any]:
    """Bytes per fix and CPU per 1000 fixes: shared encodings vs one per client."""
    import json as stdjson

    import orjson

    from xrloc_core.frames import frame_maps

    from ..stream_messages import location_message, render

    maps = frame_maps()
    fixes = [_sample_fix(k, 10) for k in range(n)]

    def messages():
        out = []
        for k, f in enumerate(fixes):
            m = location_message(f, f.tag, 1_765_650_000_000_000 + k * 1000, 1, receivers=6)
            m.frame, m.z_var = k, 0.01
            out.append(m)
        return out

    res: dict[str, Any] = {}
    for enc in ("json", "msgpack"):
        ms = messages()
        t0 = time.process_time()
        parts = [m.encoded(maps["unity"], enc)[0] for m in ms]
        t1 = time.process_time()
        sizes = [len(render([(p, 1)], enc, 2_000_000, 1_765_650_000_001_000)) for p in parts]
        t2 = time.process_time()
        res[f"{enc}_bytes_per_fix"] = round(sum(sizes) / len(sizes), 1)
        res[f"{enc}_encode_ms_per_1000_fixes"] = round((t1 - t0) / n * 1e6, 2)
        res[f"{enc}_send_fields_ms_per_1000_sends"] = round((t2 - t1) / n * 1e6, 2)
    # the baselines: every client turns every fix into its frame and encodes it itself
    ms = messages()
    t0 = time.process_time()
    for m in ms[: n // 4]:
        for _ in range(clients):
            stdjson.dumps(m.doc(maps["unity"]), separators=(",", ":"))
    t1 = time.process_time()
    for m in ms[: n // 4]:
        for _ in range(clients):
            orjson.dumps(m.doc(maps["unity"]))
    t2 = time.process_time()
    ms = messages()
    t3 = time.process_time()
    for m in ms:
        for _ in range(clients):
            m.encoded(maps["unity"], "json")  # the first client encodes, the others hit the cache
    t4 = time.process_time()
    res["clients"] = clients
    res["shared_json_ms_per_1000_fixes"] = round((t4 - t3) / n * 1e6, 2)
    res["per_client_orjson_ms_per_1000_fixes"] = round((t2 - t1) / (n // 4) * 1e6, 2)  # a quarter of the fixes
    res["per_client_stdlib_json_ms_per_1000_fixes"] = round((t1 - t0) / (n // 4) * 1e6, 2)
    return res


# -- part 2: the live server -----------------------------------------------------------------------

def _server_process(tags: int, rate: float, epoch_off_ns: int, conn: Any) -> None:
    """The stream server: uvicorn + StreamService + a paced publisher of synthetic fixes."""
    import logging

    from fastapi import FastAPI, WebSocket

    from ..api import WsConnection
    from ..stream import StreamHub, StreamService, StreamSettings
    from ..stream_messages import FixMessage, encode, location_message
    from ..tasks import TaskSet
    from ..web import WebServer

    logging.basicConfig(level=logging.WARNING)

    class Unshared(FixMessage):
        """The baseline: every client encodes the fix for itself."""

        __slots__ = ()

        def encoded(self, fmap: Any, encoding: str) -> Any:
            return encode(self.doc(fmap), encoding), True

    mode = {"share": True}

    def clock(ns: int | None = None) -> int:
        return ((time.perf_counter_ns() if ns is None else ns) + epoch_off_ns) // 1000

    async def main() -> None:
        tasks = TaskSet("bench")
        hub = StreamHub(clock)
        svc = StreamService(hub, tasks, lambda: {"version": "bench", "array": {}, "tags": []},
                            settings=StreamSettings(max_clients=256))
        app = FastAPI()

        @app.websocket("/v1/stream")
        async def stream(ws: WebSocket) -> None:
            await svc.connect(WsConnection(ws), query=dict(ws.query_params),
                              subprotocols=list(ws.scope.get("subprotocols", [])))

        @app.get("/status")
        async def status() -> dict:
            return hub.status()

        @app.post("/share/{on}")
        async def share(on: int) -> dict:
            mode["share"] = bool(on)
            return mode

        web = WebServer(app, "127.0.0.1", 0)
        await web.start(tasks)
        conn.send(web.port)
        period = 1.0 / rate
        k = 0
        nxt = time.perf_counter()
        while True:
            nxt += period
            delay = nxt - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            f = _sample_fix(k, tags)
            now = time.perf_counter_ns()
            m = location_message(f, f.tag, clock(now), now, receivers=6)
            if not mode["share"]:
                m.__class__ = Unshared
            hub.publish("location", f.tag, m)
            k += 1
            if k % 1000 == 0:
                svc.watch()

    asyncio.run(main())


def _client_process(url: str, n_fast: int, n_slow: int, encoding: str, seconds: float, epoch_off_ns: int,
                    conn: Any) -> None:
    """``n_fast`` ``xrloc_client`` clients (clock sync, typed fixes) and ``n_slow`` slow readers;
    sends back per client what it measured."""
    import websockets
    from xrloc_client import Client

    sub = ["xrloc.msgpack"] if encoding == "msgpack" else None

    def clock() -> float:
        return time.time_ns() / 1000.0 - CLIENT_SKEW_US

    def true_offset() -> float:
        # the server clock is perf_counter + epoch_off: read both clocks back to back
        a = clock()
        b = (time.perf_counter_ns() + epoch_off_ns) / 1000.0
        return b - a

    async def synced(out: dict) -> None:
        lat, off = [], []
        async with Client(url, encoding=encoding, clock=clock) as c:
            end = time.monotonic() + seconds
            nxt_sample = time.monotonic() + 0.1
            async for fix in c.locations():
                ns = time.perf_counter_ns()
                lat.append((ns, (ns + epoch_off_ns) / 1000.0 - fix.t_us))
                t = time.monotonic()
                if t >= nxt_sample and c.clock_offset_us is not None:
                    nxt_sample = t + 0.1
                    off.append((ns, c.clock_offset_us - true_offset(), c.clock_rtt_us))
                if t >= end:
                    break
        out.update(kind="fast", latency=lat, offset=off)

    async def slow(out: dict) -> None:
        got = 0
        async with websockets.connect(url, subprotocols=sub, max_size=None, compression=None) as ws:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                await ws.recv()
                got += 1
                await asyncio.sleep(SLOW_READ_S)
        out.update(kind="slow", frames=got)

    async def main() -> list[dict]:
        outs: list[dict] = [{} for _ in range(n_fast + n_slow)]
        jobs = [synced(outs[i]) for i in range(n_fast)]
        jobs += [slow(outs[n_fast + i]) for i in range(n_slow)]
        await asyncio.gather(*jobs)
        return outs

    conn.send(asyncio.run(main()))
    conn.close()


def _recorder_process(port: int, n: int, encoding: str, seconds: float, epoch_off_ns: int, conn: Any) -> None:
    """``n`` fast clients on plain sockets: during the run each only timestamps what ``recv`` returns;
    the WebSocket frames are parsed after it (websockets' sans-I/O protocol). So 14 clients x 1000
    fixes/s cost the machine a few percent of a core, not the server's two cores' worth of Python
    client code, and the latencies are the server's, not a saturated client's."""
    import selectors
    import socket

    from websockets.client import ClientProtocol
    from websockets.frames import Frame
    from websockets.uri import parse_uri
    from xrloc_client import decode_frame

    uri = parse_uri(f"ws://127.0.0.1:{port}/v1/stream")
    sel = selectors.DefaultSelector()
    clients = []
    for _ in range(n):
        proto = ClientProtocol(uri, subprotocols=["xrloc.msgpack"] if encoding == "msgpack" else None,
                               max_size=None)
        sock = socket.create_connection(("127.0.0.1", port))
        req = proto.connect()
        proto.send_request(req)
        sock.sendall(b"".join(proto.data_to_send()))
        chunks: list[tuple[int, bytes]] = []
        clients.append((sock, proto, chunks))
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ, chunks)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for key, _ in sel.select(0.2):
            try:
                data = key.fileobj.recv(1 << 20)
            except BlockingIOError:
                continue
            if data:
                key.data.append((time.perf_counter_ns(), data))
    out = []
    for sock, proto, chunks in clients:
        sel.unregister(sock)
        sock.close()
        lat = []
        for ns, data in chunks:
            proto.receive_data(data)
            for ev in proto.events_received():
                if isinstance(ev, Frame) and ev.opcode.name in ("TEXT", "BINARY"):
                    payload = ev.data.decode() if ev.opcode.name == "TEXT" else bytes(ev.data)
                    for m in decode_frame(payload):
                        if m["type"] == "location":
                            lat.append((ns, (ns + epoch_off_ns) / 1000.0 - m["t_us"]))
        out.append({"kind": "fast", "latency": lat, "offset": []})
    conn.send(out)
    conn.close()


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _pct(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


async def _phase(ctx: Any, port: int, pid: int, args: argparse.Namespace, *, clients: int, slow: int,
                 encoding: str, share: bool, epoch_off_ns: int, rate: float) -> dict[str, Any]:
    import httpx

    url = f"ws://127.0.0.1:{port}/v1/stream"
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5.0) as http:
        await http.post(f"/share/{int(share)}")
        fast = clients - slow
        procs, pipes = [], []
        seconds = args.duration + 2 * SETTLE_S
        jobs = [(_client_process, (url, 1, slow, encoding, seconds, epoch_off_ns))]  # the synced one + slow
        if fast > 1:
            jobs.append((_recorder_process, (port, fast - 1, encoding, seconds, epoch_off_ns)))
        for target, job_args in jobs:
            parent, child = ctx.Pipe(duplex=False)
            p = ctx.Process(target=target, args=(*job_args, child), daemon=True)
            p.start()
            child.close()
            procs.append(p)
            pipes.append(parent)
        await asyncio.sleep(SETTLE_S)
        rss0 = _rss_mb(pid)
        cpu0, t0, w0 = _cpu_s(pid), time.perf_counter_ns(), time.monotonic()
        mid: dict = {}
        await asyncio.sleep(args.duration / 2)
        mid = (await http.get("/status")).json()
        await asyncio.sleep(args.duration / 2)
        cpu1, t1, w1 = _cpu_s(pid), time.perf_counter_ns(), time.monotonic()
        rss1 = _rss_mb(pid)
        end = (await http.get("/status")).json()
        results = []
        for parent in pipes:
            results.extend(await asyncio.to_thread(parent.recv))
        for p in procs:
            await asyncio.to_thread(p.join, 10)
    wall = w1 - w0
    lat = [v for r in results if r.get("kind") == "fast" for (ns, v) in r["latency"] if t0 <= ns < t1]
    off = [abs(e) for r in results if r.get("kind") == "fast" for (ns, e, _) in r["offset"] if ns >= t0]
    rtt = [x for r in results if r.get("kind") == "fast" for (ns, _, x) in r["offset"] if ns >= t0]
    slow_conns = [c for c in mid["connections"] + end["connections"] if c["skipped"] > 0 and c["sent"] < 0.5 * c["skipped"]]
    cpu = cpu1 - cpu0
    fixes = rate * wall
    return {
        "clients": clients, "slow": slow, "encoding": encoding, "shared_encoding": share,
        "server_cpu_pct": round(100 * cpu / wall, 1), "server_cpu_ms_per_1000_fixes": round(1000 * cpu / fixes * 1000, 1),
        "fast_latency_us_p50": round(_pct(lat, 50), 1), "fast_latency_us_p99": round(_pct(lat, 99), 1),
        "fast_fixes_per_s_per_client": round(len(lat) / wall / max(clients - slow, 1), 1),
        "clock_error_us_p50": round(_pct(off, 50), 1), "clock_error_us_p99": round(_pct(off, 99), 1),
        "clock_rtt_us_p50": round(_pct(rtt, 50), 1),
        "server_rss_mb_start": round(rss0, 1), "server_rss_mb_end": round(rss1, 1),
        "slow_pending_max": max((c["pending"] for c in slow_conns), default=0),
        "slow_buffered_bytes_max": max((c["buffered_bytes"] for c in slow_conns), default=0),
        "slow_skipped": sum(c["skipped"] for c in end["connections"] if c["sent"] < 0.5 * c["skipped"]),
        "encodings_per_fix": round((end["encodings"] - mid["encodings"]) / max(end["published"] - mid["published"], 1), 2),
    }


async def _live(args: argparse.Namespace) -> dict[str, Any]:
    ctx = multiprocessing.get_context("spawn")
    epoch_off_ns = time.time_ns() - time.perf_counter_ns()
    parent, child = ctx.Pipe(duplex=False)
    server = ctx.Process(target=_server_process, args=(args.tags, args.rate, epoch_off_ns, child), daemon=True)
    server.start()
    child.close()
    try:
        port = await asyncio.wait_for(asyncio.to_thread(parent.recv), 60)
        await asyncio.sleep(0.5)
        cpu0, w0 = _cpu_s(server.pid), time.monotonic()
        await asyncio.sleep(min(2.0, args.duration))
        idle = 100 * (_cpu_s(server.pid) - cpu0) / (time.monotonic() - w0)
        kw = dict(epoch_off_ns=epoch_off_ns, rate=args.rate)
        phases = [
            await _phase(ctx, port, server.pid, args, clients=1, slow=0, encoding="json", share=True, **kw),
            await _phase(ctx, port, server.pid, args, clients=args.clients, slow=args.slow, encoding="json",
                         share=True, **kw),
            await _phase(ctx, port, server.pid, args, clients=args.clients, slow=args.slow, encoding="msgpack",
                         share=True, **kw),
            await _phase(ctx, port, server.pid, args, clients=args.clients, slow=args.slow, encoding="json",
                         share=False, **kw),
        ]
    finally:
        server.terminate()
        server.join(10)
    return {"publish_only_cpu_pct": round(idle, 1), "phases": phases}


def run(args: argparse.Namespace) -> int:
    from xrloc_core.errors import XrlocError

    if args.tags < 1 or not 0 < args.rate <= 20000 or args.clients < 1 or not 0 <= args.slow < args.clients:
        raise XrlocError("need --tags >= 1, 0 < --rate <= 20000, --clients >= 1 and 0 <= --slow < --clients")
    try:
        import xrloc_client  # noqa: F401
    except ModuleNotFoundError:
        raise XrlocError("xrloc bench stream needs the client package: pip install -e clients/python") from None
    enc = encode_costs(clients=args.clients)
    live = asyncio.run(_live(args))
    res = {"tags": args.tags, "rate": args.rate, "duration_s": args.duration, "encoding": enc, **live}
    one = live["phases"][0]
    many = live["phases"][1]
    res["fast_p99_16_vs_1"] = round(many["fast_latency_us_p99"] / one["fast_latency_us_p99"], 2)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    e = enc
    print(f"xrloc bench stream: {args.tags} tags, {args.rate:g} fixes/s, {args.duration:g} s per phase")
    print(f"  one fix: JSON {e['json_bytes_per_fix']} B, MessagePack {e['msgpack_bytes_per_fix']} B "
          f"({100 * e['msgpack_bytes_per_fix'] / e['json_bytes_per_fix']:.0f} %)")
    print(f"  encode, ms CPU per 1000 fixes: JSON {e['json_encode_ms_per_1000_fixes']}, MessagePack "
          f"{e['msgpack_encode_ms_per_1000_fixes']}; per-send fields per 1000 sends: JSON "
          f"{e['json_send_fields_ms_per_1000_sends']}, MessagePack {e['msgpack_send_fields_ms_per_1000_sends']}")
    print(f"  {e['clients']} clients, ms CPU per 1000 fixes: shared encoding {e['shared_json_ms_per_1000_fixes']}  "
          f"| baseline, each client encodes: orjson {e['per_client_orjson_ms_per_1000_fixes']}, "
          f"stdlib json {e['per_client_stdlib_json_ms_per_1000_fixes']}")
    print(f"  live server (publisher alone: {live['publish_only_cpu_pct']} % CPU):")
    cols = [("clients", "clients"), ("slow", "slow"), ("encoding", "enc"), ("shared_encoding", "shared"),
            ("server_cpu_pct", "cpu %"), ("server_cpu_ms_per_1000_fixes", "cpu ms/1k"),
            ("fast_latency_us_p50", "p50 us"), ("fast_latency_us_p99", "p99 us"),
            ("fast_fixes_per_s_per_client", "fix/s"), ("clock_error_us_p50", "clk err p50"),
            ("clock_error_us_p99", "clk err p99"), ("clock_rtt_us_p50", "rtt p50"),
            ("server_rss_mb_start", "rss MB 0"), ("server_rss_mb_end", "rss MB 1"),
            ("slow_pending_max", "slow pend"), ("slow_buffered_bytes_max", "slow buf B"),
            ("encodings_per_fix", "enc/fix")]
    rows = [[h for _, h in cols]] + [[str(p[k]) for k, _ in cols] for p in live["phases"]]
    w = [max(len(r[i]) for r in rows) for i in range(len(cols))]
    for r in rows:
        print("   " + "  ".join(f"{v:>{w[i]}}" for i, v in enumerate(r)))
    print(f"  fast clients' p99 with {args.clients} clients ({args.slow} slow) / with one: {res['fast_p99_16_vs_1']}")
    return 0
