"""What the running daemon shows about itself: ``/v1/status``, ``/v1/array``, ``/v1/config``, the
stream's hello and status messages, and the series ``/metrics`` adds to the in-process counters.

:class:`StatusService` only reads the parts the daemon wired (ports, pipeline, MAC, gateway, stream
hub, tag registry, tasks); it changes nothing. A view of a part that raises is shown as
``{"error": ...}`` rather than taking ``/v1/status`` down.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

from xrloc_core import __version__
from xrloc_core.wire.receive import Ignored

from .config import DaemonConfig
from .exposition import CONTENT_TYPE, Exporter, Scrape
from .gateway import GatewayClient
from .mac import MacController
from .metrics import LoopLagMonitor, Metrics
from .pipeline import Pipeline
from .ports import PortSupervisor
from .stream import StreamHub
from .tags import TagService
from .tasks import LoopErrors, TaskSet

MAC_COUNTS = frozenset({"syncs", "reslots", "moves", "joins", "joins_refused", "joins_rejected", "timeouts",
                        "uplink_errors", "downlink_failures", "join_rounds", "accepts"})
"""The MAC status figures that only grow (exported as counters); its other numbers go up and down."""


class StatusService:
    """Views of one daemon's parts, for the API, the stream and ``/metrics``."""

    def __init__(self, config: DaemonConfig, *, metrics: Metrics, lag: LoopLagMonitor, ports: list[PortSupervisor],
                 pipeline: Pipeline, hub: StreamHub, tags: TagService, tasks: TaskSet, loop_errors: LoopErrors,
                 mac: MacController | None = None, gateway: GatewayClient | None = None) -> None:
        self._config = config
        self.lag = lag
        self.ports = ports
        self.pipeline = pipeline
        self.hub = hub
        self.tags = tags
        self.tasks = tasks
        self.loop_errors = loop_errors
        self.mac = mac
        self.gateway = gateway
        self.exporter = Exporter(metrics, self.export)
        self._started_s = time.time()
        self.sections: dict[str, Callable[[], dict[str, Any]]] = {}
        """More parts of ``/v1/status`` by name (the daemon wires zones and MQTT here)."""

    def started(self) -> None:
        """The daemon starts now: uptime counts from here."""
        self._started_s = time.time()

    @property
    def receivers_open(self) -> int:
        return sum(1 for s in self.ports if s.stats.state == "open")

    # -- documents ---------------------------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """``/v1/status``: ports, rates, error counters, loop lag, MAC, stream, tags and tasks."""
        lag = self.lag.summary
        ports = [s.status() for s in self.ports]
        return {
            "version": __version__,
            "uptime_s": round(time.time() - self._started_s, 3),
            "receivers": ports,
            "receivers_open": sum(1 for p in ports if p["state"] == "open"),
            "crc_errors": sum(p["decoder"].get("crc_errors", 0) for p in ports),
            "ignored_frames": _ignored_summary(self.ports),
            "gateway": None if self.gateway is None else _safe(self.gateway.status),
            "pipeline": self.pipeline.status(),
            "event_loop_lag_ms": {"last": _ms(self.lag.last_s), "p50": _ms(lag.quantile(0.5)),
                                  "p99": _ms(lag.quantile(0.99)), "max": _ms(lag.max()),
                                  "histogram": {"le": list(self.lag.histogram.bounds),
                                                "cumulative": self.lag.histogram.cumulative()}},
            "mac": {"enabled": False} if self.mac is None else {"enabled": True, **_safe(self.mac.status)},
            "stream": self.hub.status(),
            "tags": {"known": self.tags.known, "assigned": self.tags.assigned},
            "tasks": self.tasks.names(),
            "task_crashes": self.tasks.crashes,
            "loop_errors": self.loop_errors.as_dict(),
            **{name: _safe(fn) for name, fn in self.sections.items()},
        }

    def brief(self) -> dict[str, Any]:
        """The stream's once-a-second ``status`` message (the viewer's panel)."""
        p = self.pipeline.status()
        return {
            "fixes_per_s": p["fixes_per_s"], "blinks_per_s": p["blinks_per_s"],
            "latency_us_p50": p["read_to_publish_us_p50"], "latency_us_p99": p["read_to_publish_us_p99"],
            "loop_lag_ms_p99": _ms(self.lag.summary.quantile(0.99)),
            "receivers_open": self.receivers_open,
            "receivers": len(self.ports), "tags": len(self.pipeline.tags),
        }

    def summary(self) -> str:
        """One line for the service manager's ``STATUS=``: ``6/6 receivers, 10 tags, 998 fixes/s``
        (and the gateway, when the MAC has one that is not answering)."""
        line = (f"{self.receivers_open}/{len(self.ports)} receivers, {len(self.pipeline.tags)} tags, "
                f"{self.pipeline.c_fixes.rate():.0f} fixes/s")
        if self.gateway is not None and not self.gateway.ready:
            line += ", gateway not ready"
        return line

    def array(self) -> dict[str, Any]:
        """``/v1/array``: the receiver array and room the daemon localizes in (metres, Hz)."""
        s = self._config.setup
        return {
            "antennas": s.array.antennas.tolist(), "frequency_hz": s.array.frequency_hz,
            "wavelength_m": s.array.wavelength_m, "aperture_m": s.array.aperture_m,
            "fingerprint": s.array.fingerprint(),
            "room": {"min": list(s.room.min), "max": list(s.room.max), "tag_z": s.room.tag_z},
            "calibrated": self.pipeline.bias is not None,
        }

    def config(self) -> dict[str, Any]:
        """``/v1/config``: the running configuration with its secrets redacted."""
        return self._config.redacted()

    def hello(self) -> dict[str, Any]:
        """What the stream's hello tells a new client about the server (the stream adds the rest)."""
        return {
            "version": __version__,
            "server_time_us": self.pipeline.server_time_us(),
            "array": self.array(),
            "tags": self.stream_tags(),
        }

    def stream_tags(self) -> list[dict[str, Any]]:
        """The tag descriptors of the stream (hello, subscriptions): id, name, slot, last state."""
        return [{"id": t["id"], "name": t["name"], "slot": t["slot"],
                 "state": None if t["live"] is None else t["live"]["state"]} for t in self.tags.views()]

    # -- /metrics ----------------------------------------------------------------------------------

    content_type = CONTENT_TYPE

    def metrics(self) -> bytes:
        """The Prometheus text exposition."""
        return self.exporter.render()

    def export(self, scrape: Scrape) -> None:
        """The series other parts own, read at scrape time (the pipeline's counters are in Metrics)."""
        sups = list(self.ports)
        if self.gateway is not None:
            sups.append(self.gateway.supervisor)
        for s in sups:
            export_port(scrape, s)
        scrape.gauge("xrloc_stream_clients", "WebSocket stream clients connected", len(self.hub))
        st = self.hub.status()
        scrape.counter("xrloc_stream_messages_sent_total", "Stream messages sent, over all clients", st["sent"])
        scrape.counter("xrloc_stream_bytes_sent_total", "Stream bytes sent, over all clients", st["bytes"])
        scrape.counter("xrloc_stream_skipped_total", "Fixes a slow client skipped (a newer one replaced them)",
                       st["skipped_for_slow_clients"])
        scrape.counter("xrloc_stream_rate_limited_total", "Fixes thinned by a client's max_rate_hz", st["rate_limited"])
        scrape.counter("xrloc_stream_encodings_total", "Message encodings made (one per frame and encoding)",
                       st["encodings"])
        scrape.counter("xrloc_stream_send_timeouts_total", "Stream clients dropped for not reading", st["send_timeouts"])
        for reason, n in st["refused"].items():
            scrape.counter("xrloc_stream_refused_total", "Stream connections refused or closed, by reason", n,
                           {"reason": reason})
        for code, n in st["client_errors"].items():
            scrape.counter("xrloc_stream_client_errors_total", "Error replies to client messages, by code", n,
                           {"code": code})
        scrape.gauge("xrloc_tags_known", "Tags in the state store", self.tags.known)
        scrape.gauge("xrloc_tags_assigned", "Tags holding a MAC slot assignment", self.tags.assigned)
        scrape.gauge("xrloc_filters", "Per-tag filters running", len(self.pipeline.tags))
        for k, v in self.pipeline.assembler.stats.as_dict().items():
            scrape.counter(f"xrloc_assembly_{k}_total", f"Blink assembler: {k.replace('_', ' ')}", v)
        for k, v in self.pipeline.stage_ms().items():
            scrape.counter("xrloc_stage_seconds_total", "Time the ingest path spent in each stage (docs/daemon.md)",
                           v * 1e-3, {"stage": k})
        lag = self.lag.summary
        scrape.gauge("xrloc_event_loop_lag_max_seconds", "Largest recent event-loop lateness",
                     0.0 if lag.count == 0 else lag.max())
        if self.mac is not None:
            for k, v in _safe(self.mac.status).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    if k in MAC_COUNTS:
                        scrape.counter(f"xrloc_mac_{k}_total", f"MAC: {k.replace('_', ' ')}", v)
                    else:
                        scrape.gauge(f"xrloc_mac_{k}", f"MAC: {k.replace('_', ' ')}", v)


def export_port(scrape: Scrape, sup: PortSupervisor) -> None:
    """One port's series, labelled ``port``: state, traffic both ways, the MIN decoder's and the
    T-MIN transport's counters, reports by kind and ignored frames by reason."""
    st = sup.stats
    lbl = {"port": st.name}
    scrape.gauge("xrloc_port_open", "1 while the port is open", 1.0 if st.state == "open" else 0.0, lbl)
    scrape.counter("xrloc_port_bytes_total", "Bytes read from the port", st.bytes, lbl)
    scrape.counter("xrloc_port_frames_total", "Reports or messages the port delivered", st.frames, lbl)
    scrape.counter("xrloc_port_sent_bytes_total", "Bytes written to the port (RESET, ACK, NACK, requests)",
                   st.bytes_sent, lbl)
    scrape.counter("xrloc_port_write_dropped_total", "Control frames dropped because the device did not read",
                   st.write_dropped, lbl)
    scrape.counter("xrloc_port_losses_total", "Times the open port was lost", st.losses, lbl)
    scrape.counter("xrloc_port_handler_errors_total", "Frame handlers that raised", st.handler_errors, lbl)
    ch = sup.channel.status()
    for k, v in ch.get("decoder", {}).items():
        scrape.counter(f"xrloc_port_min_{k}_total", f"MIN decoder {k.replace('_', ' ')}, over all sessions", v, lbl)
    for k, v in ch.get("transport", {}).items():
        scrape.counter(f"xrloc_port_transport_{k}_total", f"T-MIN transport {k.replace('_', ' ')}, over all sessions",
                       v, lbl)
    for kind, v in ch.get("reports", {}).items():
        scrape.counter("xrloc_port_reports_total", "Receiver reports by kind (compact, extended, full)", v,
                       {**lbl, "kind": kind})
    ignored = ch.get("ignored", {}).get("by_reason", {})
    for reason in IGNORED_REASONS:
        scrape.counter("xrloc_port_ignored_frames_total", "Frames not used, by reason (docs/protocols.md 1.2)",
                       ignored.get(reason, 0), {**lbl, "reason": reason})


IGNORED_REASONS = tuple(r.value for r in Ignored)


def _ignored_summary(ports: list[PortSupervisor]) -> dict[str, Any]:
    """Ignored frames over all receiver ports: total, by reason, and the running totals in words
    (``rx2: 120 frames with MIN id 5 ignored: not a receiver report``)."""
    total = 0
    by_reason: dict[str, int] = {}
    lines: list[str] = []
    for s in ports:
        ig = getattr(s.channel, "ignored", None)
        if ig is None:
            continue
        total += ig.total
        for r, n in ig.by_reason.items():
            by_reason[r] = by_reason.get(r, 0) + n
        lines += ig.lines()
    return {"total": total, "by_reason": by_reason, "lines": lines}


def _safe(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    try:
        return dict(fn())
    except Exception as exc:  # a status view must never take /v1/status down
        return {"error": str(exc)}


def _ms(v: float) -> float | None:
    return None if math.isnan(v) else round(v * 1e3, 3)
