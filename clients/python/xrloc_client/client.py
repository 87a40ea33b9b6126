"""The stream client: one WebSocket to ``/v1/stream``, kept open with reconnects and back-off.

A background task reads the stream and keeps, per tag, the newest :class:`~xrloc_client.fix.Fix`
(:meth:`Client.latest`, :meth:`Client.predict`); a second one pings the server for clock sync.
:meth:`Client.locations` and :meth:`Client.messages` hand out what arrives through bounded queues
(the oldest item is dropped, and counted, when a consumer falls behind by more than ``queue_size``).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import random
import time
import urllib.parse
from typing import Any, AsyncIterator, Callable, Iterable

import websockets

from .clock import ClockSync
from .fix import Fix, Vec3, decode_frame

RECONNECT_BASE_S = 0.25
"""First retry delay: short enough that a daemon restart costs well under a second of data."""
RECONNECT_MAX_S = 10.0
"""Cap of the back-off, so a client left running finds the server within seconds of its return."""
BURST_PINGS = 5
"""Pings sent right after connecting, :data:`BURST_GAP_S` apart: a first offset within a few
round trips rather than after several ping intervals."""
BURST_GAP_S = 0.02
REPLY_TIMEOUT_S = 5.0
QUEUE_SIZE = 1024
SUBPROTOCOL_MSGPACK = "xrloc.msgpack"


class StreamError(Exception):
    """The server refused or closed the stream with an ``error`` message: ``code`` and text."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


def _default_clock() -> float:
    return time.time_ns() / 1000.0


class Client:
    """A client of the xrloc stream.

    ``url``: ``ws://host:port/v1/stream``; ``token`` when the server needs one; ``frame`` one of
    ``array``, ``unity``, ``godot``, ``webxr``, ``unreal``; ``tags`` ids or names (``None``: all);
    ``max_rate_hz`` per tag (``None``: every fix); ``types`` the message types wanted (``None``:
    the server's default). ``encoding="msgpack"`` asks for MessagePack frames (needs ``msgpack``).
    ``clock()`` is the client's clock in microseconds (default: Unix time); the offset estimate is
    the server clock minus this one.
    """

    def __init__(self, url: str = "ws://127.0.0.1:8000/v1/stream", token: str | None = None, frame: str = "array",
                 tags: Iterable[str] | None = None, max_rate_hz: float | None = None, *,
                 types: Iterable[str] | None = None, encoding: str = "json", reconnect: bool = True,
                 clock: Callable[[], float] | None = None, ping_interval_s: float = 1.0,
                 open_timeout_s: float = 10.0, queue_size: int = QUEUE_SIZE) -> None:
        if encoding not in ("json", "msgpack"):
            raise ValueError(f"encoding must be 'json' or 'msgpack', got {encoding!r}")
        self.url = url
        self.token = token
        self.frame = frame
        self.tags = None if tags is None else list(tags)
        self.max_rate_hz = max_rate_hz
        self.types = None if types is None else list(types)
        self.encoding = encoding
        self.reconnect = reconnect
        self.clock = clock or _default_clock
        self.ping_interval_s = ping_interval_s
        self.open_timeout_s = open_timeout_s
        self.queue_size = queue_size
        self.sync = ClockSync()
        self.hello: dict[str, Any] | None = None
        self.hello_received_us: float | None = None
        """When the hello arrived, on the client clock: ``hello["server_time_us"]`` minus it is a
        first, coarse offset (late by the hello's one-way trip)."""
        self.last_error: dict[str, Any] | None = None
        self.connections = 0
        self.received = 0
        self.dropped = 0
        self._latest: dict[str, Fix] = {}
        self._loc_queues: list[asyncio.Queue] = []
        self._msg_queues: list[asyncio.Queue] = []
        self._replies: dict[Any, asyncio.Future] = {}
        self._ids = itertools.count(1)
        self._ws: Any = None
        self._task: asyncio.Task | None = None
        self._hello_event = asyncio.Event()
        self._closed = False
        self._fatal: BaseException | None = None

    # -- lifecycle ---------------------------------------------------------------------------------

    async def __aenter__(self) -> "Client":
        await self.start()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    async def start(self) -> None:
        """Connect; returns once the server's hello arrived. Raises :class:`StreamError` when the
        server refuses, ``ConnectionError`` when it cannot be reached within ``open_timeout_s``."""
        self._task = asyncio.create_task(self._run(), name="xrloc-client")
        waiter = asyncio.ensure_future(self._hello_event.wait())
        try:
            await asyncio.wait({waiter, self._task}, timeout=self.open_timeout_s,
                               return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if self.hello is None:
            fatal = self._fatal
            await self.close()
            if fatal is not None:
                raise fatal
            raise ConnectionError(f"no hello from {self.url} within {self.open_timeout_s:g} s"
                                  + (f" ({self.last_error['code']}: {self.last_error['message']})"
                                     if self.last_error else ""))

    async def close(self) -> None:
        self._closed = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None
        for q in self._loc_queues + self._msg_queues:
            q.put_nowait(None)

    @property
    def connected(self) -> bool:
        return self._ws is not None

    # -- clock -------------------------------------------------------------------------------------

    @property
    def clock_offset_us(self) -> float | None:
        """Server clock minus client clock (us), ``None`` before the first pong."""
        return self.sync.offset_us

    @property
    def clock_rtt_us(self) -> float | None:
        """Round trip of the sample behind :attr:`clock_offset_us`: the offset is good to half of it."""
        return self.sync.rtt_us

    def server_time_us(self) -> float | None:
        """Now on the server clock, ``None`` before the first pong."""
        off = self.sync.offset_us
        return None if off is None else self.clock() + off

    # -- data --------------------------------------------------------------------------------------

    def latest(self, tag: str) -> Fix | None:
        return self._latest.get(tag)

    def tags_seen(self) -> list[str]:
        return sorted(self._latest)

    def predict(self, tag: str, t_us: float | None = None) -> Vec3 | None:
        """Where ``tag`` is at server time ``t_us`` (default: now): its latest fix extrapolated by
        its velocity, at most 100 ms. ``None`` for a tag without a fix."""
        fix = self._latest.get(tag)
        if fix is None:
            return None
        if t_us is None:
            t_us = self.server_time_us()
            if t_us is None:  # no clock sync yet: assume the fix is as old as its own latency
                t_us = fix.t_us + (self.clock() - fix.received_us) + (fix.latency_us or 0)
        return fix.predict(t_us)

    async def locations(self) -> AsyncIterator[Fix]:
        """Every fix from now on, across reconnects, until :meth:`close`."""
        async for item in self._drain(self._loc_queues):
            yield item

    async def messages(self) -> AsyncIterator[dict[str, Any]]:
        """Every message from now on (hello after each connect, location, tag, status, error, ...)."""
        async for item in self._drain(self._msg_queues):
            yield item

    async def _drain(self, queues: list[asyncio.Queue]) -> AsyncIterator[Any]:
        q: asyncio.Queue = asyncio.Queue()
        queues.append(q)
        try:
            while True:
                item = await q.get()
                if item is None:
                    return
                yield item
        finally:
            queues.remove(q)

    def _put(self, queues: list[asyncio.Queue], item: Any) -> None:
        for q in queues:
            if q.qsize() >= self.queue_size:
                q.get_nowait()
                self.dropped += 1
            q.put_nowait(item)

    # -- requests ----------------------------------------------------------------------------------

    async def subscribe(self, *, tags: Iterable[str] | None | Any = ..., types: Iterable[str] | None | Any = ...,
                        max_rate_hz: float | None | Any = ..., frame: str | Any = ...) -> dict[str, Any]:
        """Change the subscription (fields left out stay); returns the server's ``subscribed``
        reply. Kept for reconnects. Raises :class:`StreamError` when refused."""
        msg: dict[str, Any] = {"type": "subscribe"}
        if tags is not ...:
            msg["tags"] = None if tags is None else list(tags)
        if types is not ...:
            msg["types"] = None if types is None else list(types)
        if max_rate_hz is not ...:
            msg["max_rate_hz"] = max_rate_hz
        if frame is not ...:
            msg["frame"] = frame
        rep = await self.request(msg)
        if rep.get("type") == "error":
            raise StreamError(rep.get("code", "error"), rep.get("message", ""))
        self.tags, self.types, self.max_rate_hz, self.frame = rep["tags"], rep["types"], rep["max_rate_hz"], rep["frame"]
        return rep

    async def ping(self) -> dict[str, Any]:
        """One clock-sync round trip now; returns the pong."""
        return await self.request({"type": "ping", "client_time_us": self.clock()})

    async def request(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Send ``msg`` with a fresh ``id`` and wait for the reply that carries it."""
        ws = self._ws
        if ws is None:
            raise ConnectionError("not connected")
        rid = next(self._ids)
        fut = asyncio.get_running_loop().create_future()
        self._replies[rid] = fut
        try:
            await self._send(ws, {**msg, "id": rid})
            return await asyncio.wait_for(fut, REPLY_TIMEOUT_S)
        finally:
            self._replies.pop(rid, None)

    async def _send(self, ws: Any, msg: dict[str, Any]) -> None:
        if self.encoding == "msgpack":
            import msgpack

            await ws.send(msgpack.packb(msg))
        else:
            import json

            await ws.send(json.dumps(msg, separators=(",", ":")))

    # -- the connection ----------------------------------------------------------------------------

    def stream_url(self) -> str:
        """The URL with the subscription as query parameters (what a reconnect asks for)."""
        parts = urllib.parse.urlsplit(self.url)
        q = dict(urllib.parse.parse_qsl(parts.query))
        q["frame"] = self.frame
        if self.tags is not None:
            q["tags"] = ",".join(self.tags)
        if self.types is not None:
            q["types"] = ",".join(self.types)
        if self.max_rate_hz is not None:
            q["max_rate_hz"] = f"{self.max_rate_hz:g}"
        return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(q, safe=",")))

    async def _run(self) -> None:
        failures = 0
        while not self._closed:
            before = self.connections
            headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
            subprotocols = [SUBPROTOCOL_MSGPACK] if self.encoding == "msgpack" else None
            try:
                async with websockets.connect(self.stream_url(), open_timeout=self.open_timeout_s,
                                              max_size=2 ** 22, compression=None, additional_headers=headers,
                                              subprotocols=subprotocols) as ws:
                    pinger = asyncio.create_task(self._pinger(ws), name="xrloc-client-ping")
                    try:
                        async for frame in ws:
                            now = self.clock()
                            for m in decode_frame(frame):
                                self._dispatch(ws, m, now)
                    finally:
                        pinger.cancel()
                        with contextlib.suppress(asyncio.CancelledError, Exception):
                            await pinger
            except (OSError, asyncio.TimeoutError, websockets.ConnectionClosed, websockets.InvalidHandshake):
                pass
            finally:
                self._ws = None
                for fut in self._replies.values():
                    if not fut.done():
                        fut.set_exception(ConnectionError("stream closed"))
            if self.connections > before:  # this connection got as far as the hello: back-off starts over
                failures = 0
            if not self.reconnect or self._closed or (self.hello is None and self._fatal is not None):
                return
            failures += 1
            delay = min(RECONNECT_BASE_S * 2 ** (failures - 1), RECONNECT_MAX_S)
            await asyncio.sleep(delay * random.uniform(0.8, 1.2))

    def _dispatch(self, ws: Any, m: dict[str, Any], now: float) -> None:
        self.received += 1
        kind = m["type"]
        if kind == "location":
            try:
                fix = Fix.from_message(m, now)
            except (KeyError, TypeError, ValueError, IndexError):
                return
            self._latest[fix.tag] = fix
            self._put(self._loc_queues, fix)
        elif kind == "hello":
            if self.hello is not None and self.hello.get("server_time_us") and \
                    abs(m.get("server_time_us", 0) - self.clock() - (self.sync.offset_us or 0)) > 1e6:
                self.sync.reset()  # another server, or its clock stepped
            self.hello = m
            self.hello_received_us = now
            self._ws = ws
            self.connections += 1
            self._hello_event.set()
        elif kind == "pong":
            t0, t1, t2 = m.get("client_time_us"), m.get("server_receive_us"), m.get("server_send_us")
            if all(isinstance(t, (int, float)) for t in (t0, t1, t2)):
                self.sync.add(t0, t1, t2, now)
        elif kind == "error":
            self.last_error = m
            if self.hello is None and m.get("code") in ("unauthorized", "capacity", "unknown_frame", "unknown_type",
                                                        "bad_rate", "bad_subscription"):
                self._fatal = StreamError(m.get("code", "error"), m.get("message", ""))
        rid = m.get("id")
        if rid is not None and kind in ("pong", "subscribed", "error"):
            fut = self._replies.get(rid)
            if fut is not None and not fut.done():
                fut.set_result(m)
        self._put(self._msg_queues, m)

    async def _pinger(self, ws: Any) -> None:
        """Pings for clock sync: a short burst on connect, then one every ``ping_interval_s``."""
        while self._ws is not ws:
            await asyncio.sleep(0.005)
        for _ in range(BURST_PINGS):
            await self._send(ws, {"type": "ping", "id": f"sync{next(self._ids)}", "client_time_us": self.clock()})
            await asyncio.sleep(BURST_GAP_S)
        while True:
            await asyncio.sleep(self.ping_interval_s)
            await self._send(ws, {"type": "ping", "id": f"sync{next(self._ids)}", "client_time_us": self.clock()})
