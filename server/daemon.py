"""``xrloc serve``: the localization daemon.

Lifecycle (uvicorn's shape): :meth:`Daemon.start` opens the store, restores tags and slots, starts
the MAC (when a gateway is configured), one supervisor per receiver port, the assembly timer, the
event-loop lag probe and the web server; the main loop waits for SIGINT/SIGTERM (handled here, not
by uvicorn); :meth:`Daemon.stop` tears everything down in reverse order.

Tag identity: tags are named by their EUI-64 (16 hex digits) once the MAC has told us who a short
address is; without a gateway (no MAC), tags blink unscheduled and are named ``addr-<n>`` by the
one-byte address in the receiver reports.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import gc
import logging
import math
import os
import signal
import socket
import time
import zlib
from typing import Any, Callable

from xrloc_core import __version__
from xrloc_core.errors import XrlocError

from .config import DEFAULT_CONFIG_PATH, DaemonConfig
from .metrics import LoopLagMonitor, Metrics
from .ports import LogOnce
from .stream import StreamHub, plain_message, truth_message
from .tasks import TaskSet

log = logging.getLogger(__name__)

TRUTH_PERIOD_S = 0.02
"""Truth is sampled at 50 Hz for the viewer: smoother than the eye needs, cheap beside 1000 fixes/s."""
STATUS_PERIOD_S = 1.0
"""Status messages on the stream, for the viewer's panel."""
ASSEMBLY_DEAD_AFTER = 3
"""Blinks of a tag a receiver may miss in a row before the assembler stops waiting for it: a receiver
blocked for one tag then costs three assembly timeouts, not one per blink. One late report (a
receiver that fell behind after a scheduling stall) makes it waited for again."""
ASSEMBLY_YIELDS = 3
"""Loop iterations between a blink's deadline and its expiry: one for the ports' readiness to be
polled, one for their data_received, one for the pipeline's per-iteration assembly."""
WEB_STOP_TIMEOUT_S = 3.0
"""uvicorn closes idle connections at once and tells WebSocket clients to go; this bounds a stuck one."""
LISTEN_BACKLOG = 128
"""Pending connections: a few viewers and engine clients reconnecting at once after a restart."""
STARTUP_TIMEOUT_S = 10.0
"""The web server binds in milliseconds; a port already in use fails fast rather than hanging."""


MAC_COUNTS = frozenset({"syncs", "reslots", "moves", "joins", "joins_refused", "joins_rejected", "timeouts",
                        "uplink_errors", "downlink_failures"})
"""The MAC status figures that only grow (exported as counters); its other numbers go up and down."""


def unscheduled_name(addr: int) -> str:
    return f"addr-{addr}"


def tag_seed(seed: int, tag: str) -> int:
    """The filter seed of ``tag`` in a daemon seeded with ``seed``: the same in every process
    (``hash(str)`` is randomised per process, CRC-32 is not)."""
    return seed * 1_000_003 + zlib.crc32(tag.encode("utf-8")) % 1_000_003


class Daemon:
    """One running xrloc. ``truth`` (demo mode) returns ``[(tag, (x, y, z)), ...]`` for the stream;
    ``filter_factory(tag)`` overrides the per-tag filter (tests, benchmarks)."""

    def __init__(self, config: DaemonConfig, *, truth: Callable[[], list[tuple[str, tuple]]] | None = None,
                 filter_factory: Callable[[str], Any] | None = None, seed: int | None = None) -> None:
        self.config = config
        self.truth = truth
        self._filter_factory = filter_factory
        self._seed = seed
        self.metrics = Metrics()
        self.hub = StreamHub()
        self.tasks = TaskSet("xrloc")
        self.lag = LoopLagMonitor(self.metrics)
        self.store: Any = None
        self.mac: Any = None
        self.gateway: Any = None
        self.pipeline: Any = None
        self.ports: list[Any] = []
        self.bias: Any = None
        self._tags: dict[str, Any] = {}  # eui -> TagRecord, mirror of the store
        self._assign: dict[str, Any] = {}  # eui -> TagAssignment, mirror of the store
        self._web: Any = None
        self._web_task: asyncio.Task | None = None
        self._started_s = 0.0
        self._client_ids = 0
        self._frozen = False
        self._loop_warn = LogOnce(log)
        self._loop_errors: dict[str, Any] = {}  # loop name -> its Counter of failed steps
        self._last_write: Any = None  # concurrent Future of the newest store write queued by _persist
        self.metrics.describe("xrloc_loop_errors_total", "Failed steps of a background loop (it carries on)")
        self.url = ""

    def next_client_id(self) -> int:
        self._client_ids += 1
        return self._client_ids

    @property
    def truth_available(self) -> bool:
        return self.truth is not None

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self) -> None:
        """Bring everything up; raises :class:`XrlocError` (and cleans up) if something cannot start."""
        self._started_s = time.time()
        try:
            await self._start()
        except BaseException:
            await self.stop()
            raise

    async def _start(self) -> None:
        from .store import Store

        cfg = self.config
        self.store = await asyncio.to_thread(Store.open, cfg.server.state_dir)
        self._tags = {t.eui: t for t in await self._db(self.store.tags)}
        self._assign = {a.eui: a for a in await self._db(self.store.assignments)}
        self.bias = await self._load_bias()
        self._build_pipeline()
        await asyncio.to_thread(self._warm_up)
        self.tasks.spawn("loop-lag", self.lag.run())
        if cfg.gateway is not None:
            await self._start_mac()
        self._start_receivers()
        self.tasks.spawn("assembly-timer", self._assembly_timer())
        self.tasks.spawn("status-stream", self._status_stream())
        if self.truth is not None:
            self.tasks.spawn("truth-stream", self._truth_stream())
        await self._start_web()
        # Everything built so far (web stack, numba, tables) lives as long as the daemon: keep it out
        # of the collector's full scans, which would otherwise stall the loop for tens of ms.
        gc.collect()
        gc.freeze()
        self._frozen = True

    async def stop(self) -> None:
        """Stop in reverse order; safe to call twice or after a failed start."""
        if self._web is not None:
            # let uvicorn close its sockets and connections itself before anything is cancelled
            self._web.should_exit = True
            if self._web_task is not None:
                await asyncio.wait([self._web_task], timeout=WEB_STOP_TIMEOUT_S)
        await self.tasks.close()
        self._web = None
        if self.mac is not None:
            try:
                await self.mac.stop()  # stops the gateway client too
            except Exception as exc:
                log.error("MAC did not stop cleanly: %s", exc, exc_info=exc)
        if self.pipeline is not None:
            await self.pipeline.close()
        if self.store is not None:
            await asyncio.to_thread(self.store.close)
            self.store = None
        if self._frozen:  # an embedding process (tests, the demo) gets its memory back
            gc.unfreeze()
            self._frozen = False

    async def _db(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """Run a store call on the store's single writer thread."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.store.executor(), lambda: fn(*args, **kw))

    # -- components --------------------------------------------------------------------------------

    async def _load_bias(self) -> Any:
        """The hardware bias: from the [calibration] file, else the store's active calibration."""
        from xrloc_core import calibration

        cfg = self.config
        if cfg.calibration_file is not None:
            bias = await asyncio.to_thread(calibration.load_calibration, cfg.calibration_file, cfg.setup.array)
            log.info("using calibration %s", cfg.calibration_file)
            return bias
        rec = await self._db(self.store.active_calibration, cfg.setup.array.fingerprint())
        if rec is None:
            # the emulator's receivers are unbiased unless asked; real ones never are
            log.log(logging.INFO if self.truth is not None else logging.WARNING,
                    "no calibration for this array: PDoA carries the raw hardware bias (run xrloc calibrate)")
            return None
        cal = calibration.calibration_from_toml(rec.toml, cfg.setup.array, f"stored calibration #{rec.id}")
        log.info("using stored calibration #%d", rec.id)
        return cal.bias

    def _make_filter(self, tag: str) -> Any:
        if self._filter_factory is not None:
            return self._filter_factory(tag)
        from xrloc_core.filter import TagFilter

        seed = None if self._seed is None else tag_seed(self._seed, tag)
        return TagFilter(self.config.setup, bias=self.bias, seed=seed, tag=tag)

    def _warm_up(self) -> None:
        """Compile (or load from the numba cache) the filter kernels before the first real blink,
        so that the first fix does not stall the event loop for seconds."""
        import numpy as np

        from xrloc_core.measurement import Measurement
        from xrloc_core.model import expected_phase, expected_toa

        s = self.config.setup
        p = np.array([[(s.room.min[0] + s.room.max[0]) / 2, (s.room.min[1] + s.room.max[1]) / 2, s.room.tag_z]])
        toa = expected_toa(p, s.array.antennas, self.bias)[0]
        ph = expected_phase(p, s.array.antennas, s.array.wavelength_m, self.bias)[0]
        t0 = time.perf_counter()
        f = self._make_filter("warm-up")
        for k in range(3):
            f.update(Measurement("warm-up", k, 0.01 * k, toa + 0.01 * k, ph))
        log.info("filter kernels ready in %.2f s", time.perf_counter() - t0)

    def _build_pipeline(self) -> None:
        from xrloc_core.wire import dw1000
        from xrloc_core.wire.assembler import BlinkAssembler

        from .pipeline import Pipeline

        cfg = self.config

        def decode(frame: Any) -> Any:
            if frame.app_id != dw1000.REPORT_MIN_ID or frame.is_transport:
                return None
            return dw1000.decode_report(frame.payload)

        self.pipeline = Pipeline(
            cfg.setup,
            assembler=BlinkAssembler(cfg.setup.array.n, cfg.assembly_timeout_s, dead_after=ASSEMBLY_DEAD_AFTER),
            decode_report=decode,
            filter_factory=self._make_filter,
            hub=self.hub,
            metrics=self.metrics,
            dispatch=cfg.server.dispatch,
            pool_workers=cfg.server.pool_workers,
            tag_name=self._tag_name,
            observe=self._observe,
        )
        self.pipeline.start()

    def _tag_name(self, m: Any) -> str | None:
        addr = int(m.tag)
        if self.mac is None:
            return unscheduled_name(addr)
        eui = self.mac.eui_for(addr)
        if eui is None:
            return None
        rec = self._tags.get(eui)
        if rec is not None and not rec.enabled:
            return None
        return eui

    def _observe(self, m: Any) -> None:
        if self.mac is not None:
            # the slot monitor works on the receivers' time base (m.t), not the host clock
            self.mac.observe_blink(int(m.tag), m.seq, m.t)

    def _start_receivers(self) -> None:
        from xrloc_core.wire.min import MinDecoder

        from .ports import PortSupervisor

        for i, rc in enumerate(self.config.receivers):
            sup = PortSupervisor(
                f"rx{i}", rc.port, rc.baudrate, MinDecoder,
                lambda frame, read_ns, i=i: self.pipeline.frame_received(i, frame, read_ns),
                on_state=lambda name, state, i=i: self._port_state(i, state),
                seed=None if self._seed is None else self._seed + i)
            self.ports.append(sup)
            self.tasks.spawn(f"port:rx{i}", sup.run())

    def _port_state(self, rx: int, state: str) -> None:
        # only a port that was open and went away is waited for no more; one still opening at
        # start-up is expected to deliver, and its first report would come too late to revive it
        if state == "backoff" and self.pipeline is not None:
            self.pipeline.receiver_lost(rx)

    async def _start_mac(self) -> None:
        from .gateway import GatewayClient
        from .mac import MacController, config_from_options

        cfg = self.config
        self.gateway = GatewayClient(cfg.gateway.port, baudrate=cfg.gateway.baudrate)
        self.mac = MacController(StoreFirstGateway(self.gateway, self._writes_committed),
                                 config_from_options(dict(cfg.mac.options), cfg.mac.join),
                                 on_assignment=self._assignment_changed, on_removed=self._tag_removed,
                                 allow_join=self._allow_join)
        self.mac.restore([a for a in self._assign.values()
                          if (rec := self._tags.get(a.eui)) is not None and rec.enabled])
        await self.mac.start()  # starts the gateway client too

    async def _start_web(self) -> None:
        import uvicorn

        from .api import create_app

        class Server(uvicorn.Server):
            @contextlib.contextmanager
            def capture_signals(self):  # the daemon owns SIGINT/SIGTERM
                yield

        srv = self.config.server
        # Bind here rather than in uvicorn, which answers a bind failure with sys.exit().
        sock = _listen(srv.host, srv.port)
        ucfg = uvicorn.Config(create_app(self), host=srv.host, port=srv.port, log_level="warning",
                              lifespan="off", ws="websockets-sansio", access_log=False)
        self._web = Server(ucfg)
        task = self._web_task = self.tasks.spawn("web", self._web.serve(sockets=[sock]))
        t0 = time.monotonic()
        while not self._web.started:
            if task.done():
                exc = task.exception() if not task.cancelled() else None
                raise XrlocError(f"web server on {srv.host}:{srv.port} did not start"
                                 f"{': ' + str(exc) if exc else ''}")
            if time.monotonic() - t0 > STARTUP_TIMEOUT_S:
                raise XrlocError(f"web server on {srv.host}:{srv.port} did not start in {STARTUP_TIMEOUT_S:g} s")
            await asyncio.sleep(0.01)
        host, port = sock.getsockname()[:2]
        self.port = port
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        if ":" in shown:
            shown = f"[{shown}]"
        self.url = f"http://{shown}:{port}/"

    # -- background tasks --------------------------------------------------------------------------

    # Each loop survives a failing step: a dead assembly timer would leave incomplete blinks
    # waiting until the assembler overflows, a dead status stream would freeze the viewer's panel.

    def _loop_failed(self, name: str, exc: Exception) -> None:
        c = self._loop_errors[name] = self.metrics.counter("xrloc_loop_errors_total", loop=name)
        c.inc()
        self._loop_warn(name, "background loop %s failed (continuing): %s", name, exc, exc_info=exc)

    async def _assembly_timer(self) -> None:
        timeout = self.config.assembly_timeout_s
        while True:
            try:
                deadline = self.pipeline.next_deadline_ns()
                now = time.perf_counter_ns()
                if deadline is None:
                    await asyncio.sleep(timeout)
                    continue
                if deadline > now:
                    await asyncio.sleep((deadline - now) * 1e-9)
                # Let the reports that are already waiting in the ports be read and assembled before
                # calling anything a timeout: after a stall they arrive in the next loop iterations.
                for _ in range(ASSEMBLY_YIELDS):
                    await asyncio.sleep(0)
                self.pipeline.expire()
            except Exception as exc:
                self._loop_failed("assembly-timer", exc)
                await asyncio.sleep(timeout)  # a persistent failure must not spin the loop

    async def _truth_stream(self) -> None:
        while True:
            await asyncio.sleep(TRUTH_PERIOD_S)
            try:
                if not self.hub.wants_truth:
                    continue
                t_us = self.pipeline.server_time_us()
                for tag, pos in self.truth():
                    self.hub.publish("truth", tag, truth_message(tag, t_us, pos))
            except Exception as exc:
                self._loop_failed("truth-stream", exc)

    async def _status_stream(self) -> None:
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            try:
                if len(self.hub):
                    self.hub.publish("status", "", plain_message({"type": "status", **self.brief_status()}))
            except Exception as exc:
                self._loop_failed("status-stream", exc)

    # -- MAC callbacks -----------------------------------------------------------------------------

    def _allow_join(self, eui: str) -> bool:
        rec = self._tags.get(eui)
        if rec is not None:
            return rec.enabled
        return self.config.mac.join == "open"

    def _assignment_changed(self, a: Any) -> None:
        from .store import TagRecord

        self._assign[a.eui] = a
        if a.eui not in self._tags:
            now = time.time()
            self._tags[a.eui] = TagRecord(a.eui, "", a.rate_hz, True, False, now, now)
        self._persist(self.store.save_assignment, a)

    def _tag_removed(self, eui: str) -> None:
        self._assign.pop(eui, None)
        if self.pipeline is not None:
            self.pipeline.forget(eui)
        self._persist(self.store.clear_assignment, eui)

    def _persist(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue a store write from a MAC callback; the MAC's next downlink waits for it
        (:class:`StoreFirstGateway`), the callback does not."""
        if self.store is None:
            return
        fut = self.store.executor().submit(fn, *args)
        fut.add_done_callback(_log_failure)
        self._last_write = fut

    async def _writes_committed(self) -> None:
        """Return once every store write queued so far has committed (or failed, which is logged)."""
        fut = self._last_write
        if fut is not None and not fut.done():  # the store thread runs writes in order: the last one suffices
            with contextlib.suppress(Exception):
                await asyncio.wrap_future(fut)

    # -- tag operations (REST) ---------------------------------------------------------------------

    def _tag_out(self, eui: str) -> dict[str, Any]:
        rec = self._tags[eui]
        a = self._assign.get(eui)
        live = self.pipeline.tags.get(eui) if self.pipeline is not None else None
        return {
            "id": eui, "name": rec.name, "rate_hz": rec.rate_hz, "enabled": rec.enabled,
            "registered": rec.registered,
            "slot": None if a is None else {"slot": a.slot, "period_slots": a.period_slots,
                                             "short_id": a.short_id, "rate_hz": a.rate_hz, "epoch": a.epoch},
            "live": None if live is None else live.as_dict(),
        }

    def _unscheduled_out(self) -> list[dict[str, Any]]:
        out = []
        for name, live in (self.pipeline.tags.items() if self.pipeline is not None else ()):
            if name not in self._tags:
                out.append({"id": name, "name": "", "rate_hz": 0.0, "enabled": True, "registered": False,
                            "slot": None, "live": live.as_dict()})
        return out

    async def list_tags(self) -> list[dict[str, Any]]:
        return [self._tag_out(e) for e in self._tags] + self._unscheduled_out()

    async def get_tag(self, eui: str) -> dict[str, Any]:
        from .api import ApiError

        if eui not in self._tags:
            raise ApiError(404, "not_found", f"no tag {eui}; GET /v1/tags lists the known ones")
        return self._tag_out(eui)

    def _mac_call(self, fn: Callable[..., Any], *args: Any) -> Any:
        from xrloc_core.schedule import CapacityError, ScheduleError

        from .api import ApiError

        try:
            return fn(*args)
        except CapacityError as exc:
            raise ApiError(409, "capacity", f"no MAC capacity: {exc}") from None
        except ScheduleError as exc:
            raise ApiError(422, "invalid_request", str(exc)) from None

    async def create_tag(self, eui: str, *, name: str, rate_hz: float, enabled: bool) -> dict[str, Any]:
        from .api import ApiError

        if eui in self._tags:
            raise ApiError(409, "exists", f"tag {eui} exists; PATCH /v1/tags/{eui} changes it")
        a = None
        if self.mac is not None and enabled:
            a = self._mac_call(self.mac.add_tag, eui, rate_hz)
        try:
            rec = await self._db(self.store.add_tag, eui, name=name, rate_hz=rate_hz, enabled=enabled,
                                 registered=True)
            if a is not None:
                await self._db(self.store.save_assignment, a)
                self._assign[eui] = a
        except BaseException:
            if a is not None:
                with contextlib.suppress(Exception):
                    self.mac.remove_tag(eui)
            raise
        self._tags[eui] = rec
        return self._tag_out(eui)

    async def update_tag(self, eui: str, **changes: Any) -> dict[str, Any]:
        from .api import ApiError

        rec = self._tags.get(eui)
        if rec is None:
            raise ApiError(404, "not_found", f"no tag {eui}; POST /v1/tags registers it")
        enabled = changes.get("enabled", rec.enabled)
        rate = changes.get("rate_hz", rec.rate_hz)
        if self.mac is not None:
            if rec.enabled and not enabled:
                self.mac.remove_tag(eui)
                self._tag_removed(eui)
            elif enabled and (not rec.enabled or rate != rec.rate_hz):
                # add_tag re-rates a tag the MAC knows and reserves afresh one it timed out
                self._assignment_changed(self._mac_call(self.mac.add_tag, eui, rate))
        changes.setdefault("registered", True)
        self._tags[eui] = await self._db(self.store.update_tag, eui, **changes)
        if not enabled and self.pipeline is not None:
            self.pipeline.forget(eui)
        return self._tag_out(eui)

    async def delete_tag(self, eui: str) -> None:
        from .api import ApiError

        if eui not in self._tags:
            raise ApiError(404, "not_found", f"no tag {eui}")
        if self.mac is not None:
            self.mac.remove_tag(eui)  # a no-op for a tag the MAC does not know
        await self._db(self.store.delete_tag, eui)
        self._tags.pop(eui, None)
        self._assign.pop(eui, None)
        if self.pipeline is not None:
            self.pipeline.forget(eui)

    # -- views -------------------------------------------------------------------------------------

    def array_info(self) -> dict[str, Any]:
        s = self.config.setup
        return {
            "antennas": s.array.antennas.tolist(), "frequency_hz": s.array.frequency_hz,
            "wavelength_m": s.array.wavelength_m, "aperture_m": s.array.aperture_m,
            "fingerprint": s.array.fingerprint(),
            "room": {"min": list(s.room.min), "max": list(s.room.max), "tag_z": s.room.tag_z},
            "calibrated": self.bias is not None,
        }

    def hello_text(self, *, truth: bool) -> str:
        doc = {
            "type": "hello", "protocol": 1, "version": __version__,
            "server_time_us": self.pipeline.server_time_us(),
            "array": self.array_info(),
            "tags": [{"id": t["id"], "name": t["name"], "slot": t["slot"]} for t in
                     [self._tag_out(e) for e in self._tags] + self._unscheduled_out()],
            "truth": truth, "features": ["location", "status"] + (["truth"] if truth else []),
        }
        return plain_message(doc).render(0)

    def brief_status(self) -> dict[str, Any]:
        p = self.pipeline.status()
        return {
            "fixes_per_s": p["fixes_per_s"], "blinks_per_s": p["blinks_per_s"],
            "latency_us_p50": p["read_to_publish_us_p50"], "latency_us_p99": p["read_to_publish_us_p99"],
            "loop_lag_ms_p99": _ms(self.lag.summary.quantile(0.99)),
            "receivers_open": sum(1 for s in self.ports if s.stats.state == "open"),
            "receivers": len(self.ports), "tags": len(self.pipeline.tags),
        }

    def status(self) -> dict[str, Any]:
        lag = self.lag.summary
        ports = [s.status() for s in self.ports]
        return {
            "version": __version__,
            "uptime_s": round(time.time() - self._started_s, 3),
            "receivers": ports,
            "receivers_open": sum(1 for p in ports if p["state"] == "open"),
            "crc_errors": sum(p["decoder"].get("crc_errors", 0) for p in ports),
            "gateway": None if self.gateway is None else _safe(self.gateway.status),
            "pipeline": self.pipeline.status() if self.pipeline is not None else None,
            "event_loop_lag_ms": {"last": _ms(self.lag.last_s), "p50": _ms(lag.quantile(0.5)),
                                  "p99": _ms(lag.quantile(0.99)), "max": _ms(lag.max())},
            "mac": {"enabled": False} if self.mac is None else {"enabled": True, **_safe(self.mac.status)},
            "stream": self.hub.status(),
            "tags": {"known": len(self._tags), "assigned": len(self._assign)},
            "tasks": self.tasks.names(),
            "task_crashes": self.tasks.crashes,
            "loop_errors": {name: c.value for name, c in self._loop_errors.items()},
        }

    def metrics_text(self) -> str:
        extra: list[tuple[str, dict[str, str], float]] = []
        counts: list[tuple[str, dict[str, str], float]] = []
        m = self.metrics

        def count(name: str, help_text: str, labels: dict[str, str], v: float) -> None:
            m.describe(name, help_text)
            counts.append((name, labels, v))

        def gauge(name: str, help_text: str, labels: dict[str, str], v: float) -> None:
            m.describe(name, help_text)
            extra.append((name, labels, v))

        for s in self.ports:
            st = s.stats
            lbl = {"port": st.name}
            gauge("xrloc_port_open", "1 while the receiver port is open", lbl, 1.0 if st.state == "open" else 0.0)
            count("xrloc_port_bytes_total", "Bytes read from the port", lbl, st.bytes)
            count("xrloc_port_frames_total", "MIN frames decoded from the port", lbl, st.frames)
            count("xrloc_port_losses_total", "Times the open port was lost", lbl, st.losses)
            count("xrloc_port_handler_errors_total", "Frame handlers that raised", lbl, st.handler_errors)
            for k, v in s.decoder_stats().items():
                count(f"xrloc_port_min_{k}_total", f"MIN decoder {k.replace('_', ' ')}, over all sessions",
                      lbl, v)
        gauge("xrloc_stream_clients", "WebSocket stream clients connected", {}, len(self.hub))
        gauge("xrloc_tags_known", "Tags in the state store", {}, len(self._tags))
        gauge("xrloc_tags_assigned", "Tags holding a MAC slot assignment", {}, len(self._assign))
        if self.pipeline is not None:
            gauge("xrloc_filters", "Per-tag filters running", {}, len(self.pipeline.tags))
            for k, v in self.pipeline.assembler.stats.as_dict().items():
                count(f"xrloc_assembly_{k}_total", f"Blink assembler: {k.replace('_', ' ')}", {}, v)
        lag = self.lag.summary
        gauge("xrloc_event_loop_lag_max_seconds", "Largest recent event-loop lateness", {},
              0.0 if lag.count == 0 else lag.max())
        if self.mac is not None:
            for k, v in _safe(self.mac.status).items():
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    if k in MAC_COUNTS:
                        count(f"xrloc_mac_{k}_total", f"MAC: {k.replace('_', ' ')}", {}, v)
                    else:
                        gauge(f"xrloc_mac_{k}", f"MAC: {k.replace('_', ' ')}", {}, v)
        return m.render(extra, counts)


class StoreFirstGateway:
    """The gateway client as the MAC sees it: each transmit first waits for the store writes the
    daemon queued before it. So an assignment is on disk before a tag hears it, and a daemon killed
    with ``kill -9`` and restarted knows every slot a tag may hold. Everything else is the gateway's."""

    def __init__(self, gateway: Any, writes_committed: Callable[[], Any]) -> None:
        object.__setattr__(self, "_gateway", gateway)
        object.__setattr__(self, "_writes_committed", writes_committed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._gateway, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._gateway, name, value)  # e.g. the MAC's on_packet

    async def transmit(self, packet: bytes, **kw: Any) -> Any:
        await self._writes_committed()
        return await self._gateway.transmit(packet, **kw)


def serving_line(d: Daemon) -> str:
    """``xrloc 0.1.0 serving on http://127.0.0.1:8000/ (6 of 6 receivers open, MAC on)``."""
    n_open = sum(1 for s in d.ports if s.stats.state == "open")
    return (f"xrloc {__version__} serving on {d.url} ({n_open} of {len(d.ports)} receivers open, "
            f"MAC {'on' if d.mac is not None else 'off'})")


def _listen(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port``; :class:`XrlocError` saying what to do when it fails."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise XrlocError(f"cannot listen on {host!r}: {exc.strerror} (check server.host)") from None
    family, stype, proto, _, addr = infos[0]
    sock = socket.socket(family, stype, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(LISTEN_BACKLOG)
    except OSError as exc:
        sock.close()
        hint = " (another xrloc running? choose another server.port or --port)" \
            if exc.errno == errno.EADDRINUSE else ""
        raise XrlocError(f"cannot listen on {host}:{port}: {exc.strerror}{hint}") from None
    sock.set_inheritable(True)
    return sock


def _safe(fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    try:
        return dict(fn())
    except Exception as exc:  # a status view must never take /v1/status down
        return {"error": str(exc)}


def _ms(v: float) -> float | None:
    return None if math.isnan(v) else round(v * 1e3, 3)


def _log_failure(fut: Any) -> None:
    exc = fut.exception()
    if exc is not None:
        log.error("state store write failed: %s", exc, exc_info=exc)


# -- CLI -------------------------------------------------------------------------------------------

def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=DEFAULT_CONFIG_PATH, metavar="FILE",
                        help=f"daemon configuration (default {DEFAULT_CONFIG_PATH})")
    parser.add_argument("--host", help="override server.host")
    parser.add_argument("--port", type=int, help="override server.port")
    parser.add_argument("--state-dir", help="override server.state_dir")
    parser.add_argument("--dispatch", choices=("inline", "pool"), help="override server.dispatch")


async def run_until_signalled(daemon: Daemon, on_ready: Callable[[Daemon], None] | None = None,
                              stop: asyncio.Event | None = None) -> None:
    """Start ``daemon``, wait for SIGINT/SIGTERM, ``stop`` (when given) or a crashed web server; stop it."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event() if stop is None else stop
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await daemon.start()
        if on_ready is not None:
            on_ready(daemon)
        while not stop.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), 0.5)
            if daemon._web is not None and daemon._web.should_exit:
                break
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await daemon.stop()


def apply_overrides(config: DaemonConfig, args: argparse.Namespace) -> DaemonConfig:
    import dataclasses

    srv = config.server
    changes = {k: v for k, v in (("host", args.host), ("port", args.port), ("state_dir", args.state_dir),
                                 ("dispatch", args.dispatch)) if v is not None}
    if not changes:
        return config
    return dataclasses.replace(config, server=dataclasses.replace(srv, **changes))


def run(args: argparse.Namespace) -> int:
    from .config import load_config

    config = apply_overrides(load_config(args.config), args)
    os.makedirs(config.server.state_dir, exist_ok=True)

    def ready(d: Daemon) -> None:
        # printed, not logged: the default log level (WARNING) must not hide where xrloc serves
        print(serving_line(d), flush=True)
        shut = [s.stats.name for s in d.ports if s.stats.state != "open"]
        if shut:
            log.warning("%d of %d receivers open (%s not yet: retrying, see /v1/status)",
                        len(d.ports) - len(shut), len(d.ports), ", ".join(shut))

    asyncio.run(run_until_signalled(Daemon(config), ready))
    return 0
