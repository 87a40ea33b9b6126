"""The daemon: the application object that wires xrloc's parts and runs their lifecycle.

:class:`Daemon` builds every part in its constructor (no I/O): the receiver port supervisors, the
pipeline, the MAC and its gateway client (when a gateway is configured), and the services the API
serves (tags, calibration, status, stream). The parts do the work; the daemon only connects their
callbacks and owns the order of things (uvicorn's ``serve -> startup -> main loop -> shutdown``):

* :meth:`Daemon.start` opens the state store, loads tags, slots and the calibration, compiles the
  filter kernels, then starts the loop-lag probe, the MAC (restoring every persisted assignment),
  one supervisor per receiver, the assembly timer, the periodic loops (:meth:`Daemon.every`) and
  last the web server;
* :meth:`Daemon.stop` tears everything down in reverse order.

The main loop (signals) is :func:`server.serve.run_until_signalled`; demo-only wiring (the
emulator's ground truth on the stream) is in :mod:`server.demo`, beside the daemon.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import threading
import time
import zlib
from typing import Any, Callable

import numpy as np

from xrloc_core import calibration
from xrloc_core.filter import TagFilter
from xrloc_core.frames import Placement, frame_maps
from xrloc_core.measurement import Measurement
from xrloc_core.model import expected_phase, expected_toa
from xrloc_core.wire.assembler import BlinkAssembler
from xrloc_core.wire.receive import ReceiverChannel

from .api import create_app
from .calibration_service import CalibrationService
from .config import DaemonConfig
from .gateway import GatewayClient
from .mac import MacController, config_from_options
from .metrics import LoopLagMonitor, Metrics
from .mqtt_publisher import MqttPublisher
from .pipeline import Pipeline
from .ports import PortSupervisor
from .services import Services
from .site import ZoneService
from .status import StatusService
from .store import Store
from .stream import WATCH_PERIOD_S, StreamHub, StreamService, StreamSettings, plain_message
from .stream_messages import PROTOCOL
from .tags import StoreFirstGateway, TagService
from .tasks import LoopErrors, TaskSet, every, how_it_ended
from .web import WebServer

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 1.0
"""Status messages on the stream, for the viewer's panel."""
PROVISIONAL_FORGET_S = 10.0
"""A tag localized under its report address (not joined) and unheard this long is dropped: it joined
under another address, or left. Bounds what unknown blinks can hold."""
STAGE_CLOCK_PERIOD_S = 1.0
"""How often the CPU-by-stage clock re-measures its own cost (16 readings, some 30 us)."""
ASSEMBLY_DEAD_AFTER = 3
"""Blinks of a tag a receiver may miss in a row before the assembler stops waiting for it: a receiver
blocked for one tag then costs three assembly timeouts, not one per blink. One late report (a
receiver that fell behind after a scheduling stall) makes it waited for again."""
FIRST_OPEN_WAIT_S = 1.0
"""Start-up waits this long for the receivers' first open attempts (a tty opens in milliseconds, in
its own thread), so that the serving line and the first /v1/status tell how many are open; a
receiver still opening after that is reported as not yet open and keeps being tried."""
ASSEMBLY_YIELDS = 3
"""Loop iterations between a blink's deadline and its expiry: one for the ports' readiness to be
polled, one for their data_received, one for the pipeline's per-iteration assembly."""


def tag_seed(seed: int, tag: str) -> int:
    """The filter seed of ``tag`` in a daemon seeded with ``seed``: the same in every process
    (``hash(str)`` is randomised per process, CRC-32 is not)."""
    return seed * 1_000_003 + zlib.crc32(tag.encode("utf-8")) % 1_000_003


class Daemon:
    """One running xrloc. ``filter_factory(tag)`` overrides the per-tag filter (tests, benchmarks);
    ``seed`` makes the filters reproducible."""

    def __init__(self, config: DaemonConfig, *, filter_factory: Callable[[str], Any] | None = None,
                 seed: int | None = None) -> None:
        self.config = config
        self._filter_factory = filter_factory
        self._seed = seed
        cfg = config
        self.metrics = Metrics()
        self.hub = StreamHub(lambda perf_ns=None: self.pipeline.server_time_us(perf_ns),
                             tag_z_sigma_m=cfg.stream.tag_z_sigma_m)
        self.tasks = TaskSet("xrloc", on_essential_end=self._essential_ended)
        self.failed = asyncio.Event()
        """Set when an essential task ended while running (:attr:`failure` says which): the main
        loop then stops the daemon with a failure status."""
        self.failure: str | None = None
        self.ticks = 0
        """Rounds of the assembly timer: the pipeline's heartbeat, read by :meth:`health`."""
        self._health_marks = (-1, -1)
        self.lag = LoopLagMonitor(self.metrics)
        self.loop_errors = LoopErrors(self.metrics)
        self.store: Store | None = None

        # the ingest path: ports -> pipeline -> filters -> hub
        self.tags = TagService(join=cfg.mac.join)
        self.pipeline = Pipeline(
            cfg.setup,
            assembler=BlinkAssembler(cfg.setup.array.n, cfg.assembly_timeout_s, dead_after=ASSEMBLY_DEAD_AFTER),
            filter_factory=self._make_filter, hub=self.hub, metrics=self.metrics,
            dispatch=cfg.server.dispatch, pool_workers=cfg.server.pool_workers,
            tag_name=self.tags.name_of, observe=self._observe)
        self.ports = [
            PortSupervisor(f"rx{i}", rc.port, rc.baudrate, self.pipeline.timed_decoder(ReceiverChannel(f"rx{i}")),
                           lambda report, read_ns, i=i: self.pipeline.report_received(i, report, read_ns),
                           on_state=lambda name, state, i=i: self._port_state(i, state),
                           seed=None if seed is None else seed + i)
            for i, rc in enumerate(cfg.receivers)]

        # the MAC, when a gateway is configured; its downlinks wait for the store (StoreFirstGateway)
        self.gateway: GatewayClient | None = None
        self.mac: MacController | None = None
        if cfg.gateway is not None:
            self.gateway = GatewayClient(cfg.gateway.port, baudrate=cfg.gateway.baudrate)
            self.mac = MacController(StoreFirstGateway(self.gateway, self.tags.writes_committed),
                                     config_from_options(dict(cfg.mac.options), cfg.mac.join),
                                     on_assignment=self.tags.assignment_changed, on_removed=self.tags.tag_removed,
                                     allow_join=self.tags.allow_join)
        self.tags.bind(self.pipeline, self.mac)
        self.tags.on_event = self.hub.tag_event
        self.hub.tag_name = self.tags.display_name

        # the services the API serves
        self.calibration = CalibrationService(cfg, self.pipeline, self.hub, self.tasks)
        self.status = StatusService(cfg, metrics=self.metrics, lag=self.lag, ports=self.ports,
                                    pipeline=self.pipeline, hub=self.hub, tags=self.tags, tasks=self.tasks,
                                    loop_errors=self.loop_errors, mac=self.mac, gateway=self.gateway)
        token = cfg.server.api_token if cfg.server.stream_token else ""
        self.stream = StreamService(
            self.hub, self.tasks, self.status.hello, tags=self.status.stream_tags,
            settings=StreamSettings(send_timeout_s=cfg.stream.send_timeout_s,
                                    max_clients=cfg.server.max_stream_clients, token=token,
                                    tag_z_sigma_m=cfg.stream.tag_z_sigma_m),
            frames=frame_maps(Placement(cfg.stream.origin, cfg.stream.yaw_deg)))
        # zones and the broker (both optional): listeners on the stream hub's publishing path
        self.zones = ZoneService(cfg.zones, self.hub)
        self.tags.zones_of = self.zones.zones_of
        self.status.sections["zones"] = self.zones.status
        self.mqtt: MqttPublisher | None = None
        if cfg.mqtt is not None:
            self.mqtt = MqttPublisher(cfg.mqtt, hello=self.mqtt_hello, status=self.status.brief,
                                      server_time_us=self.pipeline.server_time_us, zones_of=self.zones.zones_of,
                                      tag_name=self.tags.display_name, seed=seed)
            self.hub.listeners.append(self.mqtt.listen)
            self.status.sections["mqtt"] = self.mqtt.status
        self.web = WebServer(create_app(Services(tags=self.tags, calibration=self.calibration, status=self.status,
                                                 stream=self.stream, server=cfg.server)),
                             cfg.server.host, cfg.server.port)

        self._periodic: list[tuple[str, float, Callable[[], Any]]] = []
        self._running = False
        self._frozen = False
        self.every("status-stream", STATUS_PERIOD_S, self._publish_status)
        self.every("stream-watch", WATCH_PERIOD_S, self.stream.watch)
        if self.mac is not None:
            self.mac.reports_seen = self._reports_seen
            self.every("provisional-tags", PROVISIONAL_FORGET_S / 2,
                       lambda: self.pipeline.forget_silent(self.tags.provisional, PROVISIONAL_FORGET_S))
        self.every("stage-clock", STAGE_CLOCK_PERIOD_S, self.pipeline.stages.calibrate)

    @property
    def url(self) -> str:
        """Where the API serves, once started (``http://127.0.0.1:8000/``)."""
        return self.web.url

    @property
    def port(self) -> int:
        return self.web.port

    @property
    def bias(self) -> Any:
        """The hardware bias in use (``None``: uncalibrated); the calibration service changes it."""
        return self.pipeline.bias

    def health(self, lag_limit_s: float) -> str | None:
        """What is wrong, or ``None``: the watchdog's check, called every few seconds. Healthy means
        no essential task ended, the event loop was never later than ``lag_limit_s`` since the last
        call, and both the assembly timer (the pipeline's clock) and the lag probe ran since then."""
        if self.failure is not None:
            return self.failure
        if not self._running:
            return "not running"
        peak = self.lag.take_peak()
        marks = (self.ticks, self.lag.probes)
        last, self._health_marks = self._health_marks, marks
        if peak > lag_limit_s:
            return f"event loop lag {peak:.1f} s"
        if marks[0] == last[0]:
            return "the assembly timer has not run since the last check"
        if marks[1] == last[1]:
            return "the loop-lag probe has not run since the last check"
        return None

    def every(self, name: str, period_s: float, step: Callable[[], Any]) -> None:
        """Run ``step()`` every ``period_s`` as the task ``name`` while the daemon runs (from
        :meth:`start`, or now if it runs). A step that raises is counted (``loop_errors``) and
        logged, and the loop carries on."""
        self._periodic.append((name, period_s, step))
        if self._running:
            self._spawn_periodic(name, period_s, step)

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self) -> None:
        """Bring everything up; raises :class:`XrlocError` (and cleans up) if something cannot start."""
        self.status.started()
        try:
            await self._start()
        except BaseException:
            await self.stop()
            raise

    async def _start(self) -> None:
        cfg = self.config
        store = self.store = await asyncio.to_thread(Store.open, cfg.server.state_dir)
        restored = await self.tags.load(store)
        self.pipeline.set_bias(await self._load_bias(store))
        await self.calibration.start(store)
        self.pipeline.start()
        await _in_daemon_thread(self._warm_up, "xrloc-warm-up")
        self.failure = None
        self.failed.clear()
        self._running = True
        self.tasks.spawn("loop-lag", self.lag.run(), essential=True)
        if self.mac is not None:
            self.mac.restore(restored)
            await self.mac.start()  # starts the gateway client too
        for i, sup in enumerate(self.ports):
            self.tasks.spawn(f"port:rx{i}", sup.run(), essential=True)
        await self._first_opens(FIRST_OPEN_WAIT_S)
        self.tasks.spawn("assembly-timer", self._assembly_timer(), essential=True)
        for name, period_s, step in self._periodic:
            self._spawn_periodic(name, period_s, step)
        if self.mqtt is not None:
            self.mqtt.start(self.tasks)
        await self.web.start(self.tasks)
        # Everything built so far (web stack, numba, tables) lives as long as the daemon: keep it out
        # of the collector's full scans, which would otherwise stall the loop for tens of ms.
        gc.collect()
        gc.freeze()
        self._frozen = True

    async def _first_opens(self, timeout_s: float) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while any(s.stats.state in ("closed", "opening") for s in self.ports) and loop.time() < end:
            await asyncio.sleep(0.01)

    async def stop(self) -> None:
        """Stop in reverse order; safe to call twice or after a failed start."""
        self._running = False
        if self.mqtt is not None:
            await self.mqtt.goodbye()  # "offline" on the status topic before the connection closes
        await self.web.stop()  # uvicorn closes its sockets and connections before anything is cancelled
        await self.tasks.close()
        if self.mac is not None:
            try:
                await self.mac.stop()  # stops the gateway client too
            except Exception as exc:
                log.error("MAC did not stop cleanly: %s", exc, exc_info=exc)
        await self.pipeline.close()
        self.calibration.close()  # its flush task has ended: an idle thread and the database
        if self.store is not None:
            self.calibration.store = None
            await asyncio.to_thread(self.store.close)
            self.store = None
        if self._frozen:  # an embedding process (tests, the demo) gets its memory back
            gc.unfreeze()
            self._frozen = False

    # -- wiring ------------------------------------------------------------------------------------

    async def _load_bias(self, store: Store) -> Any:
        """The hardware bias: from the [calibration] file, else the store's active calibration."""
        cfg = self.config
        if cfg.calibration_file is not None:
            bias = await asyncio.to_thread(calibration.load_calibration, cfg.calibration_file, cfg.setup.array)
            log.info("using calibration %s", cfg.calibration_file)
            return bias
        rec = await store.call(store.active_calibration, cfg.setup.array.fingerprint())
        if rec is None:
            log.info("no calibration for this array: PDoA carries the raw hardware bias (run xrloc calibrate)")
            return None
        cal = calibration.calibration_from_toml(rec.toml, cfg.setup.array, f"stored calibration #{rec.id}")
        log.info("using stored calibration #%d", rec.id)
        return cal.bias

    def _make_filter(self, tag: str) -> Any:
        if self._filter_factory is not None:
            return self._filter_factory(tag)
        seed = None if self._seed is None else tag_seed(self._seed, tag)
        return TagFilter(self.config.setup, bias=self.pipeline.bias, seed=seed, tag=tag)

    def _warm_up(self) -> None:
        """Compile (or load from the numba cache) the filter kernels before the first real blink,
        so that the first fix does not stall the event loop for seconds."""
        s = self.config.setup
        bias = self.pipeline.bias
        p = np.array([[(s.room.min[0] + s.room.max[0]) / 2, (s.room.min[1] + s.room.max[1]) / 2, s.room.tag_z]])
        toa = expected_toa(p, s.array.antennas, bias)[0]
        ph = expected_phase(p, s.array.antennas, s.array.wavelength_m, bias)[0]
        t0 = time.perf_counter()
        f = self._make_filter("warm-up")
        for k in range(3):
            f.update(Measurement("warm-up", k, 0.01 * k, toa + 0.01 * k, ph))
        log.info("filter kernels ready in %.2f s", time.perf_counter() - t0)

    def _observe(self, m: Measurement) -> None:
        if self.mac is not None:
            # the slot monitor works on the receivers' time base (m.t), not the host clock
            self.mac.observe_blink(int(m.tag), m.seq, m.t)

    def _reports_seen(self) -> tuple[int, int]:
        """(compact, extended) reports from all receivers so far: the MAC's short-id width follows."""
        compact = sum(p.channel.kinds["compact"] for p in self.ports)
        extended = sum(p.channel.kinds["extended"] for p in self.ports)
        return compact, extended

    def _port_state(self, rx: int, state: str) -> None:
        # only a port that was open and went away is waited for no more; one still opening at
        # start-up is expected to deliver, and its first report would come too late to revive it
        if state == "backoff":
            self.pipeline.receiver_lost(rx)

    # -- background loops --------------------------------------------------------------------------

    def _spawn_periodic(self, name: str, period_s: float, step: Callable[[], Any]) -> None:
        self.tasks.spawn(name, every(period_s, step, lambda exc: self.loop_errors(name, exc)), essential=True)

    def _essential_ended(self, name: str, exc: BaseException | None) -> None:
        if not self._running or self.failure is not None:
            return  # stopping: every task ends now
        self.failure = f"task {name} {how_it_ended(exc)}"
        log.error("%s; stopping with a failure status", self.failure)
        self.failed.set()

    async def _assembly_timer(self) -> None:
        timeout = self.config.assembly_timeout_s
        while True:
            self.ticks += 1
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
                self.loop_errors("assembly-timer", exc)
                await asyncio.sleep(timeout)  # a persistent failure must not spin the loop

    def mqtt_hello(self) -> dict[str, Any]:
        """The retained ``hello`` of this module on the broker (docs/hub.md)."""
        cfg = self.config
        assert cfg.mqtt is not None
        return {"type": "hello", "protocol": PROTOCOL, "module": cfg.mqtt.module,
                "version": self.status.hello()["version"], "server_time_us": self.pipeline.server_time_us(),
                "frame": "array", "array": self.status.array(),
                "site": None if cfg.site is None else cfg.site.as_dict(),
                "zones": self.zones.describe(), "max_rate_hz": cfg.mqtt.max_rate_hz or None,
                "stream": "/v1/stream"}

    def _publish_status(self) -> None:
        if len(self.hub):
            self.hub.publish("status", "", plain_message({"type": "status", **self.status.brief()}))


async def _in_daemon_thread(fn: Callable[[], Any], name: str) -> Any:
    """``fn()`` in a daemon thread of its own, awaited. Unlike ``asyncio.to_thread`` a stop that
    cancels the wait (SIGTERM during a first, minute-long kernel compilation) does not have to wait
    for ``fn``: the interpreter's exit leaves a daemon thread behind, not the default executor."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[Any] = loop.create_future()

    def settle(ok: bool, value: Any) -> None:
        if not fut.done():
            fut.set_result(value) if ok else fut.set_exception(value)

    def target() -> None:
        try:
            result, ok = fn(), True
        except BaseException as exc:
            result, ok = exc, False
        try:
            loop.call_soon_threadsafe(settle, ok, result)
        except RuntimeError:  # the loop is closed: nobody waits any more
            pass

    threading.Thread(target=target, name=name, daemon=True).start()
    return await fut
