"""The benches' WebSocket clients, in processes of their own: a bench measures the daemon, not its
own clients' parsing, and the clients' receive times are not delayed by the emulator's work.

This is the one place the benches meet the stream: a client process (:func:`client_process`) runs
up to :data:`CLIENTS_PER_PROCESS` clients with ``websockets``, and the stream client package
(``xrloc_client``, clients/python) reads their frames; each client stamps every frame with
``time.perf_counter_ns()`` as it arrives (the monotonic clock every process on the host shares),
before it parses it. Reports go back over a pipe as :data:`Row` tuples of every
``location`` message: ``(receive ns, tag, seq, server latency us, t_us)``.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import sys
import time
from typing import Any

CLIENTS_PER_PROCESS = 4
"""Clients sharing one interpreter: enough to keep the process count low on a small host, few
enough that a frame waits behind at most three others' receives."""
CONNECT_TIMEOUT_S = 10.0

Row = tuple[int, str, int, int, int]


def _parse(now: int, frame: str | bytes, rows: list[Row]) -> None:
    from xrloc_client import decode_frame

    for m in decode_frame(frame):
        if m["type"] == "location":
            rows.append((now, m["tag"], m["seq"], m["latency_us"], m["t_us"]))


def client_process(url: str, n_clients: int, seconds: float, report_every_s: float, conn: Any) -> None:
    """Run ``n_clients`` clients for ``seconds``; every ``report_every_s`` (and at the end) send
    ``[rows of client 0, rows of client 1, ...]`` over ``conn``, then ``None`` when done."""
    import websockets

    async def one(rows: list, connected: asyncio.Event, end: float) -> None:
        # No keep-alive pings: a daemon stalled for seconds is what a bench wants to see, not a
        # closed connection. A connection that drops anyway is opened again (and counted).
        while time.monotonic() < end:
            try:
                async with websockets.connect(url, max_size=None, open_timeout=CONNECT_TIMEOUT_S,
                                              ping_interval=None) as ws:
                    await ws.recv()  # hello
                    connected.set()
                    while True:
                        left = end - time.monotonic()
                        if left <= 0:
                            return
                        try:
                            raw = await asyncio.wait_for(ws.recv(), min(left, 0.5))
                        except asyncio.TimeoutError:
                            continue
                        _parse(time.perf_counter_ns(), raw, rows)
            except (OSError, asyncio.TimeoutError, websockets.ConnectionClosed) as exc:
                if not connected.is_set() and time.monotonic() >= end:
                    raise
                reconnects.append(repr(exc))
                await asyncio.sleep(0.5)

    reconnects: list[str] = []

    async def main() -> None:
        end = time.monotonic() + seconds
        rows: list[list] = [[] for _ in range(n_clients)]
        events = [asyncio.Event() for _ in range(n_clients)]
        tasks = [asyncio.create_task(one(r, e, end)) for r, e in zip(rows, events)]
        await asyncio.wait_for(asyncio.gather(*(e.wait() for e in events)), CONNECT_TIMEOUT_S)
        conn.send("connected")
        while not all(t.done() for t in tasks):
            await asyncio.wait(tasks, timeout=report_every_s)
            batch = [r[:] for r in rows]
            for r in rows:
                r.clear()
            conn.send(batch)
        for t in tasks:
            t.result()

    try:
        asyncio.run(main())
    finally:
        if reconnects:
            print(f"stream clients: {len(reconnects)} connection(s) lost and opened again; first: {reconnects[0]}",
                  file=sys.stderr, flush=True)
        conn.send(None)
        conn.close()


class Clients:
    """``n`` stream clients of ``url`` for ``seconds``, in ``ceil(n / CLIENTS_PER_PROCESS)``
    processes. :meth:`start` returns once every client received its hello; :meth:`collect` takes
    the rows reported so far (one list per client); :meth:`join` waits for the end."""

    def __init__(self, url: str, n: int, seconds: float, *, report_every_s: float = 3600.0) -> None:
        ctx = multiprocessing.get_context("spawn")
        sizes = [min(CLIENTS_PER_PROCESS, n - k) for k in range(0, n, CLIENTS_PER_PROCESS)]
        self.n = n
        self._procs: list[tuple[Any, Any, int]] = []
        self._child_ends = []
        for size in sizes:
            parent, child = ctx.Pipe(duplex=False)
            p = ctx.Process(target=client_process, args=(url, size, seconds, report_every_s, child), daemon=True)
            self._procs.append((p, parent, size))
            self._child_ends.append(child)
        self._done = [False] * len(sizes)
        self.rows: list[list[Row]] = [[] for _ in range(n)]

    async def start(self) -> None:
        for p, _, _ in self._procs:
            p.start()
        for c in self._child_ends:
            c.close()
        for p, conn, _ in self._procs:
            ok = await asyncio.to_thread(conn.poll, CONNECT_TIMEOUT_S + 30.0)
            msg = conn.recv() if ok else None
            if msg != "connected":
                raise RuntimeError(f"stream client process {p.pid} did not connect")

    def collect(self) -> list[list[Row]]:
        """Rows reported since the last call, one list per client (what has arrived; never waits)."""
        out: list[list[Row]] = [[] for _ in range(self.n)]
        k0 = 0
        for i, (_, conn, size) in enumerate(self._procs):
            while not self._done[i] and conn.poll():
                msg = conn.recv()
                if msg is None:
                    self._done[i] = True
                    break
                for j, rows in enumerate(msg):
                    out[k0 + j] += rows
            k0 += size
        return out

    async def join(self, timeout_s: float = 30.0) -> list[list[Row]]:
        """Wait for every process to report its last rows and end; returns the rows not yet collected."""
        out: list[list[Row]] = [[] for _ in range(self.n)]
        t_end = time.monotonic() + timeout_s
        while not all(self._done) and time.monotonic() < t_end:
            for k, rows in enumerate(self.collect()):
                out[k] += rows
            if not all(self._done):
                await asyncio.sleep(0.05)
        for p, _, _ in self._procs:
            await asyncio.to_thread(p.join, 5.0)
            if p.is_alive():
                p.kill()
        return out
