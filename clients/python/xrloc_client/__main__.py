"""``xrloc-client URL``: print the stream as JSON lines (one message a line)."""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from .client import Client, StreamError


async def _main(args: argparse.Namespace) -> int:
    n = 0
    async with Client(args.url, token=args.token, frame=args.frame,
                      tags=args.tags.split(",") if args.tags else None, max_rate_hz=args.max_rate_hz,
                      types=args.types.split(",") if args.types else None,
                      encoding="msgpack" if args.msgpack else "json") as c:
        print(json.dumps(c.hello, separators=(",", ":")), flush=True)
        async for m in c.messages():
            print(json.dumps(m, separators=(",", ":")), flush=True)
            n += 1
            if args.count and n >= args.count:
                break
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="xrloc-client", description="print the xrloc location stream as JSON lines")
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8000/v1/stream")
    p.add_argument("--frame", default="array", help="array, unity, godot, webxr or unreal (default array)")
    p.add_argument("--tags", help="comma-separated tag ids or names (default: all)")
    p.add_argument("--types", help="comma-separated message types (default: the server's)")
    p.add_argument("--max-rate-hz", type=float, help="per-tag rate cap")
    p.add_argument("--token", help="stream token, when the server needs one")
    p.add_argument("--msgpack", action="store_true", help="MessagePack frames (needs msgpack)")
    p.add_argument("--count", type=int, default=0, help="stop after this many messages (0: never)")
    args = p.parse_args(argv)
    try:
        return asyncio.run(_main(args))
    except StreamError as exc:
        print(f"xrloc-client: {exc}", file=sys.stderr)
        return 2
    except (ConnectionError, OSError) as exc:
        print(f"xrloc-client: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
