"""The location stream ``xrloc/1`` behind ``/v1/stream``: subscriptions, fan-out and the life of a
client (docs/stream.md has the protocol, with a transcript).

Fan-out: the pipeline publishes every fix to the :class:`StreamHub`, which offers it to each client
whose subscription wants it (type, tag, rate). A client owns a latest-value slot per (type, tag), a
short FIFO for tag events and one sender task. Publishing overwrites the slot and wakes the sender;
a client slower than the fix rate therefore skips intermediate fixes of a tag and never delays anyone
else, and what waits for it is bounded by the number of tags (plus the transport's small buffer,
docs/stream.md). A message encodes itself once per (frame, encoding) and every client that wants it
so shares the bytes (:mod:`server.stream_messages`).

Each connection (:meth:`StreamService.connect`): choose the encoding from the offered subprotocols,
accept, refuse when full (1013), read the subscription from the query (bad: an error and 1008),
check the stream token when one is required (``?token=``, ``Authorization: Bearer`` or a first
``auth`` message), send the hello, then run the sender and a reader of client messages (``ping``,
``subscribe``) until either ends. Client messages are limited in size and rate; a client that keeps
breaking the limits is closed with 1008. A send that does not complete within the send timeout
(a client that stopped reading) gets the connection aborted by the watchdog (:meth:`StreamService.watch`).
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import re
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, Protocol

from xrloc_core import __version__
from xrloc_core.frames import DEFAULT_FRAME, FRAMES, FrameMap, frame_maps

from .stream_messages import (PROTOCOL, SUBPROTOCOL_JSON, SUBPROTOCOL_MSGPACK, FixMessage, Message, PlainMessage,
                              decode_client, location_message, plain_message, render, reply, truth_message)
from .metrics import STAGE_SAMPLE_EVERY
from .tasks import TaskSet

__all__ = ["Client", "Connection", "StreamHub", "StreamService", "StreamSettings", "Subscription",
           "location_message", "plain_message", "truth_message"]

log = logging.getLogger(__name__)

TYPES = ("location", "tag", "zone", "status", "calibration", "truth")
"""Fan-out message types a client can subscribe to (replies - hello, pong, subscribed, error - always come)."""
DEFAULT_TYPES = frozenset(TYPES) - {"truth"}
TAGGED = frozenset({"location", "truth", "tag", "zone"})
"""Types a tag subscription filters."""
RATED = frozenset({"location", "truth"})
"""Types ``max_rate_hz`` thins."""
MAX_BATCH = 256
"""Most messages in one frame; bounds a frame at about 90 kB (a slow client catching up on many tags)."""
EVENTS_MAX = 256
"""Tag events waiting for one client; beyond that the oldest are dropped (counted)."""
MAX_MESSAGE_BYTES = 4096
"""A client message larger than this is refused: a subscribe to 200 tags by EUI is under 4 kB."""
MAX_MESSAGES_PER_S = 50.0
"""Client message rate (burst of as many): a ping per second and the odd subscribe need far less."""
STRIKES_MAX = 20
"""Broken limits (oversized, over rate) a client may pile up, one forgiven per second, before it is
closed with 1008: a client that misbehaves for a moment gets errors, one that keeps at it is dropped."""
AUTH_TIMEOUT_S = 5.0
"""Time for the first ``auth`` message when the stream needs a token and the URL carries none."""
DEFAULT_SEND_TIMEOUT_S = 5.0
"""A send blocked this long means a client that stopped reading: its connection is aborted."""
DEFAULT_MAX_CLIENTS = 64
"""Stream clients at once: a room of headsets, viewers and tools, far below what the loop can serve."""
MIN_RATE_HZ = 0.1
MAX_RATE_HZ = 1000.0
LOST_MIN_S = 0.5
"""A tag silent for this long (and for :data:`LOST_PERIODS` of its own fix interval) is ``lost``."""
LOST_PERIODS = 5.0
WATCH_PERIOD_S = 0.25
"""How often stalled sends and silent tags are looked for (adds to the send timeout at most this)."""
CLOSE_TIMEOUT_S = 1.0
"""A close frame to a client that does not read must not hold the handler."""
REPLY_SEND_TIMEOUT_S = 5.0

_EUI_RE = re.compile(r"^[0-9a-f]{16}$")
_ADDR_RE = re.compile(r"^addr-\d{1,3}$")


class Connection(Protocol):
    """What the stream needs of a WebSocket (the API layer adapts Starlette's)."""

    peer: str

    async def accept(self, subprotocol: str | None) -> None: ...
    async def send(self, data: str | bytes) -> None: ...
    async def receive(self) -> str | bytes | None:
        """The next client message (text or binary); ``None`` once the client is gone."""
    async def close(self, code: int, reason: str) -> None: ...
    def abort(self) -> None:
        """Drop the connection now, buffered data and all."""
    def buffered(self) -> int:
        """Bytes waiting in the server's transport buffer for this client."""


@dataclass(frozen=True)
class StreamSettings:
    """The stream's limits and identity checks (``[stream]`` and ``[server]`` of the config)."""

    send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S
    max_clients: int = DEFAULT_MAX_CLIENTS
    token: str = ""
    """The token a client must present; empty: the stream is open."""
    tag_z_sigma_m: float = 0.1


class SubscriptionError(Exception):
    """A subscription that cannot be granted; ``code`` for the ``error`` message."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class Subscription:
    """What a client wants: ``tags`` (ids; ``None``: all), ``types``, ``max_rate_hz`` per tag
    (``None``: every fix) and the coordinate ``frame``."""

    tags: frozenset[str] | None = None
    types: frozenset[str] = DEFAULT_TYPES
    max_rate_hz: float | None = None
    frame: str = DEFAULT_FRAME

    def as_dict(self) -> dict[str, Any]:
        return {"tags": None if self.tags is None else sorted(self.tags),
                "types": [t for t in TYPES if t in self.types], "max_rate_hz": self.max_rate_hz,
                "frame": self.frame}


def _as_list(value: Any, name: str) -> list[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return [v.strip() for v in value.split(",") if v.strip()]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return [v.strip() for v in value]
    raise SubscriptionError("bad_subscription", f"'{name}' must be a list of strings or null")


def parse_subscription(fields: Mapping[str, Any], current: Subscription, *, resolve: Callable[[str], tuple[str, bool] | None],
                       truth_offered: bool) -> tuple[Subscription, list[str]]:
    """``current`` with the ``fields`` given changed (a subscribe message or the query string);
    fields left out stay. Returns the subscription and the tags it names that are not known now.

    ``resolve(text) -> (id, known) | None`` maps a tag id (any EUI-64 spelling) or name to an id;
    an unknown id is kept (it streams once the tag appears), an unknown name is dropped."""
    tags = current.tags
    unknown: list[str] = []
    if "tags" in fields:
        names = _as_list(fields["tags"], "tags")
        if names is None or (isinstance(fields["tags"], str) and not names):
            tags = None
        else:
            if len(names) > 1024:
                raise SubscriptionError("bad_subscription", "at most 1024 tags in one subscription")
            ids = set()
            for n in names:
                r = resolve(n)
                if r is None:
                    unknown.append(n)
                    continue
                tid, known = r
                ids.add(tid)
                if not known:
                    unknown.append(n)
            tags = frozenset(ids)
    types = current.types
    if "types" in fields:
        wanted = _as_list(fields["types"], "types")
        if wanted is None:
            wanted = [t for t in TYPES if t in DEFAULT_TYPES or (t == "truth" and truth_offered)]
        bad = [t for t in wanted if t not in TYPES]
        if bad:
            raise SubscriptionError("unknown_type", f"unknown message type(s) {', '.join(map(repr, bad))}; "
                                                    f"the stream has {', '.join(TYPES)}")
        if "truth" in wanted and not truth_offered:
            raise SubscriptionError("unknown_type", "'truth' is only offered by xrloc demo")
        types = frozenset(wanted)
    rate = current.max_rate_hz
    if "max_rate_hz" in fields:
        v = fields["max_rate_hz"]
        if isinstance(v, str):
            if v.strip().lower() in ("", "null", "none"):
                v = None
            else:
                try:
                    v = float(v)
                except ValueError:
                    raise SubscriptionError("bad_rate", f"max_rate_hz must be a number, got {v!r}") from None
        if v is not None:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not MIN_RATE_HZ <= v <= MAX_RATE_HZ:
                raise SubscriptionError("bad_rate", f"max_rate_hz must be null or {MIN_RATE_HZ:g} to "
                                                    f"{MAX_RATE_HZ:g} Hz, got {v!r}")
            v = float(v)
        rate = v
    frame = current.frame
    if "frame" in fields:
        f = fields["frame"]
        if f is None:
            f = DEFAULT_FRAME
        if not isinstance(f, str) or f not in FRAMES:
            raise SubscriptionError("unknown_frame", f"unknown frame {f!r}; frames: {', '.join(FRAMES)}")
        frame = f
    return Subscription(tags, types, rate, frame), unknown


# -- clients and the hub ---------------------------------------------------------------------------

class Client:
    """One subscriber: its subscription, latest-value slots, event FIFO, counters and sender."""

    def __init__(self, cid: int, conn: Connection, *, encoding: str, sub: Subscription, fmap: FrameMap,
                 hub: "StreamHub") -> None:
        self.id = cid
        self.conn = conn
        self.peer = conn.peer
        self.encoding = encoding
        self.hub = hub
        self._slots: dict[tuple[str, str], Message] = {}
        self._events: deque[Message] = deque()
        self._wake = asyncio.Event()
        self.due: dict[str, float] = {}
        self.apply(sub, fmap)
        self.connected_s = time.time()
        self.sending_since_ns = 0
        self.replying_since_ns = 0
        self.tasks: list[asyncio.Task] = []
        # counters (/v1/status)
        self.sent = 0
        self.frames = 0
        self.bytes = 0
        self.skipped = 0
        self.rate_limited = 0
        self.events_dropped = 0
        self.received = 0
        self.errors = 0
        self.pings = 0
        self.strikes = 0.0
        self.stalled = False
        self._strike_t = time.monotonic()
        self._tokens = MAX_MESSAGES_PER_S
        self._tokens_t = time.monotonic()
        self._rate_error_t = -math.inf
        self.sends = 0
        self.send_sampled = 0
        self.send_cpu_ns = 0
        """The ``send`` stage (server.metrics.StageClock): sends, and the CPU of the sampled ones."""

    def apply(self, sub: Subscription, fmap: FrameMap) -> None:
        """Use ``sub`` from now on (what is pending is sent in its new frame)."""
        self.sub = sub
        self.types = sub.types
        self.tags = sub.tags
        self.period_s = None if sub.max_rate_hz is None else 1.0 / sub.max_rate_hz
        self.fmap = fmap
        self.due.clear()

    def offer(self, key: tuple[str, str], msg: Message) -> None:
        if key in self._slots:
            self.skipped += 1
        self._slots[key] = msg
        self._wake.set()

    def push_event(self, msg: Message) -> None:
        if len(self._events) >= EVENTS_MAX:
            self._events.popleft()
            self.events_dropped += 1
        self._events.append(msg)
        self._wake.set()

    @property
    def pending(self) -> int:
        return len(self._slots) + len(self._events)

    def _take(self) -> list[Message]:
        items: list[Message] = []
        ev = self._events
        while ev and len(items) < MAX_BATCH:
            items.append(ev.popleft())
        room = MAX_BATCH - len(items)
        slots = self._slots
        if len(slots) <= room:
            items.extend(slots.values())
            slots.clear()
        else:
            for k in list(slots)[:room]:
                items.append(slots.pop(k))
        return items

    async def run(self, server_time_us: Callable[[int], int]) -> None:
        """Send until the connection fails or the task is cancelled."""
        conn, hub = self.conn, self.hub
        while True:
            if not self._slots and not self._events:
                self._wake.clear()
                await self._wake.wait()
            items = self._take()
            if not items:
                continue
            self.sends += 1
            timed = self.sends % STAGE_SAMPLE_EVERY == 0
            c0 = time.thread_time_ns() if timed else 0
            fmap, encoding = self.fmap, self.encoding
            parts = []
            for m in items:
                enc, fresh = m.encoded(fmap, encoding)
                if fresh:
                    hub.encodings += 1
                parts.append((enc, m.read_ns))
            now = time.perf_counter_ns()
            data = render(parts, encoding, now, server_time_us(now))
            self.sending_since_ns = now
            await conn.send(data)
            self.sending_since_ns = 0
            if timed:
                self.send_sampled += 1
                self.send_cpu_ns += time.thread_time_ns() - c0
            self.sent += len(items)
            self.frames += 1
            self.bytes += len(data)

    async def send_reply(self, doc: dict[str, Any]) -> None:
        """A direct reply (pong, subscribed, error), beside the fan-out; watched like any send."""
        data = reply(doc, self.encoding)
        self.replying_since_ns = time.perf_counter_ns()
        await self.conn.send(data)
        self.replying_since_ns = 0
        self.bytes += len(data)
        self.frames += 1

    def admit(self) -> bool:
        """Take one message from the rate budget (a token bucket of one second's burst)."""
        now = time.monotonic()
        self._tokens = min(MAX_MESSAGES_PER_S, self._tokens + (now - self._tokens_t) * MAX_MESSAGES_PER_S)
        self._tokens_t = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def strike(self) -> bool:
        """Count a broken limit; ``True`` once the client has broken too many to stay."""
        now = time.monotonic()
        self.strikes = max(0.0, self.strikes - (now - self._strike_t)) + 1.0
        self._strike_t = now
        return self.strikes > STRIKES_MAX

    def status(self) -> dict[str, Any]:
        s = self.sub
        return {
            "id": self.id, "peer": self.peer, "encoding": self.encoding, "frame": s.frame,
            "tags": None if s.tags is None else len(s.tags), "types": sorted(s.types), "max_rate_hz": s.max_rate_hz,
            "connected_s": round(time.time() - self.connected_s, 1),
            "sent": self.sent, "frames": self.frames, "bytes": self.bytes, "skipped": self.skipped,
            "rate_limited": self.rate_limited, "events_dropped": self.events_dropped, "pending": self.pending,
            "buffered_bytes": self.conn.buffered(), "received": self.received, "errors": self.errors,
            "pings": self.pings,
        }


_TOTALS = ("sent", "frames", "bytes", "skipped", "rate_limited", "events_dropped", "received", "errors", "pings")


class _TagLive:
    __slots__ = ("last_s", "interval_s", "lost")

    def __init__(self, now: float) -> None:
        self.last_s = now
        self.interval_s = 0.0
        self.lost = False


class StreamHub:
    """All connected clients; :meth:`publish` is called from the pipeline for every fix.

    ``server_time_us(perf_ns)`` is the server clock (Unix microseconds) of a ``perf_counter_ns``
    reading; ``tag_name(tag)`` a tag's display name (for tag events).
    """

    def __init__(self, server_time_us: Callable[[int | None], int] | None = None, *,
                 tag_z_sigma_m: float = StreamSettings.tag_z_sigma_m) -> None:
        self._clients: set[Client] = set()
        self.server_time_us = server_time_us or (lambda ns=None: (time.time_ns() if ns is None else
                                                                  ns + _EPOCH_OFFSET_NS) // 1000)
        self.tag_name: Callable[[str], str] = lambda tag: ""
        self.z_var = float(tag_z_sigma_m) ** 2
        self.published = 0
        self.fix_frames = 0
        self.encodings = 0
        self.totals = dict.fromkeys(_TOTALS, 0)
        self.send_timeouts = 0
        self.refused: dict[str, int] = {}
        self.client_errors: dict[str, int] = {}
        self._live: dict[str, _TagLive] = {}
        self._sends_gone = (0, 0, 0)
        self.listeners: list[Callable[[str, str, Message], None]] = []
        """Told ``(kind, tag, message)`` of every fan-out message and event as it is published,
        clients or not (the MQTT publisher, the zone tracker): called on the publishing path, so a
        listener only takes note and returns (its own task does the work)."""

    def __len__(self) -> int:
        return len(self._clients)

    @property
    def clients(self) -> list[Client]:
        return list(self._clients)

    def add(self, client: Client) -> None:
        self._clients.add(client)

    def remove(self, client: Client) -> None:
        if client in self._clients:
            self._clients.discard(client)
            for k in _TOTALS:
                self.totals[k] += getattr(client, k)
            g = self._sends_gone
            self._sends_gone = (g[0] + client.sends, g[1] + client.send_sampled, g[2] + client.send_cpu_ns)

    def send_clock(self) -> tuple[int, int, int]:
        """Sends of all clients, connected and gone: (sends, sampled sends, their CPU ns)."""
        n, k, ns = self._sends_gone
        for c in self._clients:
            n, k, ns = n + c.sends, k + c.send_sampled, ns + c.send_cpu_ns
        return n, k, ns

    def publish(self, kind: str, tag: str, msg: Message) -> None:
        """Offer ``msg`` to every client that wants it (latest value per (kind, tag))."""
        self.published += 1
        if kind == "location":
            self.fix_frames += 1
            msg.frame = self.fix_frames  # type: ignore[attr-defined]
            msg.z_var = self.z_var  # type: ignore[attr-defined]
            self._fix_seen(tag, msg)  # type: ignore[arg-type]
        for fn in self.listeners:
            fn(kind, tag, msg)
        if not self._clients:
            return
        key = (kind, tag)
        tagged = kind in TAGGED and tag != ""
        now = time.monotonic() if kind in RATED else 0.0
        for c in self._clients:
            if kind not in c.types:
                continue
            if tagged and c.tags is not None and tag not in c.tags:
                continue
            p = c.period_s
            if p is not None and now:
                due = c.due.get(tag, 0.0)
                if now < due:
                    c.rate_limited += 1
                    continue
                c.due[tag] = due + p if now - due < p else now + p
            c.offer(key, msg)

    @property
    def wants_truth(self) -> bool:
        return any("truth" in c.types for c in self._clients)

    # -- tag events --------------------------------------------------------------------------------

    def tag_event(self, event: str, tag: str, name: str | None = None, was: str | None = None) -> None:
        """A ``tag`` message to every client that takes them: ``joined`` (its first fix since the
        daemon started or the tag left), ``lost`` (silent, or the filter lost it), ``found`` (a fix
        again), from the hub itself; ``left`` and ``renamed`` (a new display name) from the tag
        registry; ``identified`` from the pipeline, with ``was``: a tag localized under its report
        address before it joined the MAC goes on under its EUI-64, the same track."""
        if event == "left":
            self._live.pop(tag, None)
        doc = {"type": "tag", "event": event, "tag": tag,
               "name": self.tag_name(tag) if name is None else name, "t_us": self.server_time_us(None)}
        if was is not None:
            doc["was"] = was
            live = self._live.pop(was, None)
            if live is not None:
                self._live[tag] = live
            for c in self._clients:  # who asked for the tag by its old name keeps getting it
                if c.tags is not None and was in c.tags and tag not in c.tags:
                    c.apply(replace(c.sub, tags=c.tags | {tag}), c.fmap)
        self.event(plain_message(doc, tag), was)

    def event(self, msg: Message, was: str | None = None) -> None:
        """An event (``tag``, ``zone``) to every client that takes its type and tag (or the tag's
        former name ``was``), through their event FIFOs (never a latest-value slot: every event
        counts), and to the listeners."""
        kind, tag = msg.kind, msg.tag
        for fn in self.listeners:
            fn(kind, tag, msg)
        for c in self._clients:
            if kind in c.types and (not tag or c.tags is None or tag in c.tags or (was is not None and was in c.tags)):
                c.push_event(msg)

    def _fix_seen(self, tag: str, msg: FixMessage) -> None:
        now = time.monotonic()
        live = self._live.get(tag)
        if live is None:
            live = self._live[tag] = _TagLive(now)
            self.tag_event("joined", tag)
        else:
            dt = now - live.last_s
            live.interval_s = dt if live.interval_s == 0.0 else 0.9 * live.interval_s + 0.1 * dt
            live.last_s = now
        if msg.state == "lost":
            if not live.lost:
                live.lost = True
                self.tag_event("lost", tag)
        elif live.lost:
            live.lost = False
            self.tag_event("found", tag)

    def check_lost(self, now: float | None = None) -> None:
        """Announce ``lost`` for tags silent longer than :data:`LOST_PERIODS` fix intervals (at
        least :data:`LOST_MIN_S`)."""
        now = time.monotonic() if now is None else now
        for tag, live in list(self._live.items()):
            if not live.lost and now - live.last_s > max(LOST_MIN_S, LOST_PERIODS * live.interval_s):
                live.lost = True
                self.tag_event("lost", tag)

    # -- watch and status --------------------------------------------------------------------------

    def stalled(self, timeout_s: float, now_ns: int | None = None) -> list[Client]:
        """Clients whose current send has been blocked longer than ``timeout_s``."""
        now = time.perf_counter_ns() if now_ns is None else now_ns
        limit = int(timeout_s * 1e9)
        return [c for c in self._clients
                if (c.sending_since_ns and now - c.sending_since_ns > limit)
                or (c.replying_since_ns and now - c.replying_since_ns > limit)]

    def count_error(self, code: str) -> None:
        self.client_errors[code] = self.client_errors.get(code, 0) + 1

    def count_refused(self, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1

    def status(self) -> dict[str, Any]:
        clients = sorted(self._clients, key=lambda c: c.id)
        live = {k: v + sum(getattr(c, k) for c in clients) for k, v in self.totals.items()}
        return {
            "clients": len(clients),
            "published": self.published,
            "fix_frames": self.fix_frames,
            "encodings": self.encodings,
            "skipped_for_slow_clients": live["skipped"],
            "sent": live["sent"], "bytes": live["bytes"], "rate_limited": live["rate_limited"],
            "events_dropped": live["events_dropped"], "client_messages": live["received"],
            "send_timeouts": self.send_timeouts, "refused": dict(self.refused),
            "client_errors": dict(self.client_errors),
            "connections": [c.status() for c in clients],
        }


_EPOCH_OFFSET_NS = time.time_ns() - time.perf_counter_ns()


# -- the service -----------------------------------------------------------------------------------

class StreamService:
    """The stream as its endpoint serves it: hello, subscriptions, client messages, limits and the
    life of each client (in the hub, its sender and reader as named tasks of the daemon).

    ``hello()`` gives the server's part of the hello (version, array, tags); ``tags()`` the tag
    descriptors (``id``, ``name``). ``features`` lists what the stream carries; ``"truth"`` is
    added by the demo wiring, which feeds it.
    """

    def __init__(self, hub: StreamHub, tasks: TaskSet, hello: Callable[[], dict[str, Any]], *,
                 tags: Callable[[], list[dict[str, Any]]] = lambda: [],
                 settings: StreamSettings = StreamSettings(),
                 frames: Mapping[str, FrameMap] | None = None) -> None:
        self.hub = hub
        self.tasks = tasks
        self._hello = hello
        self._tags = tags
        self.settings = settings
        self.frames = dict(frames) if frames is not None else frame_maps()
        self.features: list[str] = ["location", "tag", "zone", "status", "calibration", "ping", "subscribe", "frames",
                                    "msgpack"]
        self._client_ids = 0

    def offers(self, feature: str) -> bool:
        return feature in self.features

    @property
    def clock_us(self) -> int:
        return self.hub.server_time_us(None)

    # -- tags --------------------------------------------------------------------------------------

    def resolve(self, text: str) -> tuple[str, bool] | None:
        """A tag id or name -> (id, known now); ``None`` for a name nobody has."""
        s = text.strip()
        low = s.lower()
        eui = low.replace(":", "").replace("-", "")
        tags = self._tags()
        ids = {t["id"] for t in tags}
        if _EUI_RE.match(eui):
            return eui, eui in ids
        if _ADDR_RE.match(low):
            return low, low in ids
        if low in ids:
            return low, True
        for t in tags:
            if t.get("name") and t["name"] == s:
                return t["id"], True
        return None

    # -- one connection ----------------------------------------------------------------------------

    async def connect(self, conn: Connection, *, query: Mapping[str, str], subprotocols: list[str],
                      authorization: str = "") -> None:
        """Serve one WebSocket from its handshake to its end (see the module docstring)."""
        if SUBPROTOCOL_MSGPACK in subprotocols:
            encoding, chosen = "msgpack", SUBPROTOCOL_MSGPACK
        else:
            encoding, chosen = "json", SUBPROTOCOL_JSON if SUBPROTOCOL_JSON in subprotocols else None
        await conn.accept(chosen)
        hub = self.hub
        if len(hub) >= self.settings.max_clients:
            hub.count_refused("capacity")
            await self._refuse(conn, encoding, 1013, "capacity",
                               f"the server serves at most {self.settings.max_clients} stream clients "
                               "([server] max_stream_clients); try again later")
            return
        truth_offered = self.offers("truth")
        fields: dict[str, Any] = {}
        warnings: list[dict[str, Any]] = []
        for k, v in query.items():
            if k in ("frame", "tags", "types", "max_rate_hz"):
                fields[k] = v
            elif k not in ("token", "truth"):
                warnings.append({"type": "error", "code": "unknown_parameter",
                                 "message": f"unknown query parameter {k!r} ignored "
                                            "(frame, tags, types, max_rate_hz, token, truth)"})
        base = Subscription()
        if query.get("truth") == "1" and truth_offered:
            base = Subscription(types=DEFAULT_TYPES | {"truth"})
        try:
            sub, unknown = parse_subscription(fields, base, resolve=self.resolve, truth_offered=truth_offered)
        except SubscriptionError as exc:
            hub.count_refused(exc.code)
            await self._refuse(conn, encoding, 1008, exc.code, str(exc))
            return
        if unknown:
            warnings.append(self._unknown_tags_error(unknown))
        if self.settings.token and not await self._authorised(conn, encoding, query, authorization):
            return
        self._client_ids += 1
        client = Client(self._client_ids, conn, encoding=encoding, sub=sub, fmap=self.frames[sub.frame], hub=hub)

        async def greet() -> None:
            await conn.send(reply(self.hello(client), encoding))
            for w in warnings:
                await client.send_reply(w)

        try:
            await asyncio.wait_for(greet(), REPLY_SEND_TIMEOUT_S)
        except Exception as exc:  # gone (or not reading) before the hello got out
            log.debug("stream client %s gone during hello: %r", conn.peer, exc)
            conn.abort()
            return
        await self._serve(client)

    def hello(self, client: Client) -> dict[str, Any]:
        """The first message to ``client``: protocol, clock, frame, tags, features, limits."""
        sub = client.sub
        base = self._hello()
        doc = {"type": "hello", "protocol": PROTOCOL, "version": base.get("version", __version__),
               "server_time_us": self.clock_us, "clock": {"epoch": "unix", "unit": "us"},
               "client_id": client.id, "encoding": client.encoding,
               "frame": self.frames[sub.frame].describe(), "frames": list(FRAMES),
               "subscription": sub.as_dict(), "types": list(TYPES if self.offers("truth") else TYPES[:-1]),
               "limits": {"max_message_bytes": MAX_MESSAGE_BYTES, "max_messages_per_s": MAX_MESSAGES_PER_S,
                          "send_timeout_s": self.settings.send_timeout_s, "max_batch": MAX_BATCH},
               "truth": "truth" in sub.types,
               "features": [f for f in self.features if f != "truth" or "truth" in sub.types]}
        for k, v in base.items():
            doc.setdefault(k, v)
        return doc

    async def _authorised(self, conn: Connection, encoding: str, query: Mapping[str, str], authorization: str) -> bool:
        token = self.settings.token.encode()
        given = query.get("token")
        if given is None:
            scheme, _, value = authorization.partition(" ")
            if scheme.lower() == "bearer" and value.strip():
                given = value.strip()
        if given is None:
            try:
                data = await asyncio.wait_for(conn.receive(), AUTH_TIMEOUT_S)
            except asyncio.TimeoutError:
                data = None
            try:
                msg = decode_client(data) if data is not None and len(data) <= MAX_MESSAGE_BYTES else None
            except ValueError:
                msg = None
            if isinstance(msg, dict) and msg.get("type") == "auth" and isinstance(msg.get("token"), str):
                given = msg["token"]
        if given is not None and hmac.compare_digest(given.encode(), token):
            return True
        self.hub.count_refused("unauthorized")
        await self._refuse(conn, encoding, 1008, "unauthorized",
                           "this stream needs the API token: ?token=..., 'Authorization: Bearer ...' or a first "
                           'message {"type": "auth", "token": "..."}')
        return False

    async def _refuse(self, conn: Connection, encoding: str, code: int, err: str, message: str) -> None:
        try:
            await asyncio.wait_for(conn.send(reply({"type": "error", "code": err, "message": message}, encoding)),
                                   CLOSE_TIMEOUT_S)
            await asyncio.wait_for(conn.close(code, message[:120]), CLOSE_TIMEOUT_S)
        except Exception as exc:
            log.debug("stream client %s gone while refused: %r", conn.peer, exc)
            conn.abort()

    async def _serve(self, client: Client) -> None:
        """Run ``client``'s sender and reader until either ends; then take it out of the hub."""
        hub = self.hub
        hub.add(client)
        cid = client.id
        send = self.tasks.spawn(f"ws{cid}:send", self._sender(client))
        recv = self.tasks.spawn(f"ws{cid}:recv", self._reader(client))
        client.tasks = [send, recv]
        try:
            await asyncio.wait({send, recv}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            hub.remove(client)
            for t in (send, recv):
                t.cancel()
            await asyncio.gather(send, recv, return_exceptions=True)

    async def _sender(self, client: Client) -> None:
        try:
            await client.run(self.hub.server_time_us)
        except Exception as exc:  # the connection went away: a normal end
            log.debug("stream client %s gone: %r", client.peer, exc)

    # -- client messages ---------------------------------------------------------------------------

    async def _error(self, client: Client, code: str, message: str, **extra: Any) -> None:
        client.errors += 1
        self.hub.count_error(code)
        await client.send_reply({"type": "error", "code": code, "message": message, **extra})

    def _unknown_tags_error(self, unknown: list[str]) -> dict[str, Any]:
        return {"type": "error", "code": "unknown_tag", "tags": unknown,
                "message": f"no tag {', '.join(map(repr, unknown[:8]))}{' ...' if len(unknown) > 8 else ''} "
                           "now: ids are kept and stream once the tag appears, names are dropped"}

    async def _reader(self, client: Client) -> None:
        conn = client.conn
        try:
            while True:
                data = await conn.receive()
                if data is None:
                    return
                recv_us = self.clock_us
                client.received += 1
                if not client.admit():
                    now = time.monotonic()
                    if now - client._rate_error_t >= 1.0:
                        client._rate_error_t = now
                        await self._error(client, "rate_limited",
                                          f"at most {MAX_MESSAGES_PER_S:g} messages per second; this one was ignored")
                    if client.strike():
                        return await self._close_violator(client, "message rate")
                    continue
                size = len(data) if isinstance(data, bytes) else len(data.encode())
                if size > MAX_MESSAGE_BYTES:
                    await self._error(client, "too_large", f"client messages are at most {MAX_MESSAGE_BYTES} "
                                                           f"bytes, this one had {size}")
                    if client.strike():
                        return await self._close_violator(client, "message size")
                    continue
                try:
                    msg = decode_client(data)
                except ValueError as exc:
                    await self._error(client, "bad_message", str(exc))
                    continue
                if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
                    await self._error(client, "bad_message", "a client message is an object with a 'type'")
                    continue
                await self._handle(client, msg, recv_us)
        except Exception as exc:
            log.debug("stream client %s reader ended: %r", client.peer, exc)

    async def _close_violator(self, client: Client, what: str) -> None:
        self.hub.count_refused("policy")
        await self._refuse(client.conn, client.encoding, 1008, "policy",
                           f"closed: {what} limits broken again and again")

    async def _handle(self, client: Client, msg: dict[str, Any], recv_us: int) -> None:
        kind = msg["type"]
        rid = msg.get("id")
        idf = {} if rid is None else {"id": rid}
        if kind == "ping":
            client.pings += 1
            t = msg.get("client_time_us")
            if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))):
                await self._error(client, "bad_message", "ping: client_time_us must be a number", **idf)
                return
            doc = {"type": "pong", **idf, "client_time_us": t, "server_receive_us": recv_us}
            doc["server_send_us"] = self.clock_us
            await client.send_reply(doc)
        elif kind == "subscribe":
            fields = {k: v for k, v in msg.items() if k in ("tags", "types", "max_rate_hz", "frame")}
            try:
                sub, unknown = parse_subscription(fields, client.sub, resolve=self.resolve,
                                                  truth_offered=self.offers("truth"))
            except SubscriptionError as exc:
                await self._error(client, exc.code, str(exc), **idf)
                return
            fmap = self.frames[sub.frame]
            client.apply(sub, fmap)
            await client.send_reply({"type": "subscribed", **idf, **sub.as_dict(), "unknown_tags": unknown,
                                     "frame_info": fmap.describe()})
            if unknown:
                await client.send_reply({**self._unknown_tags_error(unknown), **idf})
        elif kind == "auth":
            pass  # a client that always authenticates first: nothing to do once connected
        else:
            await self._error(client, "unknown_type", f"unknown message type {kind!r} (ping, subscribe, auth)", **idf)

    # -- periodic ----------------------------------------------------------------------------------

    def watch(self) -> None:
        """Abort clients whose send has stalled past the send timeout; announce silent tags as lost."""
        for c in self.hub.stalled(self.settings.send_timeout_s):
            if c.stalled:
                continue
            c.stalled = True
            self.hub.send_timeouts += 1
            log.info("stream client %s stopped reading (a send blocked %g s): dropped", c.peer,
                     self.settings.send_timeout_s)
            c.conn.abort()
            for t in c.tasks:
                t.cancel()
        self.hub.check_lost()
