"""Counters, gauges and latency summaries, rendered as Prometheus text (exposition format 0.0.4).

Hand-written on purpose: the daemon has a few dozen series, all owned by one event loop, so plain
integers beat a client library's locks. Rates per second are computed over a sliding window for
/v1/status. :class:`LoopLagMonitor` measures how late the event loop wakes a sleeping task.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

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

    def render(self, extra_gauges: Iterable[tuple[str, dict[str, str], float]] = (),
               extra_counters: Iterable[tuple[str, dict[str, str], float]] = ()) -> str:
        """Prometheus text format; ``extra_gauges`` and ``extra_counters`` (counts that only grow,
        named ``*_total``) are computed at scrape time. A series nobody described gets its name as
        its help, so every series has a ``# HELP`` line."""
        lines: list[str] = []
        typed: set[str] = set()

        def head(name: str, kind: str) -> None:
            if name not in typed:
                typed.add(name)
                help_text = self._help.get(name, name.replace("_", " "))
                lines.append(f"# HELP {name} {_escape_help(help_text)}")
                lines.append(f"# TYPE {name} {kind}")

        counters: dict[tuple[str, tuple], float] = {k: c.value for k, c in self._counters.items()}
        for name, labels, v in extra_counters:
            counters[(name, tuple(sorted(labels.items())))] = v
        for (name, labels), v in sorted(counters.items()):
            head(name, "counter")
            lines.append(f"{name}{_labels(labels)} {_num(v) if isinstance(v, float) else int(v)}")
        gauges = dict(self._gauges)
        for name, labels, v in extra_gauges:
            gauges[(name, tuple(sorted(labels.items())))] = float(v)
        for (name, labels), v in sorted(gauges.items()):
            head(name, "gauge")
            lines.append(f"{name}{_labels(labels)} {_num(v)}")
        for (name, labels), s in sorted(self._summaries.items()):
            head(name, "summary")
            for q in (0.5, 0.9, 0.99):
                lines.append(f"{name}{_labels(labels + (('quantile', str(q)),))} {_num(s.quantile(q))}")
            lines.append(f"{name}_sum{_labels(labels)} {_num(s.total)}")
            lines.append(f"{name}_count{_labels(labels)} {s.count}")
        return "\n".join(lines) + "\n"


def _escape(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _escape_help(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n")


def _labels(labels: tuple) -> str:
    if not labels:
        return ""
    return "{" + ",".join(f'{k}="{_escape(str(v))}"' for k, v in labels) + "}"


def _num(v: float) -> str:
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v))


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
