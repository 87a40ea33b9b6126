"""Stream fan-out: a slow client loses intermediate fixes, never delays anyone, never grows a queue."""

import asyncio
import json

from server.stream import Client, StreamHub, location_message, truth_message
from xrloc_core.measurement import Fix


def fix(tag: str, seq: int) -> Fix:
    return Fix(tag, seq, seq * 0.01, 1.0 + seq * 1e-3, 2.0, 0.0, 0.1, 0.0, ((1e-4, 0.0), (0.0, 2e-4)), "tracking",
               0.0625)


async def test_slow_client_gets_latest_values_and_never_blocks_the_fast_one():
    hub = StreamHub()
    fast_got: list = []
    slow_got: list = []
    gate = asyncio.Event()

    async def fast_send(text):
        fast_got.append(json.loads(text))

    async def slow_send(text):
        await gate.wait()  # a client whose socket buffer is full
        slow_got.append(json.loads(text))

    fast, slow = Client(fast_send, truth=False, peer="fast"), Client(slow_send, truth=True, peer="slow")
    hub.add(fast)
    hub.add(slow)
    tasks = [asyncio.create_task(c.run()) for c in (fast, slow)]
    try:
        for seq in range(300):
            for tag in ("a", "b", "c"):
                hub.publish("location", tag, location_message(fix(tag, seq), tag, 1_000_000 + seq, 0))
            hub.publish("truth", "a", truth_message("a", seq, (1.0, 2.0, 0.0)))
            await asyncio.sleep(0)  # one loop turn per tick: the fast sender keeps up
        await asyncio.sleep(0.01)
        flat = [m for x in fast_got for m in (x if isinstance(x, list) else [x])]
        assert len(flat) == 900 and all(m["type"] == "location" for m in flat)  # no truth asked for
        assert [m["seq"] for m in flat if m["tag"] == "b"] == list(range(300))
        # the slow client is stuck in its first send; what waits for it is one slot per (type, tag)
        assert len(slow._slots) <= 4
        gate.set()
        await asyncio.sleep(0.01)
        flat = [m for x in slow_got for m in (x if isinstance(x, list) else [x])]
        last = {(m["type"], m["tag"]): m for m in flat}
        assert last[("location", "b")]["seq"] == 299 and last[("truth", "a")]["t_us"] == 299
        assert len(flat) < 20 and slow.skipped > 1000
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    hub.remove(slow)
    assert hub.status()["skipped_for_slow_clients"] >= slow.skipped and len(hub) == 1


def test_location_message_shape_and_latency():
    m = location_message(fix("t", 7), "t", 123, read_ns=1_000_000)
    doc = json.loads(m.render(now_ns=1_450_000))
    assert doc == {"type": "location", "tag": "t", "seq": 7, "t_us": 123, "pos": [1.007, 2.0, 0.0],
                   "vel": [0.1, 0.0], "cov": [[1e-4, 0.0], [0.0, 2e-4]], "state": "tracking", "p_static": 0.062,
                   "latency_us": 450}
