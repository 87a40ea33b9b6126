"""Publishing a module (or a hub) on an MQTT broker: hello, locations, status, events (docs/hub.md).

Topics under ``{prefix}/{module}/``:

    hello                    retained, QoS 1: the module descriptor (as the stream's hello: array,
                             room, frame, the module's pose in the site, zones), sent on every connect
    tags/{tag}/location      QoS 0: each fix, the stream's ``location`` message in the array frame
                             (the hub's: in the site frame), at most ``max_rate_hz`` per tag
    tags/{tag}/zone          retained, QoS 1: the tag's zone (first in config order), ``home`` when
                             tracked in no zone, ``not_home`` when lost or gone (Home Assistant's
                             device_tracker states)
    status                   retained, QoS 1, once a second: ``{"state": "online", ...}``; the
                             connection's last will (and a clean stop) set ``{"state": "offline"}``
    events                   QoS 1: the stream's ``tag`` (joined / lost / found / renamed / left)
                             and ``zone`` (enter / leave) messages

The publisher listens to the stream hub (:attr:`server.stream.StreamHub.listeners`). When nothing
waits and the socket takes it, a fix goes out at once from the publishing path (one JSON encoding,
shared with the stream's array-frame clients, and a non-blocking write: about 20 us); otherwise the
path only stores the message and wakes the publisher's task, which sends what waits. Its buffer is
bounded: the newest fix per tag (a fix that replaces one not yet
sent is a drop, counted) and a FIFO of :data:`EVENTS_MAX` events (the oldest dropped beyond that,
counted). While the broker is away fixes are dropped (counted: stale positions are worth nothing
after a reconnect) and events wait in the FIFO. When the socket is full (a slow broker or network)
the publisher hands Paho nothing more until it has drained; a socket stuck for
:data:`STUCK_S` ends the connection, and the supervisor reconnects with back-off.

Rate: with ``max_rate_hz`` a tag's fixes go out at most that often, and always the newest: a fix
that comes before the tag's next turn waits in the buffer (replaced by newer ones) and goes out on
its turn, so a tag's last position is never lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from typing import Any, Callable

import orjson

from xrloc_core.frames import FRAMES, FrameMap

from .mqtt import MqttClient, MqttLost, MqttSettings, Supervisor
from .stream_messages import Message, render
from .tasks import TaskSet

log = logging.getLogger(__name__)

EVENTS_MAX = 1024
"""Events waiting for the broker: a minute of a busy room's joins and zone changes during an outage."""
STATUS_PERIOD_S = 1.0
STUCK_S = 10.0
"""A socket that has not drained for this long means a broker that stopped reading: reconnect."""
GOODBYE_TIMEOUT_S = 1.0
"""A clean stop waits this long for the offline status to leave."""
HA_COMPONENT = "device_tracker"


def dumps(doc: Any) -> bytes:
    return orjson.dumps(doc)


class MqttPublisher:
    """A module's presence on the broker (module docstring).

    ``hello()`` and ``status()`` give the documents for those topics (the state and the
    publisher's own counters are added); ``server_time_us(perf_ns)`` is the server clock;
    ``zones_of(tag)`` the tag's current zones; ``tag_name(tag)`` its display name (Home Assistant).
    """

    def __init__(self, settings: MqttSettings, *, hello: Callable[[], dict[str, Any]],
                 status: Callable[[], dict[str, Any]], server_time_us: Callable[[int | None], int],
                 zones_of: Callable[[str], list[str]] = lambda tag: [],
                 tag_name: Callable[[str], str] = lambda tag: "", client_id: str | None = None,
                 seed: int | None = None, backoff_base_s: float | None = None) -> None:
        self.settings = settings
        self._hello = hello
        self._status = status
        self._time_us = server_time_us
        self.zones_of = zones_of
        self.tag_name = tag_name
        self.client_id = client_id or f"xrloc-{settings.module}"
        self.fmap = FrameMap(FRAMES["array"])
        """MQTT fixes are in the frame they were made in: the array frame (a hub's: the site frame)."""
        self._period = 1.0 / settings.max_rate_hz if settings.max_rate_hz > 0 else 0.0
        self._ready: dict[str, Message] = {}
        self._held: dict[str, Message] = {}
        self._due: dict[str, float] = {}
        self._events: deque[Message] = deque()
        self._wake = asyncio.Event()
        self._topics: dict[str, str] = {}
        self._zone_state: dict[str, str] = {}
        self._announced: set[str] = set()
        self._connected = False
        self._client_now: MqttClient | None = None
        """The connected client while a session runs (the fast path of :meth:`listen`)."""
        self._t_hello = settings.topic("hello")
        self._t_status = settings.topic("status")
        self._t_events = settings.topic("events")
        # counters (/v1/status "mqtt")
        self.offered = 0
        self.published = 0
        self.thinned = 0
        self.superseded = 0
        self.offline_dropped = 0
        self.events_published = 0
        self.events_dropped = 0
        self.status_published = 0
        self.stalls = 0
        self.direct = 0
        kw = {} if backoff_base_s is None else {"base_s": backoff_base_s}
        self.supervisor = Supervisor(f"mqtt {settings.module}", self._client, self._session, seed=seed, **kw)

    # -- the hub's listener (the publishing path: store and wake, nothing more) ----------------------

    def listen(self, kind: str, tag: str, msg: Message) -> None:
        if kind == "location":
            self.offered += 1
            if not self._connected:
                self.offline_dropped += 1
                return
            client = self._client_now
            if client is not None and not self._period and not self._ready and not self._events \
                    and tag in self._topics and not client.backlogged:
                # the fast path: nothing waits and the socket takes it, so the fix goes out now
                # (one encoding and a non-blocking write, ~20 us) rather than a loop turn later
                self._publish_fix(client, tag, msg)
                self.published += 1
                self.direct += 1
                return
            if tag in self._ready:
                self.superseded += 1
                self._ready[tag] = msg
                return
            if self._period and time.monotonic() < self._due.get(tag, 0.0):
                if tag in self._held:
                    self.thinned += 1
                self._held[tag] = msg
                return
            self._ready[tag] = msg
            self._wake.set()
        elif kind in ("tag", "zone"):
            if len(self._events) >= EVENTS_MAX:
                self._events.popleft()
                self.events_dropped += 1
            self._events.append(msg)
            self._wake.set()

    # -- lifecycle -----------------------------------------------------------------------------------

    def start(self, tasks: TaskSet) -> None:
        tasks.spawn("mqtt", self.supervisor.run())

    async def goodbye(self) -> None:
        """Before the daemon stops: ``offline`` on the status topic (a clean disconnect sends no last
        will), and a DISCONNECT. The supervisor's task is cancelled afterwards."""
        client = self.supervisor.client
        if client is None or not self._connected:
            return
        self._connected = False
        with contextlib.suppress(Exception):
            client.publish(self._t_status, dumps(self._status_doc("offline")), 1, True)
            client.flush()
            await asyncio.wait_for(client.drained(), GOODBYE_TIMEOUT_S)
        await client.disconnect()

    def _client(self) -> MqttClient:
        will = (self._t_status, dumps({"state": "offline"}), 1, True)
        return MqttClient(self.settings, self.client_id, will=will)

    async def _session(self, client: MqttClient) -> None:
        s = self.settings
        client.publish(self._t_hello, dumps(self._hello()), 1, True)
        self._publish_status(client)
        self._announced.clear()
        self._zone_state.clear()
        self._topics.clear()  # a restarted broker may have lost the retained zones: each tag again
        self._ready.clear()
        self._held.clear()
        self._connected = True
        self._client_now = client
        next_status = time.monotonic() + STATUS_PERIOD_S
        try:
            while True:
                now = time.monotonic()
                timeout = next_status - now
                if self._held:
                    timeout = min(timeout, min(self._due.get(t, 0.0) for t in self._held) - now)
                if not self._ready and not self._events and timeout > 0:
                    self._wake.clear()
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), timeout)
                now = time.monotonic()
                if client.backlogged:
                    self.stalls += 1
                    try:
                        await asyncio.wait_for(client.drained(), STUCK_S)
                    except asyncio.TimeoutError:
                        raise MqttLost(f"the broker took nothing for {STUCK_S:g} s") from None
                    if client.lost.done():
                        return
                    continue
                if now >= next_status:
                    self._publish_status(client)
                    next_status = max(next_status + STATUS_PERIOD_S, now)
                if self._held:
                    for tag in [t for t in self._held if self._due.get(t, 0.0) <= now]:
                        if tag not in self._ready:
                            self._ready[tag] = self._held.pop(tag)
                        else:
                            del self._held[tag]
                            self.thinned += 1
                self._send(client, now)
                if s.home_assistant and len(self._announced) < len(self._topics):
                    self._announce(client)
                client.flush()
        finally:
            self._connected = False
            self._client_now = None

    # -- sending ---------------------------------------------------------------------------------------

    def _send(self, client: MqttClient, now: float) -> None:
        ev = self._events
        while ev:
            msg = ev.popleft()
            enc, _ = msg.encoded(self.fmap, "json")
            now_ns = time.perf_counter_ns()
            client.publish(self._t_events, render([(enc, 0)], "json", now_ns, self._time_us(now_ns)), 1, False)
            self.events_published += 1
            self._zone_changed(client, msg)
        ready = self._ready
        if not ready:
            return
        period = self._period
        due = self._due
        topics = self._topics
        for tag, msg in ready.items():
            topic = topics.get(tag)
            if topic is None:
                topic = topics[tag] = self.settings.topic("tags", tag, "location")
                self._set_zone(client, tag, self._zone_of(tag))
            self._publish_fix(client, tag, msg)
            if period:
                d = due.get(tag, 0.0)
                due[tag] = d + period if now - d < period else now + period
        self.published += len(ready)
        ready.clear()

    def _publish_fix(self, client: MqttClient, tag: str, msg: Message) -> None:
        enc, _ = msg.encoded(self.fmap, "json")
        now_ns = time.perf_counter_ns()
        client.publish(self._topics[tag], render([(enc, msg.read_ns)], "json", now_ns, self._time_us(now_ns)), 0, False)

    def _publish_status(self, client: MqttClient) -> None:
        client.publish(self._t_status, dumps(self._status_doc("online")), 1, True)
        self.status_published += 1

    def _status_doc(self, state: str) -> dict[str, Any]:
        try:
            body = self._status()
        except Exception as exc:  # a status view must never stop the publisher
            body = {"error": str(exc)}
        return {"state": state, "module": self.settings.module, "t_us": self._time_us(None), **body,
                "mqtt": self.counters()}

    # -- zones and Home Assistant ----------------------------------------------------------------------

    def _zone_of(self, tag: str) -> str:
        zones = self.zones_of(tag)
        return zones[0] if zones else "home"

    def _zone_changed(self, client: MqttClient, msg: Message) -> None:
        tag = msg.tag
        if not tag:
            return
        doc = msg.doc(self.fmap)
        if msg.kind == "zone":
            self._set_zone(client, tag, self._zone_of(tag))
        elif doc.get("event") in ("lost", "left"):
            self._set_zone(client, tag, "not_home")
        elif doc.get("event") in ("found", "joined"):
            self._set_zone(client, tag, self._zone_of(tag))

    def _set_zone(self, client: MqttClient, tag: str, state: str) -> None:
        if self._zone_state.get(tag) != state:
            self._zone_state[tag] = state
            client.publish(self.settings.topic("tags", tag, "zone"), state, 1, True)

    def _announce(self, client: MqttClient) -> None:
        """Home Assistant discovery: each tag a ``device_tracker`` whose state is its zone."""
        s = self.settings
        for tag in list(self._topics):
            if tag in self._announced:
                continue
            self._announced.add(tag)
            node = f"xrloc_{s.module}".replace("-", "_")
            name = self.tag_name(tag) or f"xrloc tag {tag}"
            doc = {
                "name": None, "unique_id": f"{node}_{tag}", "object_id": f"xrloc_{tag}",
                "state_topic": s.topic("tags", tag, "zone"),
                "payload_home": "home", "payload_not_home": "not_home", "source_type": "router",
                "availability_topic": self._t_status, "availability_template": "{{ value_json.state }}",
                "payload_available": "online", "payload_not_available": "offline",
                "device": {"identifiers": [f"xrloc_{tag}"], "name": name, "manufacturer": "xrloc",
                           "model": "UWB tag", "via_device": node},
                "origin": {"name": "xrloc"},
            }
            client.publish(f"{s.discovery_prefix}/{HA_COMPONENT}/{node}/{tag}/config", dumps(doc), 1, True)

    # -- status ----------------------------------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        return {"published": self.published, "offered": self.offered, "thinned_max_rate": self.thinned,
                "dropped": {"superseded": self.superseded, "offline": self.offline_dropped,
                            "events": self.events_dropped},
                "events_published": self.events_published, "status_published": self.status_published,
                "stalls": self.stalls, "sent_at_once": self.direct, "pending": len(self._ready) + len(self._held) + len(self._events)}

    def status(self) -> dict[str, Any]:
        """``/v1/status`` ``mqtt``: the connection and the publishing counters."""
        s = self.settings
        return {"broker": f"{s.host}:{s.port}", "tls": s.tls, "module": s.module, "prefix": s.prefix,
                "max_rate_hz": s.max_rate_hz or None, "home_assistant": s.home_assistant,
                **self.supervisor.status(), **self.counters()}

