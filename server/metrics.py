"""The daemon's own counters, gauges and latency summaries, as the hot path updates them.

Plain Python numbers, owned by the one event loop: an increment costs about 65 ns, against about
400 ns for a prometheus-client counter (whose lock guards against threads the loop does not have;
``timeit`` on the reference machine, docs/daemon.md), and the pipeline counts some 7000 times a
second. Counters also give rates per second over a sliding window
for /v1/status. :mod:`server.exposition` reads them at scrape time for ``/metrics``.
:class:`LoopLagMonitor` measures how late the event loop wakes a sleeping task.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np

RATE_WINDOW_S = 5.0
"""Window of the per-second rates in /v1/status: long enough to smooth 100 Hz bursts, short enough to
see a receiver drop within seconds."""
LATENCY_SAMPLES = 4096
"""Recent latency samples kept for quantiles (about 4 s of a 1000 fix/s system)."""
LOOP_LAG_PERIOD_S = 0.05
"""How often the loop-lag probe sleeps; 20 probes/s cost nothing and catch any blocking >1 ms."""


@dataclass
class Counter:
    """A monotonically increasing count with a sliding-window rate; ``clock()`` in seconds."""

    value: int = 0
    clock: Callable[[], float] = time.monotonic
    _marks: deque = field(default_factory=lambda: deque(maxlen=64))

    def __post_init__(self) -> None:
        self._marks.append((self.clock(), self.value))  # the first read has a baseline too

    def inc(self, n: int = 1) -> None:
        self.value += n

    def rate(self, now_s: float | None = None) -> float:
        """Events per second over the last :data:`RATE_WINDOW_S`, or since the last read before it
        when reads are further apart (sampled lazily, at each read)."""
        now = self.clock() if now_s is None else now_s
        marks = self._marks
        marks.append((now, self.value))
        # keep the newest mark at least a window old: a slow poller gets the rate over its own gap
        while len(marks) > 1 and now - marks[1][0] >= RATE_WINDOW_S:
            marks.popleft()
        t0, v0 = marks[0]
        if now - t0 < 0.2:  # too young a window gives a meaningless rate
            return 0.0
        return (self.value - v0) / (now - t0)


class Summary:
    """Recent samples (seconds) with count, sum and quantiles."""

    def __init__(self, maxlen: int = LATENCY_SAMPLES) -> None:
        self._buf = np.zeros(maxlen)
        self._n = 0
        self.count = 0
        self.total = 0.0

    def observe(self, v: float) -> None:
        self._buf[self._n % len(self._buf)] = v
        self._n += 1
        self.count += 1
        self.total += v

    def quantile(self, q: float) -> float:
        k = min(self._n, len(self._buf))
        if k == 0:
            return math.nan
        return float(np.quantile(self._buf[:k], q))

    def max(self) -> float:
        k = min(self._n, len(self._buf))
        return float(np.max(self._buf[:k])) if k else math.nan


class Metrics:
    """All series of one daemon: ``counter(name, **labels)``, ``gauge``, ``summary``."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._counters: dict[tuple[str, tuple], Counter] = {}
        self._gauges: dict[tuple[str, tuple], float] = {}
        self._summaries: dict[tuple[str, tuple], Summary] = {}
        self._help: dict[str, str] = {}

    def describe(self, name: str, help_text: str) -> None:
        self._help[name] = help_text

    def counter(self, name: str, **labels: str) -> Counter:
        key = (name, tuple(sorted(labels.items())))
        c = self._counters.get(key)
        if c is None:
            c = self._counters[key] = Counter(clock=self._clock)
        return c

    def set_gauge(self, name: str, value: float, **labels: str) -> None:
        self._gauges[(name, tuple(sorted(labels.items())))] = float(value)

    def summary(self, name: str, **labels: str) -> Summary:
        key = (name, tuple(sorted(labels.items())))
        s = self._summaries.get(key)
        if s is None:
            s = self._summaries[key] = Summary()
        return s

    def help(self, name: str) -> str:
        """The description of ``name``; a series nobody described is described by its name."""
        return self._help.get(name, name.replace("_", " "))

    def counters(self) -> Iterator[tuple[str, dict[str, str], Counter]]:
        """``(name, labels, counter)`` of every counter, sorted by name and labels."""
        for (name, labels), c in sorted(self._counters.items(), key=lambda kv: kv[0]):
            yield name, dict(labels), c

    def gauges(self) -> Iterator[tuple[str, dict[str, str], float]]:
        for (name, labels), v in sorted(self._gauges.items()):
            yield name, dict(labels), v

    def summaries(self) -> Iterator[tuple[str, dict[str, str], Summary]]:
        for (name, labels), s in sorted(self._summaries.items(), key=lambda kv: kv[0]):
            yield name, dict(labels), s


class LoopLagMonitor:
    """Sleeps :data:`LOOP_LAG_PERIOD_S` in a loop and records how late each wake-up was (s)."""

    def __init__(self, metrics: Metrics) -> None:
        self.summary = metrics.summary("xrloc_event_loop_lag_seconds")
        metrics.describe("xrloc_event_loop_lag_seconds", "Lateness of event-loop wake-ups")
        self.last_s = 0.0

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(LOOP_LAG_PERIOD_S)
            lag = max(0.0, loop.time() - t0 - LOOP_LAG_PERIOD_S)
            self.last_s = lag
            self.summary.observe(lag)
