"""The ingest pipeline: receiver reports -> assembled blinks -> per-tag filters -> stream.

Everything here runs on the event loop except the particle-filter updates, which run either
``inline`` (called from ``data_received``; cheapest hand-off, blocks the loop for one update) or in
a small ``pool`` of threads (the numba kernels release the GIL, so the loop keeps serving sockets
while a filter runs). Updates of one tag are strictly sequential in both modes: a tag whose filter
is still busy queues at most :data:`TAG_QUEUE_MAX` blinks and drops the oldest beyond that.

Timing: ``read_ns`` is ``time.perf_counter_ns()`` when the bytes of a report were read; a blink's
latency runs from the read of its last report to the WebSocket send. ``t_us`` on the stream is the
blink's measurement time on the server clock (Unix microseconds): its receiver stamp mapped to the
host clock by a :class:`~xrloc_core.clockmap.ClockMap` fed with every blink's first read time.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

from xrloc_core.clockmap import ClockMap
from xrloc_core.geometry import Setup
from xrloc_core.measurement import Fix, Measurement

from .logs import LogOnce
from .metrics import ENCODE, FILTER, INGEST, STAGE_SAMPLE_EVERY, Metrics, StageClock, TimedDecoder
from .stream import StreamHub, location_message

log = logging.getLogger(__name__)

_cpu_ns = time.thread_time_ns

TAG_QUEUE_MAX = 8
"""Blinks one tag may have waiting for its filter; 80 ms at 100 Hz. Beyond that the filter cannot
keep up and stale blinks are worth less than fresh ones."""


@dataclass
class TagLive:
    """What the pipeline knows about one tag right now (shown in /v1/tags and /v1/status)."""

    tag: str
    filter: Any
    blinks: int = 0
    fixes: int = 0
    dropped: int = 0
    errors: int = 0
    last_fix: Fix | None = None
    last_seen_s: float = 0.0
    busy: bool = False
    queue: deque = field(default_factory=lambda: deque(maxlen=TAG_QUEUE_MAX))
    pending_bias: tuple | None = None
    """``(bias,)`` waiting for the pool's update of this filter to end; a filter is never changed mid-update."""

    def as_dict(self) -> dict[str, Any]:
        f = self.last_fix
        return {
            "blinks": self.blinks, "fixes": self.fixes, "dropped": self.dropped, "errors": self.errors,
            "last_seen_s": self.last_seen_s,
            "state": None if f is None else f.state,
            "pos": None if f is None else [f.x, f.y, f.z],
            "seq": None if f is None else f.seq,
            "p_static": None if f is None else round(float(f.p_static), 3),
            **self.filter_view(),
        }

    def filter_view(self) -> dict[str, Any]:
        """The filter's own estimates, where it has them: the measurement noise as multiples of
        the declared [noise] sigmas (TDoA, PDoA) and the re-seeds so far."""
        out: dict[str, Any] = {}
        scale = getattr(self.filter, "noise_scale", None)
        if scale is not None:
            out["noise_scale"] = {"tdoa": round(float(scale[0]), 3), "pdoa": round(float(scale[1]), 3)}
        reseeds = getattr(self.filter, "reseeds", None)
        if reseeds is not None:
            out["reseeds"] = int(reseeds)
        return out


class Pipeline:
    """Glue between ports, the blink assembler, the MAC, the filters and the stream hub.

    Reports come decoded from the ports' channels (:meth:`report_received`);
    ``assembler`` is a :class:`xrloc_core.wire.assembler.BlinkAssembler`;
    ``filter_factory(tag) -> filter`` makes a per-tag filter with ``update(m) -> Fix | None``;
    ``tag_name(m) -> str | None`` maps an assembled blink to the tag id streamed (``None`` drops it);
    ``observe(m)`` is told of every assembled blink (the MAC's slot check). :attr:`bias` is the
    hardware bias in use (``None``: uncalibrated); ``filter_factory`` reads it for every new filter,
    :meth:`set_bias` changes it for the running ones too.
    """

    def __init__(self, setup: Setup, *, assembler: Any,
                 filter_factory: Callable[[str], Any], hub: StreamHub, metrics: Metrics,
                 dispatch: str = "inline", pool_workers: int = 2,
                 tag_name: Callable[[Measurement], str | None] = lambda m: m.tag,
                 observe: Callable[[Measurement], None] | None = None) -> None:
        if dispatch not in ("inline", "pool"):
            raise ValueError(f"dispatch must be 'inline' or 'pool', got {dispatch!r}")
        self.setup = setup
        self.assembler = assembler
        self.filter_factory = filter_factory
        self.hub = hub
        self.metrics = metrics
        self.dispatch = dispatch
        self.tag_name = tag_name
        self.observe = observe
        self.tags: dict[str, TagLive] = {}
        self.bias: Any = None
        self.taps: list[Callable[[str, Measurement], None]] = []
        """Called with (tag, measurement) for every named blink before it is localized (the
        calibration capture listens here); a failing tap is counted and logged, never fatal."""
        self._pool = ThreadPoolExecutor(pool_workers, thread_name_prefix="xrloc-filter") \
            if dispatch == "pool" else None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._read_ns = 0  # read time of the report being assembled, 0 outside _ingest
        self._timed = False  # the filter and encode stages of this ingest are sampled
        self.stages = StageClock()
        """Where the ingest path spends its CPU, by stage (``send`` is counted by the stream's clients)."""
        self._warn = LogOnce(log)
        # clock: perf_counter_ns for latencies, its offset to the Unix epoch for t_us
        self._epoch_offset_ns = time.time_ns() - time.perf_counter_ns()
        self.clock = ClockMap()
        """The module's time base (receiver stamps) -> the host's perf_counter clock."""
        m = metrics
        self.c_reports = [m.counter("xrloc_reports_total", receiver=str(i)) for i in range(setup.array.n)]
        self.c_blinks = m.counter("xrloc_blinks_total")
        self.c_unknown = m.counter("xrloc_blinks_unknown_tag_total")
        self.c_fixes = m.counter("xrloc_fixes_total")
        self.c_no_fix = m.counter("xrloc_filter_no_fix_total")
        self.c_filter_errors = m.counter("xrloc_filter_errors_total")
        self.c_dropped = m.counter("xrloc_blinks_dropped_busy_total")
        self.c_tap_errors = m.counter("xrloc_tap_errors_total")
        self.c_renamed = m.counter("xrloc_tags_renamed_total")
        self.s_filter = m.summary("xrloc_filter_update_seconds")
        self.s_pipeline = m.summary("xrloc_read_to_publish_seconds")
        m.describe("xrloc_reports_total", "Receiver reports decoded, per receiver")
        m.describe("xrloc_blinks_total", "Blinks assembled from receiver reports")
        m.describe("xrloc_fixes_total", "Location fixes published")
        m.describe("xrloc_blinks_unknown_tag_total", "Blinks of tags the MAC has not named, or disabled ones")
        m.describe("xrloc_filter_no_fix_total", "Filter updates that gave no fix (converging, rejected)")
        m.describe("xrloc_filter_errors_total", "Filter updates that raised")
        m.describe("xrloc_blinks_dropped_busy_total", "Blinks dropped because the tag's filter was behind")
        m.describe("xrloc_tap_errors_total", "Measurement taps (calibration capture) that raised")
        m.describe("xrloc_tags_renamed_total", "Waiting tags whose track went on under their EUI-64 once joined")
        m.describe("xrloc_filter_update_seconds", "Particle filter update time")
        m.describe("xrloc_read_to_publish_seconds", "From the last report byte read to the fix publish")

    # -- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()

    async def close(self) -> None:
        """Stop the filter pool: queued updates are cancelled, running ones finish. The wait runs in
        a thread, so the loop keeps serving (and delivering results) meanwhile."""
        pool, self._pool = self._pool, None
        if pool is not None:
            await asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True)

    def server_time_us(self, perf_ns: int | None = None) -> int:
        return ((time.perf_counter_ns() if perf_ns is None else perf_ns) + self._epoch_offset_ns) // 1000

    # -- ingest ------------------------------------------------------------------------------------

    def timed_decoder(self, decoder: Any) -> TimedDecoder:
        """``decoder`` (a port's channel) with its ``feed`` counted in the ``decode`` stage."""
        return TimedDecoder(decoder, self.stages)

    def report_received(self, rx: int, report: Any, read_ns: int) -> None:
        """A decoded report (compact, extended or full) from receiver ``rx`` (0-based, array order),
        its bytes read at ``read_ns``. Frames that are no report never get here: the port's channel
        counts them by reason."""
        self._ingest(rx, (report,), read_ns)

    def reports_received(self, rx: int, reports: Any, read_ns: int) -> None:
        """The reports of one read of receiver ``rx`` at ``read_ns``, in order."""
        if reports:
            self._ingest(rx, reports, read_ns)

    def _ingest(self, rx: int, reports: Any, read_ns: int) -> None:
        st = self.stages
        st.events[INGEST] += 1
        phase = st.events[INGEST] % STAGE_SAMPLE_EVERY
        timed = phase == 0  # this batch timed whole; half a cycle later, its filters and encodings
        self._timed = phase == STAGE_SAMPLE_EVERY // 2
        c0 = _cpu_ns() if timed else 0
        count = self.c_reports[rx]
        asm = self.assembler
        # If the loop stalled past a blink's deadline, these bytes may well have been waiting in the
        # kernel since before it; they are assembled as of just before that deadline, so that data
        # never loses a race against its own late reading. Only the timer declares timeouts, after
        # letting the ports be read (the daemon's assembly timer).
        now_s = read_ns * 1e-9
        deadline = asm.next_deadline()
        if deadline is not None and deadline <= now_s:
            now_s = deadline - 1e-9
        self._read_ns = read_ns
        try:
            for report in reports:
                count.inc()
                for m in asm.add(rx, report, now_s):
                    self._assembled(m)
        finally:
            self._read_ns = 0
            self._timed = False
            if timed:
                st.add(INGEST, _cpu_ns() - c0)

    def expire(self, now_ns: int | None = None) -> None:
        """Flush blinks whose assembly timed out (called by the daemon's timer task, which first lets
        the loop read whatever the ports have ready)."""
        st = self.stages
        st.events[INGEST] += 1
        timed = st.events[INGEST] % STAGE_SAMPLE_EVERY == 0
        c0 = _cpu_ns() if timed else 0
        now = time.perf_counter_ns() if now_ns is None else now_ns
        try:
            for m in self.assembler.expire(now * 1e-9):
                self._assembled(m)
        finally:
            if timed:
                st.add(INGEST, _cpu_ns() - c0)

    def next_deadline_ns(self) -> int | None:
        d = self.assembler.next_deadline()
        return None if d is None else int(d * 1e9)

    def receiver_lost(self, rx: int) -> None:
        """Stop waiting for receiver ``rx`` in assembly (its port closed)."""
        self.assembler.receiver_lost(rx)

    def _assembled(self, m: Measurement) -> None:
        # the assembler ran on our perf_counter clock: arrival_s is the last report's read time
        self.c_blinks.inc()
        read_ns = self._read_ns or int(m.extra["arrival_s"] * 1e9)
        measured_s = self.clock.observe(m.t, m.extra["first_arrival_s"])
        first_us = self.server_time_us(int(measured_s * 1e9))
        if self.observe is not None:
            try:
                self.observe(m)
            except Exception as exc:
                self._warn("observe", "MAC observer failed: %s", exc, exc_info=exc)
        self.measurement_received(m, read_ns, first_us)

    def measurement_received(self, m: Measurement, read_ns: int, t_us: int | None = None) -> None:
        """Localize one assembled blink (also the entry point for replayed or simulated blinks)."""
        tag = self.tag_name(m)
        if tag is None:
            self.c_unknown.inc()
            return
        for tap in self.taps:
            try:
                tap(tag, m)
            except Exception as exc:
                self.c_tap_errors.inc()
                self._warn("tap", "measurement tap %r failed: %s", tap, exc, exc_info=exc)
        live = self.tags.get(tag)
        if live is None:
            live = self.tags[tag] = TagLive(tag, self.filter_factory(tag))
        live.blinks += 1
        live.last_seen_s = time.time()
        t_us = self.server_time_us(read_ns) if t_us is None else t_us
        if self.dispatch == "inline":
            st = self.stages
            st.events[FILTER] += 1
            timed = self._timed
            c0 = _cpu_ns() if timed else 0
            t0 = time.perf_counter_ns()
            try:
                fix = live.filter.update(m)
            except Exception as exc:
                self._filter_failed(live, exc)
                return
            finally:
                if timed:
                    st.add(FILTER, _cpu_ns() - c0)
            self.s_filter.observe((time.perf_counter_ns() - t0) * 1e-9)
            self._fixed(live, fix, m, t_us, read_ns)
            return
        if self._pool is None:  # closed: nothing localizes any more
            return
        if live.busy:
            if len(live.queue) == live.queue.maxlen:
                live.dropped += 1
                self.c_dropped.inc()
            live.queue.append((m, t_us, read_ns))
            return
        self._submit(live, m, t_us, read_ns)

    # -- pool dispatch -----------------------------------------------------------------------------

    def _submit(self, live: TagLive, m: Measurement, t_us: int, read_ns: int) -> None:
        assert self._pool is not None and self._loop is not None
        live.busy = True
        loop = self._loop

        self.stages.events[FILTER] += 1

        def run() -> tuple[Fix | None, int, int]:
            c0 = _cpu_ns()
            t0 = time.perf_counter_ns()
            fix = live.filter.update(m)
            return fix, time.perf_counter_ns() - t0, _cpu_ns() - c0

        fut = self._pool.submit(run)
        fut.add_done_callback(lambda f: loop.call_soon_threadsafe(self._pool_done, live, f, m, t_us, read_ns))

    def _pool_done(self, live: TagLive, fut: Future, m: Measurement, t_us: int, read_ns: int) -> None:
        live.busy = False
        self._apply_bias(live)
        try:
            fix, dt_ns, cpu_ns = fut.result()
        except Exception as exc:  # includes cancellation at shutdown
            self._filter_failed(live, exc)
        else:
            self.stages.add(FILTER, cpu_ns)  # a pool thread's CPU: the process's, not the loop's
            self.s_filter.observe(dt_ns * 1e-9)
            self._timed = self.stages.events[FILTER] % STAGE_SAMPLE_EVERY == 0
            try:
                self._fixed(live, fix, m, t_us, read_ns)
            finally:
                self._timed = False
        if live.queue and self._pool is not None and self.tags.get(live.tag) is live:
            self._submit(live, *live.queue.popleft())

    # -- results -----------------------------------------------------------------------------------

    def _filter_failed(self, live: TagLive, exc: BaseException) -> None:
        live.errors += 1
        self.c_filter_errors.inc()
        self._warn("filter", "tag %s: filter update failed: %s", live.tag, exc, exc_info=exc)

    def _fixed(self, live: TagLive, fix: Fix | None, m: Measurement, t_us: int, read_ns: int) -> None:
        if fix is None or not (math.isfinite(fix.x) and math.isfinite(fix.y)):
            self.c_no_fix.inc()
            return
        live.fixes += 1
        live.last_fix = fix
        self.c_fixes.inc()
        st = self.stages
        st.events[ENCODE] += 1
        timed = self._timed
        c0 = _cpu_ns() if timed else 0
        self.hub.publish("location", live.tag, location_message(fix, live.tag, t_us, read_ns, receivers=m.n_toa,
                                                                nlos=_nlos(m)))
        if timed:
            st.add(ENCODE, _cpu_ns() - c0)
        self.s_pipeline.observe((time.perf_counter_ns() - read_ns) * 1e-9)

    # -- management --------------------------------------------------------------------------------

    def forget(self, tag: str) -> None:
        """Drop a tag's filter (deleted, or left the MAC)."""
        self.tags.pop(tag, None)

    def rename(self, was: str, tag: str) -> bool:
        """The tag localized as ``was`` is ``tag`` from now on (a waiting tag joined the MAC): its
        filter carries on, so its track continues without a jump, and the stream's clients hear of
        it (a ``tag`` event ``identified``, with ``was``) before its first fix under the new name. Nothing happens when ``was`` is
        unknown or ``tag`` already has a filter."""
        live = self.tags.get(was)
        if live is None or tag in self.tags:
            return False
        del self.tags[was]
        live.tag = tag
        if hasattr(live.filter, "tag"):
            live.filter.tag = tag
        self.tags[tag] = live
        self.hub.tag_event("identified", tag, was=was)
        self.c_renamed.inc()
        return True

    def forget_silent(self, names: Callable[[str], bool], silent_s: float) -> int:
        """Drop the filters of tags ``names`` selects that no blink reached for ``silent_s``; returns
        how many (provisional tags that joined under another address, or left)."""
        cut = time.time() - silent_s
        gone = [t for t, live in self.tags.items() if live.last_seen_s < cut and names(t)]
        for t in gone:
            del self.tags[t]
        return len(gone)

    def set_bias(self, bias: Any) -> None:
        """Use the hardware bias ``bias`` from now on: for every filter made later, and for every
        running one now when it is idle, else as soon as its update in the pool returns (before its
        next one)."""
        self.bias = bias
        for live in self.tags.values():
            if hasattr(live.filter, "set_bias"):
                live.pending_bias = (bias,)
                if not live.busy:
                    self._apply_bias(live)

    def _apply_bias(self, live: TagLive) -> None:
        if live.pending_bias is not None:
            (bias,), live.pending_bias = live.pending_bias, None
            live.filter.set_bias(bias)

    def status(self) -> dict[str, Any]:
        states: dict[str, int] = {}
        for live in self.tags.values():
            s = live.last_fix.state if live.last_fix is not None else "converging"
            states[s] = states.get(s, 0) + 1
        return {
            "dispatch": self.dispatch,
            "filters": len(self.tags),
            "filter_states": states,
            "reports_per_s": [round(c.rate(), 1) for c in self.c_reports],
            "reports_total": [c.value for c in self.c_reports],
            "blinks_per_s": round(self.c_blinks.rate(), 1),
            "blinks_total": self.c_blinks.value,
            "assembly": self.assembler.stats.as_dict(),
            "assembly_timeouts": self.assembler.stats.timeouts,
            "unknown_tag_blinks": self.c_unknown.value,
            "fixes_per_s": round(self.c_fixes.rate(), 1),
            "fixes_total": self.c_fixes.value,
            "no_fix": self.c_no_fix.value,
            "filter_errors": self.c_filter_errors.value,
            "dropped_busy": self.c_dropped.value,
            "filter_update_us_p50": _us(self.s_filter.quantile(0.5)),
            "filter_update_us_p99": _us(self.s_filter.quantile(0.99)),
            "read_to_publish_us_p50": _us(self.s_pipeline.quantile(0.5)),
            "read_to_publish_us_p99": _us(self.s_pipeline.quantile(0.99)),
            "tags": {name: {"state": None if live.last_fix is None else live.last_fix.state,
                            "p_static": None if live.last_fix is None else round(float(live.last_fix.p_static), 3),
                            **live.filter_view()}
                     for name, live in self.tags.items()},
            "clock_map": self.clock.status(),
            "stage_ms": self.stage_ms(),
        }

    def stage_ms(self) -> dict[str, float]:
        """Estimated CPU milliseconds spent in each stage since start (:data:`server.metrics.STAGES`),
        the clients' sends included."""
        sends, timed, ns = self.hub.send_clock()
        est = self.stages.estimate_ns((sends, timed, max(0, ns - timed * self.stages.clock_cost_ns)),
                                      nested=self.dispatch == "inline")
        return {k: round(v * 1e-6, 3) for k, v in est.items()}


def _nlos(m: Measurement) -> bool | None:
    """Whether a receiver of the blink saw it out of line of sight (full diagnostic reports carry
    the first-path power test); ``None`` when no receiver could tell (compact reports)."""
    los = m.extra.get("los")
    if not los:
        return None
    known = [v for v in los if v is not None]
    if not known:
        return None
    return not all(known)


def _us(v: float) -> float | None:
    return None if math.isnan(v) else round(v * 1e6, 1)
