"""Client of the xrloc location stream (``/v1/stream``, protocol ``xrloc/1``)::

    import asyncio
    from xrloc_client import Client

    async def main():
        async with Client("ws://127.0.0.1:8000/v1/stream", frame="unity") as c:
            async for fix in c.locations():
                print(fix.tag, fix.pos, fix.t_us, c.clock_offset_us)

    asyncio.run(main())

See README.md beside this package and docs/stream.md of xrloc for the protocol.
"""

from .client import Client, StreamError
from .clock import ClockSample, ClockSync
from .fix import Fix, decode_frame

__all__ = ["Client", "ClockSample", "ClockSync", "Fix", "StreamError", "decode_frame"]
__version__ = "0.1.0"
