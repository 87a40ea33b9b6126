"""Live calibration capture: sessions, surveyed points and the blinks captured at them.

A *session* collects K >= 3 *points*. For each point an operator holds a tag still at a surveyed
position and asks for N blinks of it; the service takes them from the pipeline's assembled blinks
(the pipeline's measurement tap), persists them (:mod:`server.calibration_store`), and counts them as
captured only once they are committed. Solving fits the hardware bias
(:func:`xrloc_core.calibration.solve_calibration`, in a worker thread); applying stores the result as
a new calibration version in the daemon's state store and hands the bias to the pipeline
(``Pipeline.set_bias``: the running filters from their next blink, and the filters made later). Any
stored version can be made active again (rollback).

Session states: ``open`` (collecting points), ``solved`` (a result is ready to apply), ``applied``
(stored as calibration version ``calibration_id``; the session is closed). Point states:
``capturing``, ``complete`` (captured == required) and ``incomplete`` (stopped early: deleted capture
or a restart; posting the point again resumes it).

Refusals are the domain errors of :mod:`server.errors` (``NotFound``, ``Conflict``, ``Invalid``, and
``CalibrationError`` from the solver); the API maps them to HTTP.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import os
import re
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from xrloc_core.calibration import (ROOM_MARGIN_M, SURVEY_SIGMA_M, Calibration, PointSamples,
                                    calibration_from_toml, calibration_to_mapping, calibration_to_toml,
                                    solve_calibration)
from xrloc_core.measurement import Measurement

from .calibration_store import DB_NAME, SessionStore
from .config import DaemonConfig
from .errors import CalibrationError, Conflict, Invalid, NotFound, StoreError
from .pipeline import Pipeline
from .records import CapturedBlink, PointRecord, SessionRecord
from .store import Store
from .stream import StreamHub, plain_message
from .tasks import TaskSet

log = logging.getLogger(__name__)

FLUSH_PERIOD_S = 0.2
"""Captured blinks are committed in batches this often: 20 blinks at 100 Hz per fsync, and the
progress an operator sees lags the tag by no more than this."""
DEFAULT_BLINKS = 200
"""Blinks per point: the circular mean of a 3.5 deg per-receiver noise to 0.35 deg; 2 to 4 s at
50 to 100 Hz."""
MAX_BLINKS = 10_000
"""More blinks per point improve nothing once the survey error (about 2 deg per mm) dominates."""
MAX_POINTS = 16
"""Five points already match the unbiased accuracy; more are almost certainly a mistake."""
POINT_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")


@dataclass(eq=False)
class _Capture:
    """A point being captured: blinks taken (committed + pending) until ``required``."""

    session_id: int
    point: str
    tag: str
    required: int
    committed: int
    pending: list[CapturedBlink] = field(default_factory=list)
    last_blink_s: float = 0.0
    started_s: float = 0.0

    @property
    def taken(self) -> int:
        return self.committed + len(self.pending)


def tag_id(value: str) -> str:
    """A tag as the pipeline names it: an EUI-64 (16 hex digits, ``:``/``-`` allowed) or ``addr-<n>``
    (0..255, tags blinking without the MAC); ``ValueError`` with a hint otherwise."""
    s = value.strip().lower()
    m = re.fullmatch(r"addr-(\d{1,3})", s)
    if m and int(m[1]) <= 255:
        return f"addr-{int(m[1])}"
    h = s.replace(":", "").replace("-", "")
    if re.fullmatch(r"[0-9a-f]{16}", h):
        return h
    raise ValueError(f"tag must be an EUI-64 (16 hex digits) or addr-<0..255> as GET /v1/tags shows it, "
                     f"got {value!r}")


def _nan_to_none(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_nan_to_none(x) for x in v]
    if isinstance(v, dict):
        return {k: _nan_to_none(x) for k, x in v.items()}
    return v


def calibration_view(cal: Calibration) -> dict[str, Any]:
    """A JSON-able summary of a solved calibration: per receiver, per point, accuracy, warnings.

    Degrees and the released code's units as in the calibration file; ``null`` for the reference
    receiver's residuals and for receivers missing at a point.
    """
    doc = _nan_to_none(calibration_to_mapping(cal))
    rx = doc["receivers"]
    n = len(rx["alpha_deg"])
    receivers = [{"index": i, "reference": i == doc["reference"], **{k: v[i] for k, v in rx.items()}}
                 for i in range(n)]
    return {
        "fingerprint": doc["array_fingerprint"], "created_utc": doc["created_utc"], "reference": doc["reference"],
        "receivers": receivers, "points": doc["points"], "accuracy": doc["accuracy"], "warnings": doc["warnings"],
    }


class CalibrationService:
    """The calibration workflow of a running daemon, on the parts it needs: the configuration, the
    pipeline (its measurement taps and its bias), the stream hub (the viewer's banner), the daemon's
    task set and the state store (given by :meth:`start`, where calibration versions live).

    Reads change nothing: an existing sessions database is opened at :meth:`start`, and reads of a
    daemon that never stored a session answer from nothing. The first write (:meth:`ready`) creates
    the database if needed, registers the pipeline tap and starts the flush task (a daemon task,
    stopped with the daemon).
    """

    def __init__(self, config: DaemonConfig, pipeline: Pipeline, hub: StreamHub, tasks: TaskSet) -> None:
        self.setup = config.setup
        self._state_dir = config.server.state_dir
        self._calibration_file = config.calibration_file
        self.pipeline = pipeline
        self.hub = hub
        self.tasks = tasks
        self.store: Store | None = None
        self.db: SessionStore | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._ready = asyncio.Lock()
        # one change at a time: two clients applying at once must not store two versions
        self._changing = asyncio.Lock()
        self._captures: dict[str, _Capture] = {}   # by tag: one place per tag at a time
        self._capturing = False
        self._db_error: Exception | None = None
        self._wake = asyncio.Event()
        self.running_version: int | None = None
        self.running_source: str | None = None
        self.capture_errors = 0

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self, store: Store) -> None:
        """The daemon's state store is open (calibration versions live there) and the pipeline has its
        bias: note where the running calibration came from, and open the sessions database if one
        exists (one that cannot be opened is reported by the requests that need it)."""
        self.store = store
        self.running_source = self.running_version = None
        if self._calibration_file is not None:
            self.running_source = "file"
        elif self.pipeline.bias is not None:
            rec = await store.call(store.active_calibration, self.fingerprint)
            if rec is not None:
                self.running_source, self.running_version = "store", rec.id
        if os.path.exists(os.path.join(self._state_dir, DB_NAME)):
            try:
                await self._open_db()
            except Exception as exc:
                self._db_error = exc
                log.warning("calibration sessions unavailable: %s", exc)

    def close(self) -> None:
        """Close the sessions database (the daemon stops; the flush task has ended)."""
        self._captures.clear()
        self._capturing = False
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        if self.db is not None:
            self.db.close()
            self.db = None
        taps = self.pipeline.taps
        if self.measurement_received in taps:
            taps.remove(self.measurement_received)

    @property
    def fingerprint(self) -> str:
        return self.setup.array.fingerprint()

    async def _open_db(self) -> None:
        """Open (creating if needed) the sessions database on its own thread."""
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xrloc-calsessions")
        loop = asyncio.get_running_loop()
        try:
            self.db = await loop.run_in_executor(self._executor, SessionStore.open, self._state_dir)
        except BaseException:
            self._executor.shutdown(wait=False)
            self._executor = None
            raise
        self._db_error = None

    async def ready(self) -> None:
        """Before a write: open (or create) the database and start capturing (once)."""
        async with self._ready:
            if self.db is None:
                await self._open_db()
            if not self._capturing:
                self._capturing = True
                self.pipeline.taps.append(self.measurement_received)
                self.tasks.spawn("calibration-capture", self._flush_loop())

    def _reading(self) -> bool:
        """Before a read: ``True`` when there is a database to read, ``False`` when none was ever
        made; the error of one that could not be opened."""
        if self.db is not None:
            return True
        if self._db_error is not None:
            raise self._db_error
        return False

    async def _db(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, functools.partial(fn, *args, **kw))

    @property
    def _state(self) -> Store:
        if self.store is None:
            raise StoreError("the state store is not open (the daemon is starting or stopping)")
        return self.store

    # -- the tap -----------------------------------------------------------------------------------

    def measurement_received(self, tag: str, m: Measurement) -> None:
        """Pipeline tap: every assembled blink with the tag name it is localized under."""
        c = self._captures.get(tag)
        if c is None or c.taken >= c.required:
            return
        toa = np.array(m.toa, dtype=np.float64)
        phase = np.array(m.phase, dtype=np.float64)
        if toa.shape != (self.setup.array.n,) or phase.shape != toa.shape:
            self.capture_errors += 1
            return
        c.pending.append(CapturedBlink(int(m.seq), float(m.t), toa, phase))
        c.last_blink_s = time.time()
        if c.taken >= c.required:
            self._wake.set()

    async def _flush_loop(self) -> None:
        try:
            while True:
                try:
                    await asyncio.wait_for(self._wake.wait(), FLUSH_PERIOD_S)
                except asyncio.TimeoutError:
                    pass
                self._wake.clear()
                await self._flush()
        finally:
            try:
                await self._flush()
            except Exception as exc:
                log.error("calibration blinks not saved at shutdown: %s", exc)
            self.close()

    async def _flush(self) -> None:
        for c in list(self._captures.values()):
            if not c.pending:
                continue
            batch, c.pending = c.pending[:max(0, c.required - c.committed)], []  # required may have been lowered
            try:
                n = await self._db(self.db.add_blinks, c.session_id, c.point, batch)
            except Exception as exc:
                c.pending = batch + c.pending  # kept for the next attempt; nothing was committed
                self.capture_errors += 1
                log.error("calibration session %d point %s: cannot save blinks: %s", c.session_id, c.point, exc)
                continue
            c.committed += n
            if c.committed >= c.required and self._captures.get(c.tag) is c:
                del self._captures[c.tag]
                self.announce("captured", f"point {c.point}: {c.committed} blinks captured", session=c.session_id,
                              point=c.point)
            else:
                self.announce("capturing", f"point {c.point}: {c.committed} / {c.required} blinks",
                              session=c.session_id, point=c.point, captured=c.committed, required=c.required)

    # -- the viewer banner -------------------------------------------------------------------------

    def announce(self, state: str, text: str, **extra: Any) -> None:
        """Show ``text`` on every viewer: a ``calibration`` stream message. During a capture one
        follows every flush, so a viewer that connects then catches up within 0.2 s."""
        if len(self.hub):
            self.hub.publish("calibration", "", plain_message(
                {"type": "calibration", "state": state, "text": text, **extra}))

    # -- views -------------------------------------------------------------------------------------

    def _point_view(self, p: PointRecord) -> dict[str, Any]:
        c = self._captures.get(p.tag)
        capturing = c is not None and c.session_id == p.session_id and c.point == p.name
        state = "complete" if p.captured >= p.required else "capturing" if capturing else "incomplete"
        return {"name": p.name, "position": list(p.position), "tag": p.tag, "captured": p.captured,
                "required": p.required, "state": state,
                "idle_s": round(time.time() - (c.last_blink_s or c.started_s), 3) if capturing else None}

    def _session_view(self, s: SessionRecord, *, with_result: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {
            "id": s.id, "name": s.name, "created_s": s.created_s, "updated_s": s.updated_s, "state": s.state,
            "fingerprint": s.fingerprint, "array_matches": s.fingerprint == self.fingerprint,
            "blinks_default": s.blinks_default, "error": s.error or None, "calibration_version": s.calibration_id,
            "points": [self._point_view(p) for p in s.points],
            "capturing": any(c.session_id == s.id for c in self._captures.values()),
        }
        if with_result:
            out["result"] = None
            if s.result_toml is not None:
                try:
                    out["result"] = calibration_view(calibration_from_toml(s.result_toml, self.setup.array,
                                                                           f"session {s.id}"))
                except CalibrationError as exc:
                    out["result"] = {"error": str(exc)}
        return out

    async def _session(self, sid: int) -> SessionRecord:
        rec = await self._db(self.db.session, sid)
        if rec is None:
            raise NotFound(f"no calibration session {sid}; GET /v1/calibration/sessions "
                           f"lists them, POST creates one")
        return rec

    # -- sessions ----------------------------------------------------------------------------------

    async def create_session(self, name: str, blinks: int) -> dict[str, Any]:
        await self.ready()
        s = await self._db(self.db.create_session, name, self.fingerprint, blinks)
        self.announce("session", f"calibration session {s.id} started", session=s.id)
        return self._session_view(s)

    async def list_sessions(self) -> list[dict[str, Any]]:
        if not self._reading():
            return []
        return [self._session_view(s, with_result=False) for s in await self._db(self.db.sessions)]

    async def get_session(self, sid: int) -> dict[str, Any]:
        if not self._reading():
            raise NotFound(f"no calibration session {sid}; POST /v1/calibration/sessions creates one")
        return self._session_view(await self._session(sid))

    async def delete_session(self, sid: int) -> None:
        await self.ready()
        async with self._changing:
            await self._session(sid)
            self._stop_captures(sid)
            await self._db(self.db.delete_session, sid)

    def _stop_captures(self, sid: int, point: str | None = None) -> None:
        for tag, c in list(self._captures.items()):
            if c.session_id == sid and (point is None or c.point == point):
                del self._captures[tag]

    def _check_open(self, s: SessionRecord) -> None:
        if s.state == "applied":
            raise Conflict(f"session {s.id} was applied as calibration version "
                           f"{s.calibration_id} and is closed; start a new session")
        if s.fingerprint != self.fingerprint:
            raise Invalid(f"session {s.id} was started for array {s.fingerprint}, but "
                          f"this daemon runs array {self.fingerprint}; start a new session", code="wrong_array")

    # -- points ------------------------------------------------------------------------------------

    async def capture_point(self, sid: int, name: str, position: list[float], tag: str,
                            blinks: int | None) -> dict[str, Any]:
        """Start (or resume) capturing ``blinks`` blinks of ``tag`` at the surveyed point ``name``."""
        await self.ready()
        async with self._changing:
            return await self._capture_point(sid, name, position, tag, blinks)

    async def _capture_point(self, sid: int, name: str, position: list[float], tag: str,
                             blinks: int | None) -> dict[str, Any]:
        s = await self._session(sid)
        self._check_open(s)
        if not POINT_NAME_RE.match(name):
            raise Invalid(f"point name must be 1 to 32 letters, digits, '_', '.' or "
                          f"'-', got {name!r}")
        try:
            tag = tag_id(tag)
        except ValueError as exc:
            raise Invalid(str(exc)) from None
        room = self.setup.room
        pos = [float(v) for v in position] + ([room.tag_z] if len(position) == 2 else [])
        if len(pos) != 3 or not all(math.isfinite(v) for v in pos):
            raise Invalid(f"position must be [x, y] or [x, y, z] in metres, "
                          f"got {position!r}")
        lo, hi = room.min, room.max
        if not (lo[0] - ROOM_MARGIN_M <= pos[0] <= hi[0] + ROOM_MARGIN_M
                and lo[1] - ROOM_MARGIN_M <= pos[1] <= hi[1] + ROOM_MARGIN_M):
            raise Invalid(f"point {name!r} at ({pos[0]:.3f}, {pos[1]:.3f}) m is outside "
                          f"the room ({lo[0]:g}..{hi[0]:g} x {lo[1]:g}..{hi[1]:g} m); "
                          f"positions are in the array frame")
        required = s.blinks_default if blinks is None else int(blinks)
        old = next((p for p in s.points if p.name == name), None)
        if old is not None and max(abs(a - b) for a, b in zip(old.position, pos)) > 1e-6:
            raise Conflict(f"point {name!r} exists at {list(old.position)}; DELETE "
                           f"/v1/calibration/sessions/{sid}/points/{name} first to move it")
        if old is None and len(s.points) >= MAX_POINTS:
            raise Conflict(f"session {sid} has {MAX_POINTS} points already")
        busy = self._captures.get(tag)
        if busy is not None and not (busy.session_id == sid and busy.point == name):
            raise Conflict(f"tag {tag} is being captured at point {busy.point!r} of session "
                           f"{busy.session_id}; wait for it or DELETE that point", code="busy")
        for c in self._captures.values():
            if c.session_id == sid and c.point == name and c.tag != tag:
                raise Conflict(f"point {name!r} is being captured with tag {c.tag}", code="busy")
        if old is not None and old.captured > required:
            raise Conflict(f"point {name!r} has {old.captured} blinks already, more than "
                           f"the {required} asked for")
        unchanged = old is not None and old.tag == tag and old.required == required
        if not (unchanged and old.captured >= required):  # posting a complete point again changes nothing
            await self._db(self.db.upsert_point, sid, name, tuple(pos), tag, required)
        captured = 0 if old is None else old.captured
        if busy is not None:
            busy.required = required
        elif captured < required:
            self._captures[tag] = _Capture(sid, name, tag, required, captured, started_s=time.time())
            self.announce("capturing", f"point {name}: capturing {required} blinks of {tag}", session=sid,
                          point=name, captured=captured, required=required)
        s = await self._session(sid)
        return next(self._point_view(p) for p in s.points if p.name == name)

    async def delete_point(self, sid: int, name: str) -> None:
        await self.ready()
        async with self._changing:
            s = await self._session(sid)
            self._check_open(s)
            self._stop_captures(sid, name)
            if not await self._db(self.db.delete_point, sid, name):
                raise NotFound(f"session {sid} has no point {name!r}")

    # -- solve and apply ---------------------------------------------------------------------------

    async def solve(self, sid: int, *, reference: int | None = None,
                    survey_sigma_m: float | None = None) -> dict[str, Any]:
        """Fit the bias from the session's points; a :class:`CalibrationError` is kept as the session's
        error and raised (the API answers 422 with its message)."""
        await self.ready()
        async with self._changing:
            return await self._solve(sid, reference, survey_sigma_m)

    async def _solve(self, sid: int, reference: int | None, survey_sigma_m: float | None) -> dict[str, Any]:
        s = await self._session(sid)
        self._check_open(s)
        busy = [c.point for c in self._captures.values() if c.session_id == sid]
        if busy:
            raise Conflict(f"point {busy[0]!r} is still being captured; wait until it is "
                           f"complete or DELETE it", code="busy")
        n = self.setup.array.n
        samples = []
        for p in s.points:
            # a row of another length was not written by this array's pipeline: leave it out
            got = [b for b in await self._db(self.db.blinks, sid, p.name) if b.toa.shape == b.phase.shape == (n,)]
            toa = np.array([b.toa for b in got]).reshape(len(got), n)
            phase = np.array([b.phase for b in got]).reshape(len(got), n)
            samples.append(PointSamples(p.name, np.array(p.position), toa, phase))
        sigma = SURVEY_SIGMA_M if survey_sigma_m is None else survey_sigma_m
        self.announce("solving", f"session {sid}: solving from {len(samples)} points", session=sid)
        try:
            cal = await asyncio.to_thread(solve_calibration, self.setup, samples, reference=reference,
                                          survey_sigma_m=sigma)
        except CalibrationError as exc:
            await self._db(self.db.set_state, sid, "open", error=str(exc))
            self.announce("failed", f"session {sid}: {exc}", session=sid)
            raise
        text = calibration_to_toml(cal)
        await self._db(self.db.set_state, sid, "solved", result_toml=text)
        acc = cal.predicted_position_error_m
        self.announce("solved", f"session {sid} solved: predicted error {acc * 100:.1f} cm"
                      + (f", {len(cal.warnings)} warning(s)" if cal.warnings else ""), session=sid)
        return self._session_view(await self._session(sid))

    async def apply(self, sid: int) -> dict[str, Any]:
        """Store the session's result as a new calibration version and make it active now."""
        await self.ready()
        async with self._changing:
            return await self._apply(sid)

    async def _apply(self, sid: int) -> dict[str, Any]:
        s = await self._session(sid)
        if s.state == "applied":
            raise Conflict(f"session {sid} is already applied as version {s.calibration_id}; "
                           f"PUT /v1/calibration/active makes a version active again")
        self._check_open(s)
        if s.state != "solved" or s.result_toml is None:
            raise Conflict(f"session {sid} has no solved calibration"
                           + (f" (last solve failed: {s.error})" if s.error else "")
                           + f"; POST /v1/calibration/sessions/{sid}/solve first", code="not_solved")
        cal = calibration_from_toml(s.result_toml, self.setup.array, f"session {sid}")
        name = f"session {sid}" + (f": {s.name}" if s.name else "")
        rec = await self._state.call(self._state.add_calibration, s.result_toml, cal.fingerprint,
                                     name=name, activate=True)
        await self._db(self.db.set_state, sid, "applied", result_toml=s.result_toml, calibration_id=rec.id)
        self._use(cal, rec.id)
        return await self.overview()

    async def activate(self, version: int) -> dict[str, Any]:
        """Make stored calibration ``version`` active (rollback); refused if it does not fit this array."""
        await self.ready()
        async with self._changing:
            return await self._activate(version)

    async def _activate(self, version: int) -> dict[str, Any]:
        rec = await self._state.call(self._state.calibration, version)
        if rec is None:
            raise NotFound(f"no calibration version {version}; GET /v1/calibration lists them")
        if rec.fingerprint != self.fingerprint:
            raise Invalid(f"calibration version {version} was made for array "
                          f"{rec.fingerprint}, but this daemon runs array "
                          f"{self.fingerprint}; it cannot be used here", code="wrong_array")
        cal = calibration_from_toml(rec.toml, self.setup.array, f"calibration version {version}")
        await self._state.call(self._state.activate_calibration, version)
        self._use(cal, version)
        return await self.overview()

    def _use(self, cal: Calibration, version: int) -> None:
        self.pipeline.set_bias(cal.bias)  # running filters from their next blink on, and every new one
        self.running_source, self.running_version = "store", version
        log.info("calibration version %d is active (predicted error %.1f cm)", version,
                    cal.predicted_position_error_m * 100)
        self.announce("applied", f"calibration version {version} active: predicted error "
                      f"{cal.predicted_position_error_m * 100:.1f} cm", version=version)

    async def overview(self) -> dict[str, Any]:
        """The running calibration and every stored version (newest last)."""
        recs = await self._state.call(self._state.calibrations)
        versions = [_version_view(r, self.fingerprint) for r in recs]
        cfg_file = self._calibration_file
        return {
            "fingerprint": self.fingerprint,
            "calibrated": self.pipeline.bias is not None,
            "source": self.running_source,
            "active": self.running_version,
            "file": cfg_file,
            "note": (f"the [calibration] file {cfg_file} is used again at the next start; remove it from the "
                     f"config to keep the stored active version") if cfg_file and self.running_source == "store"
                    else None,
            "versions": versions,
            "capture_errors": self.capture_errors,
        }

    async def upload(self, text: str, name: str, activate: bool) -> dict[str, Any]:
        """Store a calibration file's text (``xrloc calibrate`` output) as a new version, after the
        same validation as at start-up; optionally make it active now."""
        await self.ready()
        async with self._changing:
            cal = calibration_from_toml(text, self.setup.array, "uploaded calibration")
            rec = await self._state.call(self._state.add_calibration, text, cal.fingerprint, name=name,
                                         activate=activate)
            if activate:
                self._use(cal, rec.id)
            return {**_version_view(rec, self.fingerprint), "toml": rec.toml}

    async def version(self, version: int) -> dict[str, Any]:
        rec = await self._state.call(self._state.calibration, version)
        if rec is None:
            raise NotFound(f"no calibration version {version}; GET /v1/calibration lists them")
        return {**_version_view(rec, self.fingerprint), "toml": rec.toml}


def _version_view(rec: Any, fingerprint: str) -> dict[str, Any]:
    acc: dict[str, Any] = {}
    warnings: list[str] = []
    try:
        doc = tomllib.loads(rec.toml)
        acc = doc.get("accuracy", {}) if isinstance(doc.get("accuracy"), dict) else {}
        warnings = [w for w in doc.get("warnings", []) if isinstance(w, str)]
    except tomllib.TOMLDecodeError:
        pass
    return _nan_to_none({
        "version": rec.id, "created_s": rec.created_s, "name": rec.name, "fingerprint": rec.fingerprint,
        "stored_active": rec.active, "array_matches": rec.fingerprint == fingerprint,
        "predicted_position_error_m": acc.get("predicted_position_error_m"),
        "predicted_phase_error_deg": acc.get("predicted_phase_error_deg"), "warnings": warnings,
    })
