"""``xrloc hub``: several modules merged into one site, served as the same stream (docs/hub.md).

The hub needs only the broker. It subscribes to each module's ``hello``, ``status``,
``tags/+/location`` and ``events`` (:mod:`server.mqtt_publisher` writes them), carries every fix
into the site frame with the module's pose (the hub config's, else the ``[site]`` the module
announces in its retained hello), fuses the estimates of a tag that several modules see
(:class:`xrloc_core.fusion.TagTrack`: by covariance, the better one alone when they disagree, a glide
at handover) and publishes the result on its own :class:`~server.stream.StreamHub`. The stream
endpoint, its protocol ``xrloc/1``, subscriptions, frames, clock sync and encodings are the
daemon's own code (:class:`~server.stream.StreamService`), so every client works against a hub
unchanged; the site frame plays the array frame's part (``frame=array`` is the site frame, the
engine frames apply the hub's ``[stream]`` placement).

Times: each module's clock is mapped onto the hub's by a :class:`~xrloc_core.clockmap.ClockMap`
fed with (the module's ``sent_us``, the hub's receive time) of every location: the floor of their
difference is the clocks' offset plus the smallest broker delay. A fix's ``t_us`` on the hub's
stream is its measurement time on the hub's clock; its ``latency_us`` runs from the module's read
of the blink to the hub's send (less the smallest broker delay, which no clock can see).

Modules: ``online`` while their status comes (every second), ``offline`` when the status says so
(their last will, or a clean stop), ``stale`` after ``[hub] module_timeout_s`` of silence;
estimates of a module that is not online are dropped from the fusion at once.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from typing import Any

import orjson

from xrloc_core import __version__
from xrloc_core.clockmap import ClockMap
from xrloc_core.frames import Placement, frame_maps
from xrloc_core.fusion import Fused, Pose, TagTrack, to_site

from .hub_api import create_hub_app
from .hub_config import HubConfig, load_hub_config
from .logs import LogOnce
from .metrics import LoopLagMonitor, Metrics
from .mqtt import MqttClient, Supervisor
from .mqtt_publisher import MqttPublisher
from .site import ZoneService
from .stream import WATCH_PERIOD_S, StreamHub, StreamService, StreamSettings, plain_message
from .stream_messages import PROTOCOL, FixMessage
from .tasks import LoopErrors, TaskSet, every, how_it_ended
from .web import WebServer

log = logging.getLogger(__name__)

STATUS_PERIOD_S = 1.0
CHECK_PERIOD_S = 0.25
"""How often module silence is looked for: a stale module leaves the fusion within this of its timeout."""
FORGET_S = 30.0
"""A tag no module has reported for this long leaves the hub: the stream's ``lost`` came long before
(after half a second), ``left`` follows here (a module's own ``left`` drops only its estimate)."""
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def local_id(module: str, tag: str) -> str:
    """A tag's id at the hub: its EUI-64 as the modules give it, but a waiting tag's report address
    (``addr-N``, before it joined a module's MAC) is that module's alone: ``addr-N@module``."""
    return f"{tag}@{module}" if tag.startswith("addr-") else tag


class HubFixMessage(FixMessage):
    """A fused ``location``: the stream's fields, plus ``modules`` (those fused into it) and
    ``source`` (the module whose fix made it, and that fix's ``seq``)."""

    __slots__ = ("modules", "source", "source_seq")

    def __init__(self, *args: Any, modules: tuple[str, ...], source: str, source_seq: int, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.modules = modules
        self.source = source
        self.source_seq = source_seq

    def doc(self, fmap: Any) -> dict[str, Any]:
        d = super().doc(fmap)
        d["modules"] = list(self.modules)
        d["source"] = {"module": self.source, "seq": self.source_seq}
        return d


@dataclass
class ModuleState:
    """What the hub knows of one module."""

    name: str
    configured: Pose | None
    pose: Pose | None = None
    pose_source: str | None = None
    fmap: Any = None
    state: str = "unknown"
    hello: dict[str, Any] | None = None
    last_status: dict[str, Any] | None = None
    last_seen: float = 0.0
    clock: ClockMap = field(default_factory=ClockMap)
    offset_us: float = 0.0
    fixes: int = 0
    events: int = 0
    bad_messages: int = 0
    no_pose: int = 0
    late: int = 0

    def set_pose(self, pose: Pose | None, source: str | None) -> None:
        self.pose, self.pose_source = pose, source
        self.fmap = None if pose is None else pose.frame_map()

    def view(self, now: float) -> dict[str, Any]:
        st = self.last_status or {}
        return {"name": self.name, "state": self.state, "pose": None if self.pose is None else self.pose.as_dict(),
                "pose_source": self.pose_source,
                "last_seen_s": None if not self.last_seen else round(now - self.last_seen, 3),
                "fixes": self.fixes, "events": self.events, "bad_messages": self.bad_messages,
                "fixes_without_pose": self.no_pose, "late_fixes": self.late,
                "clock_offset_ms": round(self.offset_us / 1000.0, 3), "clock": self.clock.status(),
                "version": (self.hello or {}).get("version"),
                "status": {k: st.get(k) for k in ("fixes_per_s", "latency_us_p50", "latency_us_p99", "receivers_open",
                                                  "tags") if k in st}}


class Hub:
    """The hub application object: builds its parts in the constructor (no I/O), runs them between
    :meth:`start` and :meth:`stop`."""

    def __init__(self, config: HubConfig) -> None:
        self.config = config
        cfg = config
        self.tasks = TaskSet("xrloc-hub", on_essential_end=self._essential_ended)
        self.failure: str | None = None
        """Set when an essential task (the web server) ended while running: the hub then stops
        with exit status 1 (``Restart=on-failure`` restarts it)."""
        self.failed = asyncio.Event()
        self._running = False
        self.metrics = Metrics()
        self.lag = LoopLagMonitor(self.metrics)
        self.loop_errors = LoopErrors(self.metrics)
        self._warn = LogOnce(log)
        self.hub = StreamHub(tag_z_sigma_m=cfg.stream.tag_z_sigma_m)
        self.hub.tag_name = lambda tag: self.names.get(tag, "")
        self.modules: dict[str, ModuleState] = {}
        for m in cfg.modules:
            st = self.modules[m.name] = ModuleState(m.name, m.pose)
            st.set_pose(m.pose, "config" if m.pose is not None else None)
        self.tracks: dict[str, TagTrack] = {}
        self.names: dict[str, str] = {}
        """Tag names as the modules' tag events give them."""
        self._seq: dict[str, int] = {}
        self.fused = 0
        self.fused_multi = 0
        self.forgotten = 0
        self.unknown_topics = 0
        self._started_s = time.time()
        self._frozen = False
        prefix = cfg.mqtt.prefix
        self._plen = len(prefix.split("/"))
        self.zones = ZoneService(cfg.zones, self.hub)
        token = cfg.server.api_token if cfg.server.stream_token else ""
        self.stream = StreamService(
            self.hub, self.tasks, self.hello, tags=self.stream_tags,
            settings=StreamSettings(send_timeout_s=cfg.stream.send_timeout_s, max_clients=cfg.server.max_stream_clients,
                                    token=token, tag_z_sigma_m=cfg.stream.tag_z_sigma_m),
            frames=frame_maps(Placement(cfg.stream.origin, cfg.stream.yaw_deg)))
        self.subscriber = Supervisor("hub subscriber", self._subscriber_client, self._subscribe)
        self.publisher: MqttPublisher | None = None
        if cfg.publish:
            self.publisher = MqttPublisher(cfg.mqtt, hello=self.mqtt_hello, status=self.brief,
                                           server_time_us=self.hub.server_time_us, zones_of=self.zones.zones_of,
                                           tag_name=self.hub.tag_name)
            self.hub.listeners.append(self.publisher.listen)
        self.web = WebServer(create_hub_app(self), cfg.server.host, cfg.server.port)

    @property
    def url(self) -> str:
        return self.web.url

    # -- lifecycle -----------------------------------------------------------------------------------

    async def start(self) -> None:
        self._started_s = time.time()
        self._running = True
        try:
            self.tasks.spawn("loop-lag", self.lag.run())
            self.tasks.spawn("mqtt-subscriber", self.subscriber.run())
            if self.publisher is not None:
                self.publisher.start(self.tasks)
            for name, period, step in (("status-stream", STATUS_PERIOD_S, self._publish_status),
                                       ("stream-watch", WATCH_PERIOD_S, self.stream.watch),
                                       ("module-check", CHECK_PERIOD_S, self.check_modules)):
                self.tasks.spawn(name, every(period, step, lambda exc, name=name: self.loop_errors(name, exc)))
            await self.web.start(self.tasks)
        except BaseException:
            await self.stop()
            raise
        # as the daemon: what lives as long as the hub stays out of the collector's full scans
        gc.collect()
        gc.freeze()
        self._frozen = True

    def _essential_ended(self, name: str, exc: BaseException | None) -> None:
        if not self._running or self.failure is not None:
            return  # stopping: every task ends now
        self.failure = f"task {name} {how_it_ended(exc)}"
        log.error("%s; stopping with a failure status", self.failure)
        self.failed.set()

    async def stop(self) -> None:
        self._running = False
        if self.publisher is not None:
            await self.publisher.goodbye()
        await self.web.stop()
        await self.tasks.close()
        if self._frozen:
            gc.unfreeze()
            self._frozen = False

    # -- the broker ------------------------------------------------------------------------------------

    def _subscriber_client(self) -> MqttClient:
        return MqttClient(self.config.mqtt, f"xrloc-hub-{self.config.mqtt.module}-in", on_message=self.message)

    async def _subscribe(self, client: MqttClient) -> None:
        p = self.config.mqtt.prefix
        topics = []
        for name in self.modules:
            topics += [(f"{p}/{name}/hello", 1), (f"{p}/{name}/status", 1), (f"{p}/{name}/events", 1),
                       (f"{p}/{name}/tags/+/location", 0)]
        await client.subscribe(topics)
        await client.lost  # until the connection goes

    def message(self, topic: str, payload: bytes) -> None:
        """One message from the broker (called on the loop by the MQTT client)."""
        now_ns = time.perf_counter_ns()
        levels = topic.split("/")[self._plen:]
        mod = self.modules.get(levels[0]) if levels else None
        if mod is None or len(levels) < 2:
            self.unknown_topics += 1
            return
        try:
            doc = orjson.loads(payload) if payload else None
        except orjson.JSONDecodeError:
            doc = None
        kind = levels[1]
        if kind == "tags" and len(levels) == 4 and levels[3] == "location":
            if isinstance(doc, dict):
                try:
                    self._location(mod, local_id(mod.name, levels[2]), doc, now_ns)
                    return
                except (KeyError, TypeError, ValueError, IndexError) as exc:
                    self._warn(f"bad:{mod.name}", "module %s: bad location message skipped: %s", mod.name, exc)
            mod.bad_messages += 1
        elif kind == "status" and len(levels) == 2:
            if not isinstance(doc, dict):
                if payload:  # an empty retained message clears the topic: nothing to count
                    mod.bad_messages += 1
                return
            mod.last_status = doc
            if doc.get("state") == "offline":
                self._module_state(mod, "offline")
            else:
                mod.last_seen = now_ns * 1e-9
                self._module_state(mod, "online")
        elif kind == "hello" and len(levels) == 2:
            if not isinstance(doc, dict):
                if payload:
                    mod.bad_messages += 1
                return
            mod.hello = doc
            if mod.configured is None:
                site = doc.get("site")
                try:
                    mod.set_pose(Pose(**site) if isinstance(site, dict) else None, "hello" if site else None)
                except (TypeError, ValueError):
                    mod.bad_messages += 1
                    mod.set_pose(None, None)
        elif kind == "events" and len(levels) == 2:
            if not isinstance(doc, dict):
                mod.bad_messages += 1
                return
            mod.events += 1
            tag = doc.get("tag")
            if doc.get("type") == "tag" and isinstance(tag, str):
                tag = local_id(mod.name, tag)
                if isinstance(doc.get("name"), str) and doc["name"]:
                    self.names[tag] = doc["name"]  # the modules' names for their tags (joined, renamed)
                if doc.get("event") == "left":
                    self._drop(mod.name, tag)
                elif doc.get("event") == "identified" and isinstance(doc.get("was"), str):
                    self._identified(mod.name, tag, local_id(mod.name, doc["was"]))
        else:
            self.unknown_topics += 1

    def _module_state(self, mod: ModuleState, state: str) -> None:
        if state == mod.state:
            return
        prev, mod.state = mod.state, state
        if prev == "online" or state != "online":
            for tag in list(self.tracks):
                self._drop(mod.name, tag)
        if state != "online" or prev != "unknown":
            log.info("module %s: %s -> %s", mod.name, prev, state)

    def _identified(self, module: str, tag: str, was: str) -> None:
        """A module's waiting tag (localized under its report address ``was``) joined as ``tag``:
        the same track goes on under the new name, on the hub's stream too (an ``identified``
        event), unless the hub already follows ``tag`` (from another module), when the module's
        estimate under the old name is dropped."""
        old = self.tracks.get(was)
        if old is None:
            return
        if tag in self.tracks or set(old.latest) - {module}:
            old.drop(module)
            return
        self.tracks[tag] = self.tracks.pop(was)
        self._seq[tag] = self._seq.pop(was, 0)
        self.hub.tag_event("identified", tag, was=was)

    def _drop(self, module: str, tag: str) -> None:
        track = self.tracks.get(tag)
        if track is not None:
            track.drop(module)

    def check_modules(self, now: float | None = None) -> None:
        """Modules silent past ``[hub] module_timeout_s`` go stale (their estimates leave the fusion)."""
        now = time.perf_counter() if now is None else now
        limit = self.config.hub.module_timeout_s
        for mod in self.modules.values():
            if mod.state == "online" and now - mod.last_seen > limit:
                self._module_state(mod, "stale")
        # tags no module has reported for FORGET_S leave the hub (a `left` event, out of /v1/tags)
        t_s = self.hub.server_time_us(None) * 1e-6
        for tag in [k for k, t in self.tracks.items() if t.last is None or t_s - t.last.t_s > FORGET_S]:
            del self.tracks[tag]
            self._seq.pop(tag, None)
            self.forgotten += 1
            self.hub.tag_event("left", tag)

    # -- fixes -----------------------------------------------------------------------------------------

    def _location(self, mod: ModuleState, tag: str, doc: dict[str, Any], now_ns: int) -> None:
        if mod.fmap is None:
            mod.no_pose += 1
            self._warn(f"pose:{mod.name}", "module %s has no pose (give it one in [[modules]] or [site] on the "
                                           "module): its fixes are skipped", mod.name)
            return
        mod.last_seen = now_ns * 1e-9  # a location is a sign of life too (perf_counter is the monotonic clock)
        if mod.state != "online":  # (the status may come later)
            self._module_state(mod, "online")
        mod.fixes += 1
        recv_us = self.hub.server_time_us(now_ns)
        sent_us = int(doc["sent_us"])
        mapped_s = mod.clock.observe(sent_us * 1e-6, recv_us * 1e-6)
        off_us = mapped_s * 1e6 - sent_us
        mod.offset_us = off_us
        t_us = int(doc["t_us"]) + off_us
        est = to_site(mod.fmap, t_us * 1e-6, doc["pos"], doc["vel"], doc["cov"], str(doc.get("state", "tracking")),
                      doc.get("p_static"))
        if not (math.isfinite(est.x) and math.isfinite(est.y)):
            raise ValueError("position is not finite")
        track = self.tracks.get(tag)
        if track is None:
            h = self.config.hub
            track = self.tracks[tag] = TagTrack(gate=h.gate, timeout_s=h.tag_timeout_s, glide_s=h.glide_s,
                                                      hold_s=h.hold_s)
        fused = track.update(mod.name, est)
        if fused is None:
            mod.late += 1
            return
        latency_us = int(doc.get("latency_us") or 0)
        # the module read the blink latency_us before it sent; it sent (recv - sent - off) before now
        read_ns = now_ns - int((recv_us - (sent_us + off_us)) * 1000) - latency_us * 1000
        q = doc.get("quality") or {}
        self._publish(tag, fused, int(doc.get("seq", 0)), read_ns, q.get("receivers"), q.get("nlos"))

    def _publish(self, tag: str, f: Fused, source_seq: int, read_ns: int, receivers: Any, nlos: Any) -> None:
        e = f.estimate
        seq = self._seq[tag] = self._seq.get(tag, 0) + 1
        self.fused += 1
        if len(f.modules) > 1:
            self.fused_multi += 1
        msg = HubFixMessage(tag, seq, int(round(e.t_s * 1e6)), (e.x, e.y, e.z), (e.vx, e.vy, e.vz),
                            ((e.pxx, e.pxy), (e.pxy, e.pyy)), 0.0, e.state, e.p_static,
                            receivers if isinstance(receivers, int) else None,
                            nlos if isinstance(nlos, bool) else None, read_ns,
                            modules=f.modules, source=f.source, source_seq=source_seq)
        self.hub.publish("location", tag, msg)

    # -- views ------------------------------------------------------------------------------------------

    def site_array(self) -> dict[str, Any]:
        """The site as the stream's hello and ``/v1/array`` show an array: every module's antennas
        and a room spanning all rooms (site frame, metres), and the modules."""
        antennas: list[list[float]] = []
        lo, hi = [math.inf, math.inf], [-math.inf, -math.inf]
        tag_z = []
        for mod in self.modules.values():
            arr = (mod.hello or {}).get("array")
            if mod.fmap is None or not isinstance(arr, dict):
                continue
            for a in arr.get("antennas", []):
                antennas.append([round(v, 6) for v in mod.fmap.point(*a)])
            room = arr.get("room") or {}
            if "min" in room and "max" in room:
                (x0, y0), (x1, y1) = room["min"], room["max"]
                for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
                    p = mod.fmap.point(x, y, float(room.get("tag_z", 0.0)))
                    lo = [min(lo[0], p[0]), min(lo[1], p[1])]
                    hi = [max(hi[0], p[0]), max(hi[1], p[1])]
                    tag_z.append(p[2])
        room_doc = {"min": [round(v, 6) for v in lo], "max": [round(v, 6) for v in hi],
                    "tag_z": round(sum(tag_z) / len(tag_z), 6)} if tag_z else None
        return {"frame": "site", "antennas": antennas, "room": room_doc,
                "modules": [{"name": m.name, "state": m.state, "pose": None if m.pose is None else m.pose.as_dict()}
                            for m in self.modules.values()], "calibrated": None}

    def hello(self) -> dict[str, Any]:
        """The server's part of the stream's hello: the site in the array's place, tags."""
        return {"version": __version__, "role": "hub", "array": self.site_array(), "tags": self.stream_tags(),
                "zones": self.zones.describe()}

    def stream_tags(self) -> list[dict[str, Any]]:
        return [{"id": tag, "name": self.names.get(tag, ""), "slot": None,
                 "state": None if t.last is None else t.last.state}
                for tag, t in self.tracks.items()]

    def tag_views(self) -> list[dict[str, Any]]:
        """``/v1/tags``: every tag the hub fuses, its modules and its zone."""
        out = []
        for tag, t in self.tracks.items():
            e = t.last
            zones = self.zones.zones_of(tag)
            out.append({"id": tag, "name": self.names.get(tag, ""), "modules": list(t.modules), "reference": t.reference,
                        "seen_by": sorted(t.latest), "handovers": t.handovers,
                        "reference_switches": t.switches,
                        "state": None if e is None else e.state,
                        "pos": None if e is None else [round(e.x, 5), round(e.y, 5), round(e.z, 5)],
                        "t_us": None if e is None else int(e.t_s * 1e6), "fixes": self._seq.get(tag, 0),
                        "zone": zones[0] if zones else None, "zones": zones})
        return out

    def brief(self) -> dict[str, Any]:
        return {"role": "hub", "modules": {m.name: m.state for m in self.modules.values()},
                "tags": len(self.tracks), "fixes_per_s": None}

    def report(self) -> dict[str, Any]:
        """``/v1/status`` of the hub."""
        now = time.perf_counter()
        lag = self.lag.summary
        return {
            "version": __version__, "role": "hub", "uptime_s": round(time.time() - self._started_s, 3),
            "modules": [m.view(now) for m in self.modules.values()],
            "fusion": {"tags": len(self.tracks), "fixes": self.fused, "fused_from_several": self.fused_multi,
                       "handovers": sum(t.handovers for t in self.tracks.values()), "forgotten": self.forgotten},
            "mqtt": {"subscriber": {"broker": f"{self.config.mqtt.host}:{self.config.mqtt.port}",
                                    **self.subscriber.status(), "unknown_topics": self.unknown_topics},
                     "publisher": None if self.publisher is None else self.publisher.status()},
            "zones": self.zones.status(),
            "stream": self.hub.status(),
            "event_loop_lag_ms": {"p50": _ms(lag.quantile(0.5)), "p99": _ms(lag.quantile(0.99)), "max": _ms(lag.max())},
            "tasks": self.tasks.names(), "task_crashes": self.tasks.crashes, "loop_errors": self.loop_errors.as_dict(),
        }

    def mqtt_hello(self) -> dict[str, Any]:
        return {"type": "hello", "protocol": PROTOCOL, "module": self.config.mqtt.module, "role": "hub",
                "version": __version__, "server_time_us": self.hub.server_time_us(None), "frame": "site",
                "array": self.site_array(), "site": None, "zones": self.zones.describe(),
                "modules": [m.name for m in self.config.modules]}

    def _publish_status(self) -> None:
        if len(self.hub):
            lag = self.lag.summary
            self.hub.publish("status", "", plain_message({
                "type": "status", "role": "hub", "tags": len(self.tracks),
                "modules": {m.name: m.state for m in self.modules.values()},
                "loop_lag_ms_p99": _ms(lag.quantile(0.99))}))


def _ms(v: float) -> float | None:
    return None if math.isnan(v) else round(v * 1e3, 3)


# -- the command -----------------------------------------------------------------------------------------

def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, metavar="FILE", help="hub configuration (HUB.toml, docs/hub.md)")
    parser.add_argument("--host", help="override server.host")
    parser.add_argument("--port", type=int, help="override server.port")


async def run_hub(hub: Hub, on_ready=None, stop: asyncio.Event | None = None) -> int:
    """Serve until SIGINT/SIGTERM or ``stop`` (0) or until an essential task ends (1)."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event() if stop is None else stop
    for sig in SIGNALS:
        loop.add_signal_handler(sig, stop.set)
    try:
        await hub.start()
        if on_ready is not None:
            on_ready(hub)
        waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(hub.failed.wait())]
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()
    finally:
        for sig in SIGNALS:
            loop.remove_signal_handler(sig)
        await hub.stop()
    return 1 if hub.failure is not None else 0


def run(args: argparse.Namespace) -> int:
    import dataclasses

    config = load_hub_config(args.config)
    changes = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    if changes:
        config = dataclasses.replace(config, server=dataclasses.replace(config.server, **changes))

    def ready(h: Hub) -> None:
        m = config.mqtt
        print(f"xrloc hub {__version__} serving on {h.url} (stream {h.url.replace('http', 'ws')}v1/stream), "
              f"merging {', '.join(x.name for x in config.modules)} from {m.url} {m.prefix}/", flush=True)

    return asyncio.run(run_hub(Hub(config), ready))

