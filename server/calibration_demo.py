"""``xrloc demo --realistic``: biased receivers, an uncalibrated daemon, and a calibration walkthrough.

The emulator's receivers get hardware biases of the real magnitudes (:func:`xrloc_core.sim.bias.random_bias`)
and the daemon starts without a calibration, so PDoA is useless and the fixes are tens of centimetres
off. The walkthrough then does what an operator would, through the same REST API: it starts a
session, carries the first tag to three surveyed points (the emulator walks it there and holds it
still), captures each, solves, applies, and lets the tag walk on. It measures the accuracy against
the emulator's ground truth before and after and prints both; the viewer shows each step in its
calibration banner (``calibration`` stream messages).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import time
import urllib.error
import urllib.request
from typing import Any, Callable, Protocol

import numpy as np

from xrloc_core.geometry import Room

from .daemon import Daemon
from .emulator import Emulator
from .emulator.carry import CARRY_SPEED_M_S, HeldPath, realistic_room
from .stream import plain_message

__all__ = ["AccuracyProbe", "CARRY_SPEED_M_S", "HeldPath", "LocalRoom", "RoomControl", "Walkthrough",
           "WalkthroughError", "points_for_room", "realistic_room", "start_walkthrough"]

log = logging.getLogger(__name__)

CALIBRATION_POINTS_M: dict[str, tuple[float, float]] = {
    "p1": (0.7, 1.0), "p2": (2.3, 1.4), "p3": (1.4, 2.6),
}
"""Surveyed points for the paper's 3 x 3 m room (docs/calibration.md): three distance levels from
0.8 to 2.6 m, all well away from the receivers; scaled to other rooms by :func:`points_for_room`."""
SETTLE_S = 0.5
"""The tag rests this long at a point before capture: blinks from the way there are flushed."""
MEASURE_S = 6.0
"""Window of the before and after accuracy figures: a few hundred fixes per tag at 50 Hz."""
RECONVERGE_S = 3.0
"""After applying, the filters need a few blinks to leave the biased solution; not counted."""
JOIN_TIMEOUT_S = 60.0
"""Tags join over LoRa within seconds; a demo that still has no fixes after a minute is stuck."""
TRUTH_MAX_AGE_S = 1.0
"""A fix is matched to the truth of the same blink (sequence mod 256, which repeats every 2.5 s at
100 Hz); older truth with that sequence belongs to an earlier lap."""
POLL_S = 0.25
"""Progress polling of the REST API during a capture."""
BANNER_REPEAT_S = 2.0
"""Once done, the demo's summary is re-sent this often, for viewers that connect later."""
REQUEST_TIMEOUT_S = 30.0
"""Solving takes a fraction of a second; a request hanging longer means the daemon is stuck."""


def points_for_room(room: Any) -> dict[str, tuple[float, float]]:
    """:data:`CALIBRATION_POINTS_M` scaled from the paper's 3 x 3 m room to ``room`` (metres)."""
    sx = (room.max[0] - room.min[0]) / 3.0
    sy = (room.max[1] - room.min[1]) / 3.0
    return {k: (room.min[0] + x * sx, room.min[1] + y * sy) for k, (x, y) in CALIBRATION_POINTS_M.items()}


class RoomControl(Protocol):
    """What the walkthrough needs of the emulated room, in process (:class:`LocalRoom`) or in the
    emulator's own process (:class:`server.emulator.process.EmulatorProcess`)."""

    tags: list[int]
    """The tags' EUI-64s in room order; the first is the one carried."""
    room: Room
    holding: bool

    def now(self) -> float: ...
    def add_truth_callback(self, fn: Callable[[Any], None]) -> None: ...
    async def hold(self, point: tuple[float, float]) -> float: ...
    async def release(self) -> float: ...


class LocalRoom:
    """:class:`RoomControl` over an :class:`~server.emulator.Emulator` of this process and the
    :class:`HeldPath` of its first tag (from :func:`realistic_room`)."""

    def __init__(self, emu: Emulator, held: HeldPath) -> None:
        self.emu = emu
        self.held = held
        self.tags = [t.eui for t in emu.room.tags]
        self.room = emu.room.setup.room
        self.now = emu.now

    @property
    def holding(self) -> bool:
        return self.held.holding

    def add_truth_callback(self, fn: Callable[[Any], None]) -> None:
        self.emu.truth.add_callback(fn)

    async def hold(self, point: tuple[float, float]) -> float:
        return self.held.hold(point, self.emu.now())

    async def release(self) -> float:
        return self.held.release(self.emu.now())


class AccuracyProbe:
    """Localization error against the emulator's truth, matched blink by blink.

    ``truth_received`` is the emulator's truth callback; :meth:`sample` looks at each tag's latest
    fix in the pipeline and pairs it with the truth of the same blink (tag EUI, sequence mod 256).
    """

    def __init__(self, now: Callable[[], float]) -> None:
        self._now = now
        self._truth: dict[str, dict[int, tuple[float, float, float]]] = {}
        self._last: dict[str, int] = {}
        self.errors_m: list[float] = []

    def truth_received(self, truth: Any) -> None:
        """One blink's truth: ``eui``, ``seq``, ``t`` and ``position`` (a BlinkTruth or a TruthPoint)."""
        p = truth.position
        self._truth.setdefault(f"{truth.eui:016x}", {})[truth.seq & 0xFF] = (truth.t, float(p[0]), float(p[1]))

    def sample(self, tags: dict[str, Any]) -> None:
        now = self._now()
        for name, live in tags.items():
            f = live.last_fix
            if f is None or self._last.get(name) == f.seq:
                continue
            self._last[name] = f.seq
            tr = self._truth.get(name, {}).get(f.seq & 0xFF)
            if tr is not None and now - tr[0] < TRUTH_MAX_AGE_S:
                self.errors_m.append(math.hypot(f.x - tr[1], f.y - tr[2]))

    async def measure(self, tags: Callable[[], dict[str, Any]], duration_s: float,
                      period_s: float = 0.01) -> dict[str, float]:
        """Sample for ``duration_s``; returns ``median_m``, ``p90_m`` and ``fixes``."""
        self.errors_m = []
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            self.sample(tags())
            await asyncio.sleep(period_s)
        e = np.array(self.errors_m)
        if not len(e):
            return {"median_m": math.nan, "p90_m": math.nan, "fixes": 0}
        return {"median_m": float(np.median(e)), "p90_m": float(np.quantile(e, 0.9)), "fixes": int(len(e))}


def accuracy_text(acc: dict[str, float]) -> str:
    if not acc["fixes"]:
        return "no fixes matched to the truth"
    return f"median {acc['median_m'] * 100:.1f} cm, p90 {acc['p90_m'] * 100:.1f} cm ({acc['fixes']} fixes)"


class RestClient:
    """The walkthrough's HTTP client (standard library, in a worker thread; never through a proxy)."""

    def __init__(self, base_url: str, token: str | None) -> None:
        self.base_url = base_url.rstrip("/")
        self.token = token
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def _call(self, method: str, path: str, body: Any) -> tuple[int, Any]:
        headers = {"Accept": "application/json"}
        data = None
        if body is not None or method in ("POST", "PUT", "PATCH"):  # the API takes only JSON writes
            data = json.dumps({} if body is None else body).encode("utf-8")
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.base_url + path, data=data, method=method, headers=headers)
        try:
            with self._opener.open(req, timeout=REQUEST_TIMEOUT_S) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as exc:
            raw = exc.read()
            try:
                return exc.code, json.loads(raw or b"null")
            except ValueError:
                return exc.code, {"message": raw.decode("utf-8", "replace")}

    async def request(self, method: str, path: str, body: Any = None) -> Any:
        """The JSON answer; raises :class:`WalkthroughError` with the API's message on a 4xx/5xx."""
        status, doc = await asyncio.to_thread(self._call, method, path, body)
        if status >= 400:
            msg = doc.get("message") if isinstance(doc, dict) else doc
            raise WalkthroughError(f"{method} {path}: {status} {msg}")
        return doc


class WalkthroughError(Exception):
    """A REST step of the walkthrough was refused."""


class Walkthrough:
    """The three-point calibration an operator would do, run against a demo daemon and emulator."""

    def __init__(self, daemon: Daemon, world: RoomControl, *,
                 out: Callable[[str], None] = lambda s: print(s, flush=True),
                 measure_s: float = MEASURE_S, blinks: int | None = None, settle_s: float = SETTLE_S,
                 reconverge_s: float = RECONVERGE_S) -> None:
        self.daemon = daemon
        self.world = world
        self.out = out
        self.measure_s = measure_s
        self.blinks = blinks
        self.settle_s = settle_s
        self.reconverge_s = reconverge_s
        self.tag = f"{world.tags[0]:016x}"
        self.points = points_for_room(world.room)
        self.probe = AccuracyProbe(world.now)
        world.add_truth_callback(self.probe.truth_received)
        self.api = RestClient(daemon.url, os.environ.get("XRLOC_API_TOKEN"))
        self.before: dict[str, float] | None = None
        self.after: dict[str, float] | None = None
        self.version: int | None = None
        self._banner = ""

    def say(self, text: str) -> None:
        """Print a step and show it in the viewer's calibration banner."""
        self.out(f"calibration demo: {text}")
        self._banner = text
        self._show()

    def _show(self) -> None:
        if self._banner and len(self.daemon.hub):
            self.daemon.hub.publish("calibration", "demo", plain_message(
                {"type": "calibration", "topic": "demo", "state": "demo", "text": self._banner}))

    def _tags(self) -> dict[str, Any]:
        return self.daemon.pipeline.tags

    async def _wait_for_fixes(self) -> None:
        n = len(self.world.tags)
        t_end = time.monotonic() + JOIN_TIMEOUT_S
        while time.monotonic() < t_end:
            live = self._tags()
            if self.tag in live and sum(1 for v in live.values() if v.fixes >= 20) >= n:
                return
            await asyncio.sleep(0.1)
        if self.tag not in self._tags():
            raise WalkthroughError(f"tag {self.tag} has not been localized after {JOIN_TIMEOUT_S:g} s")

    async def run(self) -> None:
        """:meth:`calibrate`, then keep its last line on the viewers until cancelled."""
        try:
            await self.calibrate()
        except WalkthroughError as exc:
            self.say(f"stopped: {exc}")
        finally:
            if self.world.holding:
                await self.world.release()
        while True:  # keep the summary on the viewers that connect later
            await asyncio.sleep(BANNER_REPEAT_S)
            self._show()

    async def calibrate(self) -> None:
        """Measure, calibrate at the three points through the REST API, measure again.

        Raises :class:`WalkthroughError` when a step is refused; the figures land in :attr:`before`
        and :attr:`after` (``median_m``, ``p90_m``, ``fixes``) and the version in :attr:`version`.
        """
        self.say("receivers carry hardware biases and the daemon is uncalibrated; waiting for the tags")
        await self._wait_for_fixes()
        self.before = await self.probe.measure(self._tags, self.measure_s)
        self.say(f"accuracy before calibration: {accuracy_text(self.before)}")
        body = {"name": "demo"} if self.blinks is None else {"name": "demo", "blinks": self.blinks}
        session = await self.api.request("POST", "/v1/calibration/sessions", body)
        sid = session["id"]
        for name, point in self.points.items():
            arrive = await self.world.hold(point)
            self.say(f"carrying tag {self.tag} to {name} ({point[0]:.2f}, {point[1]:.2f}) m")
            await asyncio.sleep(max(0.0, arrive - self.world.now()) + self.settle_s)
            p = await self.api.request("POST", f"/v1/calibration/sessions/{sid}/points",
                                       {"name": name, "position": list(point), "tag": self.tag})
            while p["state"] == "capturing":
                await asyncio.sleep(POLL_S)
                s = await self.api.request("GET", f"/v1/calibration/sessions/{sid}")
                p = next(q for q in s["points"] if q["name"] == name)
            if p["state"] != "complete":
                raise WalkthroughError(f"capture at {name} ended {p['state']} with {p['captured']} blinks")
            self.say(f"{name}: {p['captured']} blinks captured")
        s = await self.api.request("POST", f"/v1/calibration/sessions/{sid}/solve")
        acc = s["result"]["accuracy"]
        self.say(f"solved: predicted error {acc['predicted_position_error_m'] * 100:.1f} cm, "
                 f"{len(s['result']['warnings'])} warning(s)")
        for w in s["result"]["warnings"]:
            self.out(f"  warning: {w}")
        ov = await self.api.request("POST", f"/v1/calibration/sessions/{sid}/apply")
        self.version = ov["active"]
        back = await self.world.release()
        self.say(f"calibration version {self.version} applied; the tag walks on")
        await asyncio.sleep(max(self.reconverge_s, back - self.world.now()))
        self.after = await self.probe.measure(self._tags, self.measure_s)
        self.say(f"accuracy after calibration: {accuracy_text(self.after)} "
                 f"(before: {accuracy_text(self.before)})")


def start_walkthrough(daemon: Daemon, world: RoomControl, **kw: Any) -> Walkthrough:
    """Run the walkthrough as a daemon task (stopped with the daemon)."""
    w = Walkthrough(daemon, world, **kw)
    daemon.tasks.spawn("calibration-demo", w.run())
    return w
