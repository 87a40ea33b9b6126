"""Clock sync with the server: NTP-style offset estimates from ping/pong round trips.

One round trip gives four times: ``t0`` the client sent the ping (client clock), ``t1`` the server
read it and ``t2`` the server sent the pong (server clock), ``t3`` the client read the pong (client
clock). Then ``rtt = (t3 - t0) - (t2 - t1)`` and ``offset = ((t1 - t0) + (t2 - t3)) / 2`` (server
clock minus client clock); the true offset is within ``rtt / 2`` of the estimate whatever the path
asymmetry. Of the recent samples, the one with the smallest round trip is the best bound (the
minimum filter of NTP and of Cristian's algorithm), so :class:`ClockSync` reports that one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

WINDOW = 16
"""Round trips kept: 16 s at one ping a second, short enough that crystal drift (tens of ppm, under
1 ms over the window) stays below a LAN's round trip."""


@dataclass(frozen=True)
class ClockSample:
    offset_us: float
    rtt_us: float
    client_us: float


class ClockSync:
    """The offset (server minus client, microseconds) from the best of the last :data:`WINDOW` samples."""

    def __init__(self, window: int = WINDOW) -> None:
        self._samples: deque[ClockSample] = deque(maxlen=window)
        self.count = 0

    def add(self, t0: float, t1: float, t2: float, t3: float) -> ClockSample:
        """Add one round trip (see the module docstring) and return its sample."""
        rtt = max(0.0, (t3 - t0) - (t2 - t1))
        s = ClockSample(((t1 - t0) + (t2 - t3)) / 2.0, rtt, t3)
        self._samples.append(s)
        self.count += 1
        return s

    @property
    def best(self) -> ClockSample | None:
        return min(self._samples, key=lambda s: s.rtt_us) if self._samples else None

    @property
    def offset_us(self) -> float | None:
        b = self.best
        return None if b is None else b.offset_us

    @property
    def rtt_us(self) -> float | None:
        b = self.best
        return None if b is None else b.rtt_us

    def reset(self) -> None:
        """Forget the samples (a new server, or a server restarted with another clock)."""
        self._samples.clear()
