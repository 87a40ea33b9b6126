"""xrloc_core: the pure half of xrloc (numpy + numba only, no I/O frameworks).

Geometry, the TDoA/PDoA measurement model, the per-tag particle filter, wire codecs and the room
simulation live here; the asyncio daemon in :mod:`server` only moves bytes and results around them.
"""

__version__ = "0.1.0"
