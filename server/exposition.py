"""``/metrics``: the daemon's figures in the Prometheus text format, through prometheus-client.

The hot path keeps counting with the plain numbers of :mod:`server.metrics` (a prometheus-client
counter is about four times slower per increment); :class:`Exporter` is a prometheus-client
collector that reads them, and the figures other parts own (ports, assembler, MAC, stream), at
scrape time, and prometheus-client renders the text (escaping, number format, ``# HELP`` and
``# TYPE`` lines). The registry also carries prometheus-client's process, garbage-collector and
platform collectors (``process_resident_memory_bytes``, ``python_gc_*``, ``python_info``).

Every series has a ``# HELP`` line (an undescribed one is described by its name); counters are
named ``*_total`` and nothing else is; summaries carry the 0.5, 0.9 and 0.99 quantiles of recent
samples with ``_sum`` and ``_count``.
"""

from __future__ import annotations

from typing import Callable, Iterator

from prometheus_client import GCCollector, PlatformCollector, ProcessCollector, generate_latest
from prometheus_client.core import Metric
from prometheus_client.registry import Collector, CollectorRegistry

from .metrics import Metrics, Summary

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
"""The text format rendered (and served since the first release): every Prometheus server reads it."""
QUANTILES = (0.5, 0.9, 0.99)


class Scrape:
    """The series of one scrape, grouped into families by name; the first help text of a name wins."""

    def __init__(self) -> None:
        self._families: dict[tuple[str, str], Metric] = {}

    def _family(self, name: str, kind: str, help_text: str) -> Metric:
        base = name.removesuffix("_total") if kind == "counter" else name
        fam = self._families.get((kind, base))
        if fam is None:
            fam = self._families[(kind, base)] = Metric(base, help_text, kind)
        return fam

    def counter(self, name: str, help_text: str, value: float, labels: dict[str, str] | None = None) -> None:
        """A count that only grows; ``name`` ends in ``_total``."""
        if not name.endswith("_total"):
            raise ValueError(f"counter {name!r} must be named *_total")
        self._family(name, "counter", help_text).add_sample(name, labels or {}, value)

    def gauge(self, name: str, help_text: str, value: float, labels: dict[str, str] | None = None) -> None:
        self._family(name, "gauge", help_text).add_sample(name, labels or {}, float(value))

    def summary(self, name: str, help_text: str, s: Summary, labels: dict[str, str] | None = None) -> None:
        fam = self._family(name, "summary", help_text)
        lbl = labels or {}
        for q in QUANTILES:
            fam.add_sample(name, {**lbl, "quantile": str(q)}, s.quantile(q))
        fam.add_sample(f"{name}_sum", lbl, s.total)
        fam.add_sample(f"{name}_count", lbl, s.count)

    def families(self) -> Iterator[Metric]:
        """Counters, then gauges, then summaries, each by name."""
        order = {"counter": 0, "gauge": 1, "summary": 2}
        for key in sorted(self._families, key=lambda k: (order[k[0]], k[1])):
            yield self._families[key]


class Exporter(Collector):
    """The collector of one daemon: its :class:`~server.metrics.Metrics` and every ``source(scrape)``
    (called at each scrape to add the series it owns), in a registry of its own."""

    def __init__(self, metrics: Metrics, *sources: Callable[[Scrape], None]) -> None:
        self.metrics = metrics
        self.sources = list(sources)
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(self)
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        GCCollector(registry=self.registry)

    def collect(self) -> Iterator[Metric]:
        scrape = Scrape()
        m = self.metrics
        for name, labels, c in m.counters():
            scrape.counter(name, m.help(name), c.value, labels)
        for name, labels, v in m.gauges():
            scrape.gauge(name, m.help(name), v, labels)
        for name, labels, s in m.summaries():
            scrape.summary(name, m.help(name), s, labels)
        for source in self.sources:
            source(scrape)
        return scrape.families()

    def render(self) -> bytes:
        """The exposition text (:data:`CONTENT_TYPE`)."""
        return generate_latest(self.registry)
