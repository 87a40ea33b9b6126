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
from typing import Any, Callable, Iterator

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
    """Recent samples (seconds) with count, sum and quantiles. Samples go into a Python list (an
    item assignment, ~30 ns); numpy only sorts them when a quantile is asked for."""

    def __init__(self, maxlen: int = LATENCY_SAMPLES) -> None:
        self._buf = [0.0] * maxlen
        self._n = 0
        self.count = 0
        self.total = 0.0

    def observe(self, v: float) -> None:
        buf = self._buf
        buf[self._n % len(buf)] = v
        self._n += 1
        self.count += 1
        self.total += v

    def _recent(self) -> list[float]:
        return self._buf[:min(self._n, len(self._buf))]

    def quantile(self, q: float) -> float:
        k = self._recent()
        if not k:
            return math.nan
        return float(np.quantile(k, q))

    def max(self) -> float:
        k = self._recent()
        return float(max(k)) if k else math.nan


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


STAGES = ("decode", "assembly", "filter", "encode", "send")
"""The stages of a fix, in order: bytes to reports (``decode``, from the port's ``data_received``);
reports to a named blink (``assembly``: the assembler, the MAC's slot check, taps, bookkeeping);
the particle filter (``filter``); the fix to its stream message and the hand-over to the clients'
slots (``encode``); each client's frame to its socket (``send``)."""
FEED, REPORT, INGEST, FILTER, ENCODE = range(5)
"""Slots of :class:`StageClock`: ``FEED`` a port's channel on one read (MIN framing, the T-MIN
transport and the report decoding), ``REPORT`` a frame's report decoding where a caller does it apart; ``INGEST`` a report batch's whole way from the assembler to
the clients' slots (assembly, and the filter and the encoding of the fixes it completes)."""
STAGE_SAMPLE_EVERY = 32
"""One stage event in this many is timed with the thread's CPU clock (``time.thread_time_ns``: a
system call, 1 to 3 us a reading on a loaded VM, against 0.08 us for the wall clock): some 200
samples a second per stage at 1000 fixes/s, under 0.5 us a fix, and a preempted process does not
inflate it."""


def _clock_cost_ns(clock: Callable[[], int], n: int = 200) -> int:
    """What one reading of ``clock`` adds to an interval measured with it (the least difference of
    two consecutive readings)."""
    best = None
    for _ in range(n):
        a = clock()
        d = clock() - a
        best = d if best is None or d < best else best
    return int(best or 0)


class StageClock:
    """CPU time of the ingest path by stage, estimated from sampled events.

    Per slot (:data:`FEED`, :data:`REPORT`, :data:`INGEST`, :data:`FILTER`, :data:`ENCODE`):
    :attr:`events` counts every event (a read decoded, a report decoded, a report batch ingested, a
    filter update, a published fix), :attr:`sampled` the timed ones and :attr:`cpu_ns` their thread
    CPU time, less the clock's own cost (:attr:`clock_cost_ns`). Timed stages never nest: a
    sampled ingest is timed whole, filters and encodings in other, unsampled ingests, so that
    :meth:`estimate_ns` gives assembly as the ingest minus the filter and encode estimates. Every
    stage is synchronous code on the event loop; what the daemon spends outside them (the event
    loop itself, the kernel's reads and writes, HTTP, timers) is the process CPU minus their sum
    (``xrloc bench e2e`` prints it as ``other``).
    """

    __slots__ = ("events", "sampled", "cpu_ns", "clock_cost_ns", "_clock")

    def __init__(self, clock: Callable[[], int] = time.thread_time_ns) -> None:
        self.events = [0] * 5
        self.sampled = [0] * 5
        self.cpu_ns = [0] * 5
        self._clock = clock
        self.clock_cost_ns = _clock_cost_ns(clock)

    def calibrate(self) -> None:
        """Measure the clock's cost again (it varies with the host's load); the daemon calls this
        every second, so every sample is corrected with a recent figure."""
        self.clock_cost_ns = (self.clock_cost_ns + _clock_cost_ns(self._clock, 16)) // 2

    def add(self, slot: int, ns: int) -> None:
        """One timed event of ``slot`` that took ``ns`` by the clock."""
        self.sampled[slot] += 1
        self.cpu_ns[slot] += max(0, ns - self.clock_cost_ns)

    def _total(self, slot: int) -> float:
        k = self.sampled[slot]
        return self.cpu_ns[slot] * self.events[slot] / k if k else 0.0

    def estimate_ns(self, send: tuple[int, int, int] = (0, 0, 0), *, nested: bool = True) -> dict[str, float]:
        """Estimated CPU ns spent in each stage (:data:`STAGES`) since start; ``send`` adds the
        clients' (sends, timed sends, their CPU ns less the clock's cost). ``nested``: the filter
        and the encoding run inside the ingest (inline dispatch), not after it (pool)."""
        filt, enc = self._total(FILTER), self._total(ENCODE)
        sends, timed, ns = send
        ingest = self._total(INGEST)
        return {"decode": self._total(FEED) + self._total(REPORT),
                "assembly": max(0.0, ingest - filt - enc) if nested else ingest,
                "filter": filt, "encode": enc, "send": ns * sends / timed if timed else 0.0}


LAG_BUCKETS_MS = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0, 50.0, 75.0,
                  100.0, 200.0, 500.0, 1000.0)
"""Upper bounds of the loop-lag histogram: fine around the 5 ms that matters, coarse beyond."""


class Histogram:
    """Cumulative counts of samples at or below each bound (and in total): two readings give the
    distribution of the samples between them, over any window (:func:`histogram_quantile`)."""

    def __init__(self, bounds: tuple[float, ...]) -> None:
        self.bounds = tuple(bounds)
        self._counts = [0] * (len(self.bounds) + 1)  # per bucket; the last one is above every bound

    def observe(self, v: float) -> None:
        i = 0
        bounds = self.bounds
        while i < len(bounds) and v > bounds[i]:
            i += 1
        self._counts[i] += 1

    def cumulative(self) -> list[int]:
        """Samples at or below each bound, then the total."""
        out, n = [], 0
        for c in self._counts:
            n += c
            out.append(n)
        return out


def histogram_quantile(bounds: tuple[float, ...] | list[float], before: list[int], after: list[int],
                       q: float) -> float:
    """The ``q`` quantile of the samples observed between two :meth:`Histogram.cumulative` readings,
    interpolated linearly inside its bucket (the first bucket starts at 0; above the last bound the
    last bound is returned). NaN without samples."""
    cum = [a - b for a, b in zip(after, before)]
    total = cum[-1]
    if total <= 0:
        return math.nan
    want = q * total
    lo, below = 0.0, 0
    for bound, c in zip(bounds, cum):
        if c >= want:
            inside = c - below
            return lo + (bound - lo) * ((want - below) / inside if inside else 1.0)
        lo, below = bound, c
    return float(bounds[-1])


class TimedDecoder:
    """A port decoder whose ``feed`` is timed for :class:`StageClock` (slot :data:`FEED`, one call
    in :data:`STAGE_SAMPLE_EVERY`); everything else is the decoder's own (``stats``, ``reset``...)."""

    def __init__(self, decoder: Any, clock: StageClock) -> None:
        self._decoder = decoder
        self._clock = clock

    def feed(self, *args: Any) -> Any:
        clock = self._clock
        clock.events[FEED] += 1
        if clock.events[FEED] % STAGE_SAMPLE_EVERY:
            return self._decoder.feed(*args)
        c0 = time.thread_time_ns()
        try:
            return self._decoder.feed(*args)
        finally:
            clock.add(FEED, time.thread_time_ns() - c0)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._decoder, name)


class LoopLagMonitor:
    """Sleeps :data:`LOOP_LAG_PERIOD_S` in a loop and records how late each wake-up was (s), in a
    summary of recent samples and in a histogram (ms) for figures over any window."""

    def __init__(self, metrics: Metrics) -> None:
        self.summary = metrics.summary("xrloc_event_loop_lag_seconds")
        metrics.describe("xrloc_event_loop_lag_seconds", "Lateness of event-loop wake-ups")
        self.histogram = Histogram(LAG_BUCKETS_MS)
        self.last_s = 0.0
        self.probes = 0
        self._peak_s = 0.0

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            await asyncio.sleep(LOOP_LAG_PERIOD_S)
            lag = max(0.0, loop.time() - t0 - LOOP_LAG_PERIOD_S)
            self.last_s = lag
            self._peak_s = max(self._peak_s, lag)
            self.probes += 1
            self.summary.observe(lag)
            self.histogram.observe(lag * 1e3)

    def take_peak(self) -> float:
        """The largest lag since the previous call (s); the watchdog's health check reads it."""
        peak, self._peak_s = self._peak_s, 0.0
        return peak
