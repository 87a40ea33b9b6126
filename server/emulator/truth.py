"""Ground truth of the emulated room, for whoever asks.

In process (``xrloc demo``, tests): :meth:`TruthHub.subscribe` returns an async iterator of
:class:`~xrloc_core.sim.engine.BlinkTruth`, and :meth:`TruthHub.add_callback` registers a plain
function. Another process: connect to the JSONL-over-TCP port (``127.0.0.1``, see ``emulator.json`` in
the run directory); every line is one blink's truth as JSON (docs/emulator.md). Slow consumers lose
records (counted) rather than slow the emulator down.
"""

from __future__ import annotations

import asyncio
import json
import logging
from typing import AsyncIterator, Callable

from xrloc_core.sim.engine import BlinkTruth

log = logging.getLogger(__name__)

SUBSCRIBER_QUEUE = 10_000
"""Records buffered per in-process subscriber: 10 s of 1000 blinks/s."""

TCP_CLIENT_BUFFER_B = 1 << 20
"""Bytes buffered per TCP client before its records are dropped (about 5 s of 1000 blinks/s)."""


class TruthHub:
    """Fans ground-truth records out to subscribers, callbacks and TCP clients."""

    def __init__(self) -> None:
        self._queues: list[asyncio.Queue] = []
        self._callbacks: list[Callable[[BlinkTruth], None]] = []
        self._writers: set[asyncio.StreamWriter] = set()
        self._server: asyncio.base_events.Server | None = None
        self.dropped = 0
        self.published = 0

    def add_callback(self, fn: Callable[[BlinkTruth], None]) -> None:
        self._callbacks.append(fn)

    async def subscribe(self, maxsize: int = SUBSCRIBER_QUEUE) -> AsyncIterator[BlinkTruth]:
        """Truth records from now on, until the hub closes."""
        q: asyncio.Queue = asyncio.Queue(maxsize)
        self._queues.append(q)
        try:
            while True:
                item = await q.get()
                if item is None:
                    return
                yield item
        finally:
            self._queues.remove(q)

    def publish(self, truth: BlinkTruth) -> None:
        self.published += 1
        for fn in self._callbacks:
            try:
                fn(truth)
            except Exception:
                log.exception("ground-truth callback failed")
        for q in self._queues:
            try:
                q.put_nowait(truth)
            except asyncio.QueueFull:
                self.dropped += 1
        if self._writers:
            line = (json.dumps(truth.to_json(), separators=(",", ":")) + "\n").encode("utf-8")
            for w in list(self._writers):
                if w.transport.get_write_buffer_size() > TCP_CLIENT_BUFFER_B:
                    self.dropped += 1
                    continue
                w.write(line)

    async def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Start the JSONL-over-TCP endpoint; returns the port it listens on."""
        self._server = await asyncio.start_server(self._client, host, port)
        return self._server.sockets[0].getsockname()[1]

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        try:
            await reader.read()  # clients only listen; EOF or an error ends the session
        except (ConnectionError, OSError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()

    async def close(self) -> None:
        for q in self._queues:
            try:
                q.put_nowait(None)
            except asyncio.QueueFull:
                q.get_nowait()
                q.put_nowait(None)
        if self._server is not None:
            self._server.close()
            for w in list(self._writers):
                w.close()
            await self._server.wait_closed()
            self._server = None
