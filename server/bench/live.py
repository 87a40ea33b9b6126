"""The live system the end-to-end benches run: the emulator in the bench's process, the daemon as an
``xrloc serve`` process of its own on the emulator's config, stream clients in theirs.

:class:`WriteRecorder` notes when the emulator's write of each report returned (``perf_counter_ns``,
the monotonic clock all processes of the host share), so a fix received by a client can be traced
back to the write of its blink's last report. :class:`LiveSystem` starts and stops the whole, asks
the daemon's ``/v1/status`` (standard library HTTP, in a thread) and reads its CPU time and memory
from ``/proc``. :func:`window` turns two status readings and the clients' rows into the figures
of one measured stretch: end-to-end latency, CPU per 1000 fixes by stage, loop lag, delivery.
"""

from __future__ import annotations

import asyncio
import collections
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from typing import Any

from xrloc_core.errors import XrlocError

START_TIMEOUT_S = 60.0
"""A cold numba cache compiles the filter kernels at daemon start: tens of seconds on a slow machine."""
WARMUP_MAX_S = 30.0
"""Joining (LoRa round trips), the first syncs and filter convergence take a few seconds."""
SETTLE_S = 1.0
"""Clients connect and the first burst of queued fixes drains before a measured window opens."""
WRAP_GUARD_NS = 1_000_000_000
"""A match older than 1 s is a previous lap of the 8-bit sequence, not this blink (fixes take ms)."""
BLINK_SPREAD_NS = 100_000_000
"""Reports of one blink are written within a few ms; the same (EUI, seq) again is 2.56 s later."""
WRITES_KEPT = 24
"""Writes remembered per (EUI, seq): four laps of the sequence byte of a tag heard by six receivers."""
CLK_TCK = os.sysconf("SC_CLK_TCK")
HTTP_TIMEOUT_S = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid``."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def proc_rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def quantiles(values: list[float], qs: tuple[float, ...] = (0.5, 0.99)) -> list[float]:
    import numpy as np

    if not values:
        return [float("nan")] * len(qs)
    return [float(v) for v in np.quantile(np.asarray(values, dtype=np.float64), qs)]


class WriteRecorder:
    """When the emulator's writes of each report returned: (EUI, seq mod 256) -> recent ns stamps.

    Reports carry only the tag's short address, which the MAC may reassign; the emulator's truth
    record of each blink (published before its reports leave) names the EUI behind an address. A
    report is stamped when the pty write of its tick's frames returned, so the time is the moment
    its bytes were in the kernel for the daemon to read.
    """

    def __init__(self, emu: Any) -> None:
        self.written: dict[tuple[str, int], collections.deque] = {}
        self._eui: dict[tuple[int, int], str] = {}
        self._queued: list[list[tuple[str, int]]] = [[] for _ in emu.receivers]
        emu.truth.add_callback(self._truth)
        original = emu._report

        def report(out: Any, now: float) -> None:
            before = emu.counters.reports
            original(out, now)
            r = out.report
            eui = self._eui.get((r.address, r.seq & 0xFF))
            if eui is not None and emu.counters.reports != before:  # queued for this tick's write
                self._queued[r.receiver].append((eui, r.seq & 0xFF))

        emu._report = report
        for i, port in enumerate(emu.receivers):
            port.write_frames = self._stamped(port.write_frames, self._queued[i])

    def _stamped(self, write_frames: Any, queued: list) -> Any:
        def write(frames: list[bytes]) -> int:
            n = write_frames(frames)
            now = time.perf_counter_ns()
            for key in queued:
                ws = self.written.get(key)
                if ws is None:
                    ws = self.written[key] = collections.deque(maxlen=WRITES_KEPT)
                ws.append(now)
            queued.clear()
            return n
        return write

    def _truth(self, t: Any) -> None:
        self._eui[(t.address, t.seq & 0xFF)] = f"{t.eui:016x}"

    def last_write_before(self, eui: str, seq: int, t_ns: int) -> int | None:
        """The last write of the blink's reports before ``t_ns`` (its last report), if recent."""
        best = None
        for w in self.written.get((eui, seq & 0xFF), ()):
            if w <= t_ns:
                best = w
            else:
                break
        if best is not None and t_ns - best > WRAP_GUARD_NS:
            return None  # an older lap of the sequence byte: this blink's reports never came
        return best

    def first_write(self, eui: str, seq: int, last_ns: int) -> int | None:
        """The first report write of the blink whose last write was ``last_ns``."""
        ws = list(self.written.get((eui, seq & 0xFF), ()))
        if last_ns not in ws:
            return None
        j = ws.index(last_ns)
        while j > 0 and last_ns - ws[j - 1] < BLINK_SPREAD_NS:
            j -= 1
        return ws[j]


class LiveSystem:
    """Emulator here, daemon in a process of its own. ``async with LiveSystem(...) as live:``."""

    def __init__(self, *, tags: int, rate_hz: float, seed: int = 1, dispatch: str = "inline",
                 python: str = sys.executable, daemon_cwd: str | None = None) -> None:
        self.daemon_cwd = daemon_cwd
        self.tags = tags
        self.rate_hz = rate_hz
        self.seed = seed
        self.dispatch = dispatch
        self.python = python
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.stream_url = f"ws://127.0.0.1:{self.port}/v1/stream"
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.proc: subprocess.Popen | None = None
        self.emu: Any = None
        self.recorder: WriteRecorder | None = None
        self._log = None
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        self.t_api = 0.0
        """``time.monotonic()`` when the daemon's API first answered."""

    async def __aenter__(self) -> "LiveSystem":
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    async def start(self) -> None:
        from xrloc_core.sim.scenario import Scenario

        from ..emulator import Emulator, EmulatorOptions

        self._tmp = tempfile.TemporaryDirectory(prefix="xrloc-bench-")
        run_dir = self._tmp.name
        self.emu = Emulator(EmulatorOptions(
            scenario=Scenario(n_tags=self.tags, rate_hz=self.rate_hz, trajectory="walk", seed=self.seed),
            run_dir=run_dir, truth_port=None, server_port=self.port, state_dir=os.path.join(run_dir, "state")))
        self.recorder = WriteRecorder(self.emu)
        await self.emu.start()
        self.log_path = os.path.join(run_dir, "daemon.log")
        self._log = open(self.log_path, "w", encoding="utf-8")  # a file, not a pipe: it never fills up
        self.proc = subprocess.Popen(
            [self.python, "-m", "server.cli", "serve", "--config", self.emu.config_path, "--dispatch", self.dispatch],
            stdout=subprocess.DEVNULL, stderr=self._log, cwd=self.daemon_cwd)
        t0 = time.monotonic()
        while True:
            if self.proc.poll() is not None:
                raise XrlocError(f"daemon exited: {self._log_tail()}")
            try:
                await self.status()
                self.t_api = time.monotonic()
                break
            except OSError:
                pass
            if time.monotonic() - t0 > START_TIMEOUT_S:
                raise XrlocError(f"daemon did not answer within {START_TIMEOUT_S:g} s: {self._log_tail()}")
            await asyncio.sleep(0.2)

    def _log_tail(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()[-2000:]

    async def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            try:
                await asyncio.to_thread(self.proc.wait, 15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                await asyncio.to_thread(self.proc.wait)
            self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.emu is not None:
            await self.emu.stop()
            self.emu = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def _get(self, path: str) -> dict[str, Any]:
        with self._opener.open(self.base + path, timeout=HTTP_TIMEOUT_S) as r:
            return json.loads(r.read())

    async def status(self) -> dict[str, Any]:
        return await asyncio.to_thread(self._get, "/v1/status")

    async def time_to_streaming(self, timeout_s: float = WARMUP_MAX_S) -> dict[str, Any]:
        """Onboarding as a client sees it: seconds from the API's first answer to each tag's first fix
        under its EUI-64 on the stream (the tags were switched on with the emulator, before the
        daemon started; they are localized under their report address meanwhile and join in a
        round). ``all_streaming_s`` is None when some tag did not stream within ``timeout_s``."""
        import websockets

        euis = {f"{t.eui:016x}" for t in self.emu.room.tags}
        first: dict[str, float] = {}
        try:
            async with websockets.connect(self.stream_url, max_size=None) as ws:
                while len(first) < len(euis) and time.monotonic() - self.t_api < timeout_s:
                    try:
                        doc = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                    except asyncio.TimeoutError:
                        continue
                    for m in doc if isinstance(doc, list) else [doc]:
                        if m.get("type") == "location" and m["tag"] in euis and m["tag"] not in first:
                            first[m["tag"]] = time.monotonic() - self.t_api
        except OSError:
            pass
        return {"all_streaming_s": round(max(first.values()), 3) if len(first) == len(euis) else None,
                "streaming_tags": len(first)}

    async def wait_tracking(self, timeout_s: float = WARMUP_MAX_S) -> float:
        """Until every tag's filter tracks (or ``timeout_s``); returns the seconds waited."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            st = await self.status()
            if st["pipeline"]["filter_states"].get("tracking", 0) >= self.tags:
                break
            await asyncio.sleep(0.5)
        return time.monotonic() - t0

    def daemon_cpu_s(self) -> float:
        return proc_cpu_s(self.proc.pid)

    def daemon_rss_mb(self) -> float:
        return proc_rss_mb(self.proc.pid)


class Reading:
    """One instant of a window's ends: the daemon's status, CPU seconds of the daemon and of this
    process (the emulator), and the clock."""

    def __init__(self, status: dict[str, Any], daemon_cpu_s: float, own_cpu_s: float) -> None:
        self.status = status
        self.daemon_cpu_s = daemon_cpu_s
        self.own_cpu_s = own_cpu_s
        self.wall_s = time.monotonic()
        self.perf_ns = time.perf_counter_ns()


async def reading(live: LiveSystem) -> Reading:
    st = await live.status()
    return Reading(st, live.daemon_cpu_s(), proc_cpu_s(os.getpid()))


class Matcher:
    """The clients' rows matched to the emulator's writes as they arrive (the recorder remembers a
    few seconds), kept as ``(receive ns, e2e us, outside the daemon us, first report hop us)``."""

    def __init__(self, recorder: WriteRecorder, n_clients: int) -> None:
        self.recorder = recorder
        self.matched: list[list[tuple[int, float, float, float]]] = [[] for _ in range(n_clients)]
        self.unmatched: list[list[int]] = [[] for _ in range(n_clients)]
        self._epoch_ns = time.time_ns() - time.perf_counter_ns()

    def add(self, rows: list[list[tuple]]) -> None:
        rec = self.recorder
        for k, client in enumerate(rows):
            out = self.matched[k]
            for recv_ns, tag, seq, server_us, t_us in client:
                w = rec.last_write_before(tag, seq, recv_ns)
                if w is None:
                    self.unmatched[k].append(recv_ns)
                    continue
                e2e = (recv_ns - w) / 1e3
                first = rec.first_write(tag, seq, w)
                # t_us is the server clock of the blink's first report read, from the same
                # monotonic clock: this is the pty hop of the first report
                hop = float("nan") if first is None else t_us - (first + self._epoch_ns) / 1e3
                out.append((recv_ns, e2e, e2e - server_us, hop))

    def take(self, t0_ns: int, t1_ns: int) -> tuple[list[list[tuple]], list[int]]:
        """The matched rows received in ``[t0_ns, t1_ns)`` per client and the unmatched count per
        client; everything received before ``t1_ns`` is forgotten."""
        got = [[r for r in rows if t0_ns <= r[0] < t1_ns] for rows in self.matched]
        lost = [sum(1 for t in ts if t0_ns <= t < t1_ns) for ts in self.unmatched]
        self.matched = [[r for r in rows if r[0] >= t1_ns] for rows in self.matched]
        self.unmatched = [[t for t in ts if t >= t1_ns] for ts in self.unmatched]
        return got, lost


async def collect_into(clients: Any, matcher: Matcher, period_s: float = 0.5) -> None:
    """Move the clients' rows into ``matcher`` until cancelled (a task beside the measurement)."""
    while True:
        matcher.add(clients.collect())
        await asyncio.sleep(period_s)


def window(live: LiveSystem, a: Reading, b: Reading, matcher: Matcher) -> dict[str, Any]:
    """The figures of the stretch between readings ``a`` and ``b``, with the clients' matched rows."""
    wall = b.wall_s - a.wall_s
    pa, pb = a.status["pipeline"], b.status["pipeline"]
    fixes = pb["fixes_total"] - pa["fixes_total"]
    got, lost = matcher.take(a.perf_ns, b.perf_ns)
    lat = [r[1] for rows in got for r in rows]
    outside = [r[2] for rows in got for r in rows]
    first_hop = [r[3] for rows in got for r in rows if r[3] == r[3]]
    received = [len(rows) + n for rows, n in zip(got, lost)]
    p50, p99 = quantiles(lat)
    o50, o99 = quantiles(outside)
    h50, h99 = quantiles(first_hop)
    from ..metrics import histogram_quantile

    nan = float("nan")
    ha, hb = a.status["event_loop_lag_ms"].get("histogram"), b.status["event_loop_lag_ms"].get("histogram")
    # (a daemon of an older version, compared with --daemon-cwd, has neither histogram nor stages)
    lag99 = histogram_quantile(hb["le"], ha["cumulative"], hb["cumulative"], 0.99) if ha and hb \
        else b.status["event_loop_lag_ms"]["p99"]
    sa, sb = pa.get("stage_ms", {}), pb.get("stage_ms", {})
    cpu_ms = (b.daemon_cpu_s - a.daemon_cpu_s) * 1e3
    per_k = {k: (sb[k] - sa[k]) / fixes * 1000.0 if fixes else nan for k in sb}
    per_k["other"] = cpu_ms / fixes * 1000.0 - sum(per_k.values()) if fixes and per_k else nan
    per_k["total"] = cpu_ms / fixes * 1000.0 if fixes else nan
    hub_a, hub_b = a.status["stream"], b.status["stream"]
    return {
        "seconds": round(wall, 2), "clients": len(got),
        "e2e_latency_us_p50": round(p50, 1), "e2e_latency_us_p99": round(p99, 1),
        "server_latency_us_p50": pb["read_to_publish_us_p50"], "server_latency_us_p99": pb["read_to_publish_us_p99"],
        "outside_daemon_us_p50": round(o50, 1), "outside_daemon_us_p99": round(o99, 1),
        "first_report_pty_us_p50": round(h50, 1), "first_report_pty_us_p99": round(h99, 1),
        "loop_lag_ms_p99": round(lag99, 2),
        "daemon_cpu_pct": round(100.0 * cpu_ms * 1e-3 / wall, 1),
        "emulator_cpu_pct": round(100.0 * (b.own_cpu_s - a.own_cpu_s) / wall, 1),
        "daemon_rss_mb": round(live.daemon_rss_mb(), 1),
        "fixes_per_s": round(fixes / wall, 1),
        "received_per_client_per_s": round(sum(received) / max(len(received), 1) / wall, 1),
        "delivered_pct_min": round(100.0 * min(received) / fixes, 2) if fixes and received else float("nan"),
        "skipped_for_slow_clients": hub_b["skipped_for_slow_clients"] - hub_a["skipped_for_slow_clients"],
        "dropped_busy": pb["dropped_busy"] - pa["dropped_busy"],
        "matched": len(lat), "unmatched": sum(lost),
        "cpu_ms_per_1000_fixes": {k: round(v, 1) for k, v in per_k.items()},
    }
