"""A small Python client of the xrloc location stream (``/v1/stream``, WebSocket).

Use it as a library::

    async for msg in stream("ws://127.0.0.1:8000/v1/stream"):
        if msg["type"] == "location":
            print(msg["tag"], msg["pos"])

or from the shell, one JSON line per message::

    python clients/python/xrloc_client.py ws://127.0.0.1:8000/v1/stream --types location

It needs only the ``websockets`` package. The server may batch several messages of one tick into a
JSON list; :func:`stream` flattens them. On a lost connection it reconnects with capped exponential
back-off and yields the new ``hello`` first, so a consumer can re-read the array and tag list.
Unknown message types and fields are passed through untouched: newer servers may add them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
from typing import Any, AsyncIterator, Iterable

import websockets

RECONNECT_BASE_S = 0.25
"""First retry delay: short enough that a daemon restart costs well under a second of data."""
RECONNECT_MAX_S = 10.0
"""Cap of the back-off, so a client left running finds the server within seconds of its return."""


def messages(frame: str | bytes) -> list[dict[str, Any]]:
    """The messages in one WebSocket frame (a JSON object or a JSON list of them)."""
    doc = json.loads(frame)
    items = doc if isinstance(doc, list) else [doc]
    return [m for m in items if isinstance(m, dict) and "type" in m]


async def stream(url: str, *, types: Iterable[str] | None = None, reconnect: bool = True,
                 open_timeout_s: float = 5.0) -> AsyncIterator[dict[str, Any]]:
    """Yield stream messages from ``url`` forever (or until the server closes, if not ``reconnect``)."""
    wanted = None if types is None else {"hello", *types}
    failures = 0
    while True:
        try:
            async with websockets.connect(url, open_timeout=open_timeout_s, max_size=2 ** 22) as ws:
                failures = 0
                async for frame in ws:
                    for m in messages(frame):
                        if wanted is None or m["type"] in wanted:
                            yield m
        except (OSError, asyncio.TimeoutError, websockets.ConnectionClosed, websockets.InvalidHandshake):
            if not reconnect:
                raise
        else:
            if not reconnect:
                return
        failures += 1
        delay = min(RECONNECT_BASE_S * 2 ** (failures - 1), RECONNECT_MAX_S)
        await asyncio.sleep(delay * random.uniform(0.8, 1.2))


async def _main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description="print the xrloc location stream as JSON lines")
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8000/v1/stream")
    p.add_argument("--types", nargs="*", help="message types to print besides hello (default: all)")
    p.add_argument("--count", type=int, default=0, help="stop after this many messages (0: never)")
    args = p.parse_args(argv)
    n = 0
    async for m in stream(args.url, types=args.types):
        print(json.dumps(m, separators=(",", ":")), flush=True)
        n += 1
        if args.count and n >= args.count:
            break
    return 0


if __name__ == "__main__":
    try:
        sys.exit(asyncio.run(_main(sys.argv[1:])))
    except KeyboardInterrupt:
        sys.exit(130)
