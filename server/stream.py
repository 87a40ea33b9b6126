"""The location stream behind ``/v1/stream``: message shapes and the per-client fan-out.

Messages are JSON text frames, each an object with a ``type`` (or a JSON list of such objects when
several fixes are ready at once)::

    {"type": "hello", "protocol": 1, "version": "0.1.0", "server_time_us": 1765650000123456,
     "array": {...}, "room": {...}, "tags": [{"id": ..., "name": ..., "slot": ...}, ...],
     "truth": false, "features": ["location", "truth", "status"]}
    {"type": "location", "tag": "70b3d5…", "seq": 17, "t_us": 1765650000120000,
     "pos": [x, y, z], "vel": [vx, vy], "cov": [[xx, xy], [xy, yy]], "state": "tracking",
     "p_static": 0.97, "latency_us": 412}
    {"type": "truth", "tag": "70b3d5…", "t_us": ..., "pos": [x, y, z]}     (demo, ?truth=1)
    {"type": "status", ...}                                                   (about once a second)

``p_static`` is the filter's probability that the tag is standing still. ``t_us`` is the blink's
time on the server clock (microseconds since the Unix epoch, taken when its
first report was read); ``latency_us`` is measured at send time from the read of the blink's last
report byte. Every message has a ``type`` so that subscriptions, clock sync, engine frames and a
binary encoding can be negotiated later through new types and the ``features`` list.

Fan-out: each client owns a latest-value slot per (type, tag) and one sender task. Publishing
overwrites the slot and wakes the sender; a client slower than the fix rate therefore skips
intermediate fixes of a tag and never delays anyone else, and memory per client is bounded by the
number of tags.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Coroutine

from xrloc_core.measurement import Fix

from .tasks import TaskSet

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 1
MAX_BATCH = 256
"""Most fixes sent in one JSON list frame; bounds a frame at about 60 kB."""


def _r(v: float, nd: int = 5) -> float:
    # 10 um / 1e-10 m^2 is far below the filter's precision; short numbers keep frames small
    return round(float(v), nd)


@dataclass(frozen=True)
class Pending:
    """A message ready for the wire except for ``latency_us``.

    ``body`` is the JSON object text without its closing brace; ``read_ns`` the
    ``time.perf_counter_ns()`` of the last report byte, or 0 for messages without latency.
    """

    body: str
    read_ns: int

    def render(self, now_ns: int) -> str:
        if self.read_ns:
            return f'{self.body},"latency_us":{(now_ns - self.read_ns) // 1000}}}'
        return self.body + "}"


def location_message(fix: Fix, tag: str, t_us: int, read_ns: int) -> Pending:
    """A ``location`` message for ``fix`` (metres, m/s, m^2)."""
    c = fix.cov
    body = json.dumps({
        "type": "location", "tag": tag, "seq": int(fix.seq), "t_us": int(t_us),
        "pos": [_r(fix.x), _r(fix.y), _r(fix.z)], "vel": [_r(fix.vx, 4), _r(fix.vy, 4)],
        "cov": [[float(f"{c[0][0]:.4g}"), float(f"{c[0][1]:.4g}")],
                [float(f"{c[1][0]:.4g}"), float(f"{c[1][1]:.4g}")]],
        "state": fix.state, "p_static": round(float(fix.p_static), 3),
    }, separators=(",", ":"))
    return Pending(body[:-1], read_ns)


def truth_message(tag: str, t_us: int, pos: tuple[float, float, float]) -> Pending:
    body = json.dumps({"type": "truth", "tag": tag, "t_us": int(t_us),
                       "pos": [_r(pos[0]), _r(pos[1]), _r(pos[2])]}, separators=(",", ":"))
    return Pending(body[:-1], 0)


def plain_message(doc: dict[str, Any]) -> Pending:
    return Pending(json.dumps(doc, separators=(",", ":"))[:-1], 0)


class Client:
    """One subscriber: latest-value slots and the event that wakes its sender."""

    def __init__(self, send: Callable[[str], Awaitable[None]], *, truth: bool, peer: str) -> None:
        self._send = send
        self.truth = truth
        self.peer = peer
        self._slots: dict[tuple[str, str], Pending] = {}
        self._wake = asyncio.Event()
        self.sent = 0
        self.skipped = 0

    def offer(self, key: tuple[str, str], msg: Pending) -> None:
        if key in self._slots:
            self.skipped += 1
        self._slots[key] = msg
        self._wake.set()

    async def run(self) -> None:
        """Send until the connection fails or the task is cancelled."""
        while True:
            await self._wake.wait()
            self._wake.clear()
            if not self._slots:
                continue
            items = list(self._slots.values())[:MAX_BATCH]
            if len(items) == len(self._slots):
                self._slots.clear()
            else:
                for k in list(self._slots)[:MAX_BATCH]:
                    del self._slots[k]
                self._wake.set()
            now = time.perf_counter_ns()
            if len(items) == 1:
                text = items[0].render(now)
            else:
                text = "[" + ",".join(m.render(now) for m in items) + "]"
            await self._send(text)
            self.sent += len(items)


class StreamHub:
    """All connected clients; :meth:`publish` is called from the pipeline for every fix."""

    def __init__(self) -> None:
        self._clients: set[Client] = set()
        self.published = 0
        self.dropped_total = 0

    def __len__(self) -> int:
        return len(self._clients)

    def add(self, client: Client) -> None:
        self._clients.add(client)

    def remove(self, client: Client) -> None:
        if client in self._clients:
            self._clients.discard(client)
            self.dropped_total += client.skipped

    def publish(self, kind: str, tag: str, msg: Pending) -> None:
        self.published += 1
        key = (kind, tag)
        for c in self._clients:
            if kind == "truth" and not c.truth:
                continue
            c.offer(key, msg)

    @property
    def wants_truth(self) -> bool:
        return any(c.truth for c in self._clients)

    def status(self) -> dict[str, Any]:
        return {
            "clients": len(self._clients),
            "published": self.published,
            "skipped_for_slow_clients": self.dropped_total + sum(c.skipped for c in self._clients),
        }


class StreamService:
    """The stream as its endpoint serves it: the hello, the features on offer, and the life of each
    client (in the hub, with its sender and reader as named tasks of the daemon).

    ``hello()`` gives the server's part of the hello (version, clock, array, tags). ``features``
    lists what the stream carries; ``"truth"`` is added by the demo wiring, which feeds it.
    """

    def __init__(self, hub: StreamHub, tasks: TaskSet, hello: Callable[[], dict[str, Any]]) -> None:
        self.hub = hub
        self.tasks = tasks
        self._hello = hello
        self.features: list[str] = ["location", "status"]
        self._client_ids = 0

    def offers(self, feature: str) -> bool:
        return feature in self.features

    def hello_text(self, *, truth: bool) -> str:
        """The first message to a client; ``truth``: the client gets ground truth messages."""
        doc = {"type": "hello", "protocol": PROTOCOL_VERSION, **self._hello(), "truth": truth,
               "features": [f for f in self.features if f != "truth" or truth]}
        return plain_message(doc).render(0)

    async def serve(self, client: Client, sender: Coroutine[Any, Any, Any],
                    receiver: Coroutine[Any, Any, Any]) -> None:
        """Run one connected client until its ``sender`` (which runs ``client.run()``) or its
        ``receiver`` (which reads what the client sends) ends; then take it out of the hub."""
        self.hub.add(client)
        self._client_ids += 1
        cid = self._client_ids
        send = self.tasks.spawn(f"ws{cid}:send", sender)
        recv = self.tasks.spawn(f"ws{cid}:recv", receiver)
        try:
            await asyncio.wait({send, recv}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self.hub.remove(client)
            for t in (send, recv):
                t.cancel()
            await asyncio.gather(send, recv, return_exceptions=True)
