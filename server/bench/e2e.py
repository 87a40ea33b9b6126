"""``xrloc bench e2e``: end-to-end latency of the whole system on the emulator.

The emulator (in this process) plays ``--tags`` tags at ``--rate`` Hz onto seven ptys and records when
it wrote each blink's last report; the daemon runs as a separate ``xrloc serve`` process on the
emulator's config (so its CPU and memory are its own); ``--clients`` WebSocket clients (``websockets``)
receive the stream. A fix's end-to-end latency runs from the write of its blink's last report byte to
the pty to the client receiving the message (one monotonic clock, shared by the processes).

Printed beside it, from the same run: the same pipeline with the other filter dispatch (``inline`` vs
``pool``), and the raw pty latency (write a report frame, wake a reader on the other side, no
processing), the floor every serial-port design pays.

Onboarding: ``all_streaming_s`` is the time from the API's first answer to the first fix of the
last tag under its EUI-64 on the stream (the tags were switched on with the emulator, before the
daemon started: they are localized under their report address meanwhile and join in a round).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import socket
import subprocess
import sys
import tempfile
import time
from typing import Any

DEFAULT_TAGS = 10
DEFAULT_RATE_HZ = 100.0
DEFAULT_CLIENTS = 4
DEFAULT_DURATION_S = 10.0
WARMUP_S = 8.0
"""Joining (LoRa round trips), the first syncs and filter convergence take a few seconds."""
START_TIMEOUT_S = 60.0
"""A cold numba cache compiles the filter kernels at daemon start: tens of seconds on a slow machine."""
BLINK_SPREAD_NS = 100_000_000
"""Reports of one blink are written within a few ms; the same (EUI, seq) again is 2.56 s later."""
SETTLE_S = 1.0
"""Clients connect and the first burst of queued fixes drains before the measured window opens."""
WRAP_GUARD_NS = 1_000_000_000
"""A match older than 1 s is a previous lap of the 8-bit sequence, not this blink (fixes take ms)."""
TARGET_P50_US = 1000.0
TARGET_P99_US = 5000.0
TARGET_ALL_STREAMING_S = 3.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=DEFAULT_TAGS, help=f"emulated tags (default {DEFAULT_TAGS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help="blink rate per tag, Hz (default 100)")
    parser.add_argument("--clients", type=int, default=DEFAULT_CLIENTS, help="WebSocket clients (default 4)")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                        help="measured seconds per dispatch (default 10)")
    parser.add_argument("--dispatch", choices=("inline", "pool"), default="inline",
                        help="the dispatch reported in the JSON keys (the other one is the baseline)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="one JSON object instead of a table")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _quantiles(values_us: list[float]) -> tuple[float, float]:
    import numpy as np

    if not values_us:
        return float("nan"), float("nan")
    a = np.asarray(values_us)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


async def _raw_pty_us(n: int = 2000, rate_hz: float = 1000.0) -> tuple[float, float]:
    """Write 24-byte report frames into a pty at ``rate_hz``; latency until the reader's callback."""
    import tty

    from xrloc_core.wire.dw1000 import CompactReport
    from xrloc_core.wire.min import encode_frame

    loop = asyncio.get_running_loop()
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(slave, False)
    frame = encode_frame(0, CompactReport(1, 0, 0, 0, 100, 100).encode())
    lat: list[float] = []
    sent: list[int] = []

    def readable() -> None:
        now = time.perf_counter_ns()
        data = os.read(slave, 65536)
        for _ in range(len(data) // len(frame)):
            if sent:
                lat.append((now - sent.pop(0)) / 1e3)

    loop.add_reader(slave, readable)
    try:
        for k in range(n):
            sent.append(time.perf_counter_ns())
            os.write(master, frame)
            await asyncio.sleep(1.0 / rate_hz)
        await asyncio.sleep(0.05)
    finally:
        loop.remove_reader(slave)
        os.close(master)
        os.close(slave)
    return _quantiles(lat)


class _Recorder:
    """When the emulator wrote each report: (EUI, seq mod 256) -> perf_counter ns of every write.

    Reports carry only the tag's one-byte address, which the MAC may reassign; the emulator's truth
    record of each blink (published before its reports leave) names the EUI behind an address. The
    sequence byte wraps every 2.56 s at 100 Hz, so a fix is matched to the last write of its
    (EUI, seq) before the fix arrived, which is its blink's last report.
    """

    def __init__(self, emu: Any) -> None:
        self.written: dict[tuple[str, int], list[int]] = {}
        self._eui: dict[tuple[int, int], str] = {}
        emu.truth.add_callback(self._truth)
        original = emu._report

        def report(out: Any, now: float) -> None:
            original(out, now)
            r = out.report
            eui = self._eui.get((r.address, r.seq & 0xFF))
            if eui is not None:
                self.written.setdefault((eui, r.seq & 0xFF), []).append(time.perf_counter_ns())

        emu._report = report

    def _truth(self, t: Any) -> None:
        self._eui[(t.address, t.seq & 0xFF)] = f"{t.eui:016x}"

    def first_write(self, eui: str, seq: int, last_ns: int) -> int | None:
        """The first report write of the blink whose last write was ``last_ns``."""
        ws = self.written.get((eui, seq & 0xFF), ())
        i = ws.index(last_ns) if last_ns in ws else -1
        if i < 0:
            return None
        j = i
        while j > 0 and last_ns - ws[j - 1] < BLINK_SPREAD_NS:
            j -= 1
        return ws[j]

    def last_write_before(self, eui: str, seq: int, t_ns: int) -> int | None:
        best = None
        for w in self.written.get((eui, seq & 0xFF), ()):
            if w <= t_ns:
                best = w
            else:
                break
        if best is not None and t_ns - best > WRAP_GUARD_NS:
            return None  # an older lap of the sequence byte: this blink's reports never came
        return best


def _client_process(url: str, n_clients: int, seconds: float, conn: Any) -> None:
    """Runs in its own process, so that JSON parsing on the client side neither slows the emulator
    nor is slowed by it: ``n_clients`` WebSocket clients for ``seconds``; sends back, per client,
    ``(receive perf ns, tag, seq, server latency us, t_us)`` of every location message."""
    import websockets

    async def one(out: list) -> None:
        async with websockets.connect(url, max_size=None) as ws:
            await ws.recv()  # hello
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    text = await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    continue
                out.append((time.perf_counter_ns(), text))  # parsed after the run: keep the client quick

    async def main() -> list:
        outs: list[list] = [[] for _ in range(n_clients)]
        await asyncio.gather(*(one(o) for o in outs))
        return outs

    from xrloc_client import decode_frame

    parsed = []
    for out in asyncio.run(main()):
        rows = []
        for now, text in out:
            for m in decode_frame(text):
                if m["type"] == "location":
                    rows.append((now, m["tag"], m["seq"], m["latency_us"], m["t_us"]))
        parsed.append(rows)
    conn.send(parsed)
    conn.close()


async def _time_to_streaming(url: str, euis: set[str], t0: float, timeout_s: float) -> dict[str, Any]:
    """Seconds from ``t0`` (monotonic) to each tag's first fix under its EUI-64 on the stream."""
    import websockets

    first: dict[str, float] = {}
    try:
        async with websockets.connect(url, max_size=None) as ws:
            while len(first) < len(euis) and time.monotonic() - t0 < timeout_s:
                try:
                    doc = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except asyncio.TimeoutError:
                    continue
                for m in doc if isinstance(doc, list) else [doc]:
                    if m.get("type") == "location" and m["tag"] in euis and m["tag"] not in first:
                        first[m["tag"]] = time.monotonic() - t0
    except OSError:
        pass
    return {"all_streaming_s": round(max(first.values()), 3) if len(first) == len(euis) else None,
            "streaming_tags": len(first)}


async def _one(dispatch: str, args: argparse.Namespace) -> dict[str, Any]:
    import httpx

    from xrloc_core.errors import XrlocError
    from xrloc_core.sim.scenario import Scenario

    from ..emulator import Emulator, EmulatorOptions

    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="xrloc-bench-e2e-") as run_dir:
        emu = Emulator(EmulatorOptions(
            scenario=Scenario(n_tags=args.tags, rate_hz=args.rate, trajectory="walk", seed=args.seed),
            run_dir=run_dir, truth_port=None, server_port=port, state_dir=os.path.join(run_dir, "state")))
        rec = _Recorder(emu)
        await emu.start()
        log_path = os.path.join(run_dir, "daemon.log")
        log_file = open(log_path, "w", encoding="utf-8")  # a file, not a pipe: it never fills up
        proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "serve", "--config", emu.config_path, "--dispatch", dispatch],
            stdout=subprocess.DEVNULL, stderr=log_file)
        base = f"http://127.0.0.1:{port}"
        try:
            async with httpx.AsyncClient(base_url=base, timeout=2.0) as http:
                t0 = time.monotonic()
                while True:
                    if proc.poll() is not None:
                        with open(log_path, encoding="utf-8", errors="replace") as fh:
                            raise XrlocError(f"daemon exited: {fh.read()[-2000:]}")
                    try:
                        if (await http.get("/v1/status")).status_code == 200:
                            break
                    except httpx.TransportError:
                        pass
                    if time.monotonic() - t0 > START_TIMEOUT_S:
                        raise XrlocError(f"daemon did not answer within {START_TIMEOUT_S:g} s (see {log_path})")
                    await asyncio.sleep(0.05)
                t_api = time.monotonic()
                onboarding = await _time_to_streaming(f"ws://127.0.0.1:{port}/v1/stream",
                                                      {f"{t.eui:016x}" for t in emu.room.tags}, t_api, WARMUP_S)
                await asyncio.sleep(max(0.0, WARMUP_S - (time.monotonic() - t_api)))
                ctx = multiprocessing.get_context("spawn")
                parent, child = ctx.Pipe(duplex=False)
                clients = ctx.Process(target=_client_process, daemon=True,
                                      args=(f"ws://127.0.0.1:{port}/v1/stream", args.clients,
                                            args.duration + 2 * SETTLE_S, child))
                clients.start()
                child.close()
                await asyncio.sleep(SETTLE_S)
                cpu0, w0, t0_ns = _cpu_s(proc.pid), time.monotonic(), time.perf_counter_ns()
                await asyncio.sleep(args.duration)
                cpu1, w1, t1_ns = _cpu_s(proc.pid), time.monotonic(), time.perf_counter_ns()
                status = (await http.get("/v1/status")).json()
                rss = _rss_mb(proc.pid)
                got = await asyncio.to_thread(parent.recv)
                await asyncio.to_thread(clients.join, 10)
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log_file.close()
            await emu.stop()
    lat: list[float] = []
    outside: list[float] = []
    to_read: list[float] = []
    epoch_ns = time.time_ns() - time.perf_counter_ns()
    fixes = 0
    unmatched = 0
    for g in got:
        for recv_ns, tag, seq, server_us, t_us in g:
            if not t0_ns <= recv_ns < t1_ns:
                continue
            fixes += 1
            w = rec.last_write_before(tag, seq, recv_ns)
            if w is None:
                unmatched += 1
                continue
            lat.append((recv_ns - w) / 1e3)
            outside.append((recv_ns - w) / 1e3 - server_us)
            first = rec.first_write(tag, seq, w)
            if first is not None:
                # t_us is the server clock of the blink's first report read; both processes derive
                # it from the same monotonic clock, so this is the pty hop of the first report
                to_read.append(t_us - (first + epoch_ns) / 1e3)
    p50, p99 = _quantiles(lat)
    o50, o99 = _quantiles(outside)
    r50, r99 = _quantiles(to_read)
    wall = w1 - w0
    return {
        "dispatch": dispatch, "e2e_latency_us_p50": round(p50, 1), "e2e_latency_us_p99": round(p99, 1),
        "cpu_pct": round(100.0 * (cpu1 - cpu0) / wall, 1), "rss_mb": round(rss, 1),
        "fixes_per_s": round(fixes / wall / max(args.clients, 1), 1),
        "matched": len(lat), "unmatched": unmatched,
        "outside_daemon_us_p50": round(o50, 1), "outside_daemon_us_p99": round(o99, 1),
        "first_report_pty_us_p50": round(r50, 1), "first_report_pty_us_p99": round(r99, 1),
        "server_latency_us_p50": status["pipeline"]["read_to_publish_us_p50"],
        "server_latency_us_p99": status["pipeline"]["read_to_publish_us_p99"],
        "loop_lag_ms_p99": status["event_loop_lag_ms"]["p99"],
        "tags_tracking": status["pipeline"]["filter_states"].get("tracking", 0),
        **onboarding,
    }


async def _bench(args: argparse.Namespace) -> dict[str, Any]:
    other = "pool" if args.dispatch == "inline" else "inline"
    main = await _one(args.dispatch, args)
    alt = await _one(other, args)
    raw50, raw99 = await _raw_pty_us()
    out = {k: main[k] for k in ("e2e_latency_us_p50", "e2e_latency_us_p99", "cpu_pct", "rss_mb", "fixes_per_s",
                                "all_streaming_s")}
    out.update({
        "dispatch": args.dispatch, "tags": args.tags, "rate_hz": args.rate, "clients": args.clients,
        "duration_s": args.duration, "detail": main,
        "baseline": {f"{other}_dispatch": alt,
                     "raw_pty_latency_us_p50": round(raw50, 1), "raw_pty_latency_us_p99": round(raw99, 1)},
        "target": {"e2e_latency_us_p50": TARGET_P50_US, "e2e_latency_us_p99": TARGET_P99_US,
                   "all_streaming_s": TARGET_ALL_STREAMING_S},
    })
    return out


def run(args: argparse.Namespace) -> int:
    from xrloc_core.errors import XrlocError

    if args.tags < 1 or args.rate <= 0 or args.tags * args.rate > 1000:
        raise XrlocError(f"--tags x --rate must fit the MAC's 1000 blinks/s (got {args.tags} x {args.rate:g})")
    if args.clients < 1 or args.duration <= 0:
        raise XrlocError("--clients must be >= 1 and --duration > 0")
    res = asyncio.run(_bench(args))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    alt = next(iter(res["baseline"].values()))
    rows = [("", res["dispatch"] + " (reported)", alt["dispatch"] + " (baseline)")]
    for key, unit in (("e2e_latency_us_p50", "us"), ("e2e_latency_us_p99", "us"),
                      ("server_latency_us_p50", "us"), ("server_latency_us_p99", "us"),
                      ("outside_daemon_us_p50", "us"), ("outside_daemon_us_p99", "us"),
                      ("first_report_pty_us_p50", "us"), ("first_report_pty_us_p99", "us"),
                      ("loop_lag_ms_p99", "ms"), ("cpu_pct", "%"), ("rss_mb", "MB"), ("fixes_per_s", "/s"),
                      ("matched", ""), ("unmatched", ""), ("all_streaming_s", "s")):
        rows.append((f"{key} ({unit})" if unit else key, str(res["detail"][key]), str(alt[key])))
    print(f"xrloc bench e2e: {res['tags']} tags x {res['rate_hz']:g} Hz, {res['clients']} WebSocket clients, "
          f"{res['duration_s']:g} s per dispatch")
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        print(f"  {r[0]:<{w[0]}}  {r[1]:>{w[1]}}  {r[2]:>{w[2]}}")
    b = res["baseline"]
    print(f"  raw pty write->read, no processing: p50 {b['raw_pty_latency_us_p50']} us, "
          f"p99 {b['raw_pty_latency_us_p99']} us")
    print(f"  target: p50 <= {TARGET_P50_US:g} us, p99 <= {TARGET_P99_US:g} us; all tags streaming (first fix "
          f"under their EUI-64) within {TARGET_ALL_STREAMING_S:g} s of the API answering")
    return 0
