"""Onboarding in seconds, end to end: ``xrloc demo --tags 10`` (emulator, daemon and MAC in one process,
real ptys, a real WebSocket). From the moment the API answers, every tag streams under its EUI-64
within seconds; before that it is localized under its report address, and its track goes on under
its EUI-64 without a jump and without a second tag.

The tags blink at 25 Hz rather than the demo's 100: onboarding does not depend on the rate (one join
round polls the ten addresses the receivers hear within a few blinks), but emulating and localizing
1000 blinks/s in one process needs most of a core, which a shared test machine may not give; the
figure at 100 Hz is ``xrloc bench e2e``'s (docs/mac.md)."""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import time

import websockets

from server import demo

ALL_STREAMING_PASS_S = 5.0
"""The target is 3 s (docs/mac.md: about 1 s measured); 5 s is the pass line on a loaded machine."""


async def test_ten_tags_stream_under_their_eui_within_seconds_of_the_api_answering(tmp_path):
    args = argparse.Namespace(tags=10, rate=25.0, host="127.0.0.1", port=0, seed=2, trajectory="walk",
                              state_dir=str(tmp_path / "state"), dispatch=None, realistic=False,
                              reports="compact", min_id=0, framing="plain")
    ready: asyncio.Future = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    run = asyncio.create_task(demo.demo(args, on_ready=lambda d, emu: ready.set_result((d, emu)), stop=stop))
    try:
        d, emu = await asyncio.wait_for(asyncio.shield(ready), 90)
        t0 = time.monotonic()  # the API answers from now on
        euis = {f"{eui:016x}" for eui in emu.tags}
        first: dict[str, float] = {}
        last_fix: dict[str, list[float]] = {}
        renamed: dict[str, str] = {}
        jumps: list[float] = []
        async with websockets.connect(d.url.replace("http", "ws") + "v1/stream", max_size=None) as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            while len(first) < len(euis) and time.monotonic() - t0 < 15.0:
                doc = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                for m in doc if isinstance(doc, list) else [doc]:
                    if m["type"] == "tag" and m["event"] == "identified":
                        assert m["was"] not in renamed and m["tag"] in euis, m
                        renamed[m["was"]] = m["tag"]
                    elif m["type"] == "location":
                        tag = m["tag"]
                        if tag in euis and tag not in first:
                            first[tag] = time.monotonic() - t0
                            was = next((w for w, e in renamed.items() if e == tag), None)
                            if was in last_fix and m["state"] == "tracking":
                                jumps.append(math.dist(last_fix[was], m["pos"][:2]))
                        last_fix[tag] = m["pos"][:2]
            # no tag streams under two names at once: every provisional name was handed over
            await asyncio.sleep(0.3)
            provisional = [t for t in d.pipeline.tags if t.startswith("addr-")]
        assert set(first) == euis, (sorted(first), d.mac.status()["onboarding"])
        assert max(first.values()) < ALL_STREAMING_PASS_S, first
        assert provisional == [] and set(d.pipeline.tags) == euis
        # they were localized while they waited, and the same track went on (a walk moves a few cm
        # between two blinks at 25 Hz; a fresh filter would start anywhere in the room)
        assert len(renamed) >= 5 and set(renamed.values()) <= euis
        assert jumps and max(jumps) < 0.15, jumps
        st = d.mac.status()
        assert st["join_rounds"] >= 1 and st["counters"]["joins_accepted"] == 10
    finally:
        stop.set()
        await asyncio.wait_for(run, 30)
