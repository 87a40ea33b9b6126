"""Stream fan-out and subscriptions in the hub: a slow client loses intermediate fixes, never delays
anyone, never grows a queue; filters by tag, type and rate; tag events."""

import asyncio
import json
import time

from server.stream import (LOST_MIN_S, Client, StreamHub, Subscription, location_message, plain_message,
                           truth_message)
from xrloc_core.frames import frame_maps
from xrloc_core.measurement import Fix

MAPS = frame_maps()


def fix(tag: str, seq: int, state: str = "tracking") -> Fix:
    return Fix(tag, seq, seq * 0.01, 1.0 + seq * 1e-3, 2.0, 0.0, 0.1, 0.0, ((1e-4, 0.0), (0.0, 2e-4)), state)


class FakeConn:
    """A connection whose sends complete at once, or wait on ``gate`` (a client that does not read)."""

    def __init__(self, peer: str, gate: asyncio.Event | None = None) -> None:
        self.peer = peer
        self.gate = gate
        self.got: list = []
        self.aborted = False

    async def send(self, data):
        if self.gate is not None:
            await self.gate.wait()
        doc = json.loads(data)
        self.got.extend(doc if isinstance(doc, list) else [doc])

    def buffered(self) -> int:
        return 0

    def abort(self) -> None:
        self.aborted = True


def client(hub, peer, sub=Subscription(), gate=None, cid=[0]):
    cid[0] += 1
    return Client(cid[0], FakeConn(peer, gate), encoding="json", sub=sub, fmap=MAPS[sub.frame], hub=hub)


async def running(hub, *clients):
    for c in clients:
        hub.add(c)
    return [asyncio.create_task(c.run(hub.server_time_us)) for c in clients]


async def stop(tasks):
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def test_slow_client_gets_latest_values_and_never_blocks_the_fast_one():
    hub = StreamHub()
    gate = asyncio.Event()
    fast = client(hub, "fast")
    slow = client(hub, "slow", Subscription(types=frozenset({"location", "truth"})), gate=gate)
    tasks = await running(hub, fast, slow)
    try:
        for seq in range(300):
            for tag in ("a", "b", "c"):
                hub.publish("location", tag, location_message(fix(tag, seq), tag, 1_000_000 + seq, 0))
            hub.publish("truth", "a", truth_message("a", seq, (1.0, 2.0, 0.0)))
            await asyncio.sleep(0)  # one loop turn per tick: the fast sender keeps up
        await asyncio.sleep(0.01)
        flat = [m for m in fast.conn.got if m["type"] != "tag"]
        assert len(flat) == 900 and all(m["type"] == "location" for m in flat)  # no truth asked for
        assert [m["seq"] for m in flat if m["tag"] == "b"] == list(range(300))
        assert [m["frame"] for m in flat] == list(range(1, 901))  # the global fix counter
        # the slow client is stuck in its first send; what waits for it is one slot per (type, tag)
        assert slow.pending <= 4
        gate.set()
        await asyncio.sleep(0.01)
        last = {(m["type"], m["tag"]): m for m in slow.conn.got}
        assert last[("location", "b")]["seq"] == 299 and last[("truth", "a")]["t_us"] == 299
        assert len(slow.conn.got) < 20 and slow.skipped > 1000
        # one encoding per message per (frame, encoding), however many clients took it
        assert hub.encodings <= hub.published
    finally:
        await stop(tasks)
    hub.remove(slow)
    st = hub.status()
    assert st["skipped_for_slow_clients"] >= slow.skipped and len(hub) == 1 and st["sent"] >= 900


async def test_subscriptions_filter_tags_types_and_rate():
    hub = StreamHub()
    only_b = client(hub, "b", Subscription(tags=frozenset({"b"}), types=frozenset({"location"})))
    slow_rate = client(hub, "r", Subscription(types=frozenset({"location"}), max_rate_hz=20.0))
    status_only = client(hub, "s", Subscription(types=frozenset({"status"}), frame="unity"))
    tasks = await running(hub, only_b, slow_rate, status_only)
    try:
        t0 = time.monotonic()
        seq = 0
        while time.monotonic() - t0 < 0.5:
            for tag in ("a", "b"):
                hub.publish("location", tag, location_message(fix(tag, seq), tag, seq, 0))
            seq += 1
            await asyncio.sleep(0.005)
        hub.publish("status", "", plain_message({"type": "status", "n": 1}))
        await asyncio.sleep(0.02)
        elapsed = time.monotonic() - t0
    finally:
        await stop(tasks)
    assert {m["tag"] for m in only_b.conn.got} == {"b"} and len(only_b.conn.got) == seq
    per_tag = [sum(m["tag"] == t for m in slow_rate.conn.got) for t in ("a", "b")]
    assert all(abs(n - 20 * elapsed) <= 3 for n in per_tag), per_tag  # 20 Hz per tag, not the ~150 Hz published
    assert slow_rate.rate_limited > 100
    assert [m["type"] for m in status_only.conn.got] == ["status"]


async def test_tag_events_join_lost_found_and_left():
    hub = StreamHub()
    events = client(hub, "e", Subscription(types=frozenset({"tag"})))
    other = client(hub, "o", Subscription(tags=frozenset({"x"})))
    tasks = await running(hub, events, other)
    try:
        hub.publish("location", "a", location_message(fix("a", 1), "a", 1, 0))  # first fix: joined
        hub.publish("location", "a", location_message(fix("a", 2), "a", 2, 0))
        hub.publish("location", "a", location_message(fix("a", 3, "lost"), "a", 3, 0))  # the filter lost it
        hub.publish("location", "a", location_message(fix("a", 4), "a", 4, 0))
        hub.check_lost(time.monotonic() + LOST_MIN_S + 0.1)  # silent since
        hub.tag_event("renamed", "a", "left hand")
        hub.tag_event("left", "a")
        await asyncio.sleep(0.01)
    finally:
        await stop(tasks)
    got = [(m["event"], m["tag"]) for m in events.conn.got]
    assert got == [("joined", "a"), ("lost", "a"), ("found", "a"), ("lost", "a"), ("renamed", "a"), ("left", "a")]
    assert events.conn.got[4]["name"] == "left hand" and all(m["type"] == "tag" for m in events.conn.got)
    assert not [m for m in other.conn.got if m["type"] == "tag"]  # subscribed to another tag


async def test_event_fifo_is_bounded_and_a_stalled_send_is_found():
    hub = StreamHub()
    gate = asyncio.Event()
    stuck = client(hub, "stuck", gate=gate)
    tasks = await running(hub, stuck)
    try:
        for i in range(1000):
            hub.tag_event("renamed", f"t{i}", "x")
        await asyncio.sleep(0.01)
        assert stuck.pending <= 256 and stuck.events_dropped >= 1000 - 256 - 1
        assert hub.stalled(0.005) == [stuck]  # its first send has been blocked for >= 10 ms
    finally:
        gate.set()
        await stop(tasks)


async def test_a_subscription_by_a_waiting_tags_address_follows_it_when_it_is_identified():
    hub = StreamHub()
    sub = client(hub, "s", Subscription(tags=frozenset({"addr-3"}), types=frozenset({"location", "tag"})))
    tasks = await running(hub, sub)
    try:
        hub.publish("location", "addr-3", location_message(fix("addr-3", 1), "addr-3", 1, 0))
        await asyncio.sleep(0.01)
        hub.tag_event("identified", "70b3d59000000003", was="addr-3")
        hub.publish("location", "70b3d59000000003", location_message(fix("70b3d59000000003", 2), "70b3d59000000003", 2, 0))
        await asyncio.sleep(0.01)
    finally:
        await stop(tasks)
    got = [(m["type"], m.get("event"), m["tag"]) for m in sub.conn.got]
    assert got == [("tag", "joined", "addr-3"), ("location", None, "addr-3"),
                   ("tag", "identified", "70b3d59000000003"), ("location", None, "70b3d59000000003")]
    assert sub.conn.got[2]["was"] == "addr-3" and sub.tags == {"addr-3", "70b3d59000000003"}
