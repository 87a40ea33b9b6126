"""The tag registry: the tags the daemon knows, their MAC slots, and the REST operations on them.

:class:`TagService` keeps the in-memory mirror of the state store's ``tags`` and ``assignments``
tables (read once at start, then written through), answers the API's tag CRUD, names every
assembled blink for the pipeline (MAC short id -> EUI-64, disabled tags dropped) and takes the MAC's
callbacks (a join's or re-slot's assignment, a tag timed out). Refusals are the domain errors of
:mod:`server.errors`.

Store before air: the MAC's callbacks are synchronous, so an assignment is queued on the store's
writer thread without waiting; the gateway the MAC talks to (:class:`StoreFirstGateway`) holds every
downlink until the writes queued before it have committed. A tag therefore never hears of a slot the
store does not hold, and a daemon killed with ``kill -9`` and restarted knows every slot sent.

Tag identity: tags are named by their EUI-64 (16 hex digits) once the MAC has told us who a short
address is; without a gateway (no MAC), tags blink unscheduled and are named ``addr-<n>`` by the
address in the receiver reports (:func:`unscheduled_name`). With the MAC and ``join = "open"``, a tag
that has not joined yet is localized under that provisional name from its unscheduled blinks while it
waits, and its track goes on under its EUI-64 once it joins (:meth:`Pipeline.rename`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from concurrent.futures import Future
from typing import Any, Awaitable, Callable

from xrloc_core.measurement import Measurement
from xrloc_core.schedule import CapacityError, ScheduleError

from .errors import Conflict, Invalid, NotFound
from .mac import MacController
from .pipeline import Pipeline
from .records import TagAssignment, TagRecord
from .store import Store

log = logging.getLogger(__name__)


def unscheduled_name(addr: int) -> str:
    """The name of a tag blinking without the MAC, by its one-byte report address."""
    return f"addr-{addr}"


class TagService:
    """Tags and their slots. ``join`` is the ``[mac] join`` policy (``"open"`` or ``"registered"``).

    Wired by the daemon: :meth:`bind` gives it the pipeline (live filter figures, filters to forget)
    and the MAC (``None`` without a gateway); :meth:`load` reads the store once it is open.
    """

    def __init__(self, *, join: str) -> None:
        self.join = join
        self.store: Store | None = None
        self.pipeline: Pipeline | None = None
        self.mac: MacController | None = None
        self._tags: dict[str, TagRecord] = {}  # eui -> record, mirror of the store
        self._assign: dict[str, TagAssignment] = {}  # eui -> assignment, mirror of the store
        self._last_write: Future | None = None  # the newest store write queued by a MAC callback
        self.zones_of: Callable[[str], list[str]] = lambda tag: []
        """The zones a tag is in now (the zone service's), shown in the tag views."""
        self.on_event: Callable[[str, str, str | None], None] = lambda event, eui, name: None
        """Told ``(event, tag, name)`` when a tag ``left`` (deleted, disabled or timed out of the MAC)
        or was ``renamed``: the stream's tag events (the stream itself sees tags join and get lost)."""

    def bind(self, pipeline: Pipeline, mac: MacController | None) -> None:
        self.pipeline = pipeline
        self.mac = mac

    async def load(self, store: Store) -> list[TagAssignment]:
        """Read tags and assignments from ``store``; returns the assignments the MAC should restore
        (those of enabled tags)."""
        self.store = store
        self._tags = {t.eui: t for t in await store.call(store.tags)}
        self._assign = {a.eui: a for a in await store.call(store.assignments)}
        return [a for a in self._assign.values() if (rec := self._tags.get(a.eui)) is not None and rec.enabled]

    # -- figures -----------------------------------------------------------------------------------

    def __contains__(self, eui: object) -> bool:
        return eui in self._tags

    @property
    def known(self) -> int:
        return len(self._tags)

    @property
    def assigned(self) -> int:
        return len(self._assign)

    # -- the pipeline's naming ---------------------------------------------------------------------

    def name_of(self, m: Measurement) -> str | None:
        """The tag an assembled blink belongs to, or ``None`` (unknown to the MAC, or disabled)."""
        addr = int(m.tag)
        if self.mac is None:
            return unscheduled_name(addr)
        eui = self.mac.eui_for(addr)
        if eui is None:
            # not joined yet: localized while it waits, unless only registered tags may join
            return unscheduled_name(addr) if self.join == "open" else None
        rec = self._tags.get(eui)
        if rec is not None and not rec.enabled:
            return None
        return eui

    # -- MAC callbacks -----------------------------------------------------------------------------

    def allow_join(self, eui: str) -> bool:
        rec = self._tags.get(eui)
        if rec is not None:
            return rec.enabled
        return self.join == "open"

    def display_name(self, eui: str) -> str:
        rec = self._tags.get(eui)
        return "" if rec is None else rec.name

    def _event(self, event: str, eui: str, name: str | None = None) -> None:
        try:
            self.on_event(event, eui, self.display_name(eui) if name is None else name)
        except Exception as exc:  # a listener must never break the registry
            log.error("tag event listener failed: %s", exc, exc_info=exc)

    def assignment_changed(self, a: TagAssignment) -> None:
        self._assign[a.eui] = a
        if a.eui not in self._tags:
            now = time.time()
            self._tags[a.eui] = TagRecord(a.eui, "", a.rate_hz, True, False, now, now)
        if self.store is not None:
            self._persist(self.store.save_assignment, a)
        if self.pipeline is not None and self.mac is not None:
            # it was localized by its factory address while it waited: the same track goes on
            self.pipeline.rename(unscheduled_name(self.mac.factory_address(a.eui)), a.eui)

    def provisional(self, name: str) -> bool:
        """A pipeline tag named by its report address only (no record: not joined)."""
        return name not in self._tags and name.startswith("addr-")

    def tag_removed(self, eui: str) -> None:
        """The MAC let a tag go (it left, or timed out). A tag that only ever joined on its own
        (``registered: false``: no name, nothing set through the API) is forgotten with its slot, in
        memory and in the store: any LoRa sender may join, and the tags that came and went must not
        pile up. A registered tag keeps its record and loses its slot."""
        rec = self._tags.get(eui)
        if rec is None or rec.registered:
            self._slot_freed(eui)
            return
        del self._tags[eui]
        left = self._assign.pop(eui, None) is not None
        if self.pipeline is not None:
            self.pipeline.forget(eui)
        if self.store is not None:
            self._persist(self.store.delete_tag, eui)  # its assignment goes with it (ON DELETE CASCADE)
        if left:
            self._event("left", eui)

    def _slot_freed(self, eui: str) -> None:
        left = self._assign.pop(eui, None) is not None
        if self.pipeline is not None:
            self.pipeline.forget(eui)
        if self.store is not None:
            self._persist(self.store.clear_assignment, eui)
        if left:
            self._event("left", eui)

    def _persist(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue a store write from a MAC callback; the MAC's next downlink waits for it
        (:class:`StoreFirstGateway`), the callback does not."""
        assert self.store is not None
        fut = self.store.submit(fn, *args)
        fut.add_done_callback(_log_failure)
        self._last_write = fut

    async def writes_committed(self) -> None:
        """Return once every store write queued so far has committed (or failed, which is logged)."""
        fut = self._last_write
        if fut is not None and not fut.done():  # the store thread runs writes in order: the last one suffices
            with contextlib.suppress(Exception):
                await asyncio.wrap_future(fut)

    # -- views -------------------------------------------------------------------------------------

    def view(self, eui: str) -> dict[str, Any]:
        """A known tag as the API shows it: record, slot and the pipeline's live figures."""
        rec = self._tags[eui]
        a = self._assign.get(eui)
        live = self.pipeline.tags.get(eui) if self.pipeline is not None else None
        return {
            "id": eui, "name": rec.name, "rate_hz": rec.rate_hz, "enabled": rec.enabled,
            "registered": rec.registered,
            "slot": None if a is None else {"slot": a.slot, "period_slots": a.period_slots,
                                             "short_id": a.short_id, "rate_hz": a.rate_hz, "epoch": a.epoch},
            "live": None if live is None else live.as_dict(),
            **self._zones(eui),
        }

    def views(self) -> list[dict[str, Any]]:
        """Every known tag, then those the pipeline localizes without a record (unscheduled ones)."""
        out = [self.view(e) for e in self._tags]
        for name, live in (self.pipeline.tags.items() if self.pipeline is not None else ()):
            if name not in self._tags:
                out.append({"id": name, "name": "", "rate_hz": 0.0, "enabled": True, "registered": False,
                            "slot": None, "live": live.as_dict(), **self._zones(name)})
        return out

    def _zones(self, tag: str) -> dict[str, Any]:
        zones = self.zones_of(tag)
        return {"zone": zones[0] if zones else None, "zones": zones}

    # -- REST operations ---------------------------------------------------------------------------

    async def list_tags(self) -> list[dict[str, Any]]:
        return self.views()

    async def get_tag(self, eui: str) -> dict[str, Any]:
        if eui not in self._tags:
            raise NotFound(f"no tag {eui}; GET /v1/tags lists the known ones")
        return self.view(eui)

    async def create_tag(self, eui: str, *, name: str, rate_hz: float, enabled: bool) -> dict[str, Any]:
        if eui in self._tags:
            raise Conflict(f"tag {eui} exists; PATCH /v1/tags/{eui} changes it", code="exists")
        store = self._store()
        a = None
        if self.mac is not None and enabled:
            a = _mac_call(self.mac.add_tag, eui, rate_hz)
        try:
            rec = await store.call(store.add_tag, eui, name=name, rate_hz=rate_hz, enabled=enabled,
                                   registered=True)
            if a is not None:
                await store.call(store.save_assignment, a)
                self._assign[eui] = a
        except BaseException:
            if a is not None and self.mac is not None:
                with contextlib.suppress(Exception):
                    self.mac.remove_tag(eui)
            raise
        self._tags[eui] = rec
        return self.view(eui)

    async def update_tag(self, eui: str, **changes: Any) -> dict[str, Any]:
        rec = self._tags.get(eui)
        if rec is None:
            raise NotFound(f"no tag {eui}; POST /v1/tags registers it")
        store = self._store()
        enabled = changes.get("enabled", rec.enabled)
        rate = changes.get("rate_hz", rec.rate_hz)
        if self.mac is not None:
            if rec.enabled and not enabled:
                self.mac.remove_tag(eui)
                self._slot_freed(eui)
            elif enabled and (not rec.enabled or rate != rec.rate_hz):
                # add_tag re-rates a tag the MAC knows and reserves afresh one it timed out
                self.assignment_changed(_mac_call(self.mac.add_tag, eui, rate))
        changes.setdefault("registered", True)
        self._tags[eui] = await store.call(store.update_tag, eui, **changes)
        if not enabled and self.pipeline is not None:
            self.pipeline.forget(eui)
        if "name" in changes and changes["name"] != rec.name:
            self._event("renamed", eui)
        if self.mac is None and rec.enabled and not enabled:
            self._event("left", eui)
        return self.view(eui)

    async def delete_tag(self, eui: str) -> None:
        if eui not in self._tags:
            raise NotFound(f"no tag {eui}")
        store = self._store()
        if self.mac is not None:
            self.mac.remove_tag(eui)  # a no-op for a tag the MAC does not know
        await store.call(store.delete_tag, eui)
        name = self.display_name(eui)
        self._tags.pop(eui, None)
        had_slot = self._assign.pop(eui, None) is not None
        if self.pipeline is not None:
            self.pipeline.forget(eui)
        if had_slot or self.mac is None:
            self._event("left", eui, name)

    def _store(self) -> Store:
        if self.store is None:
            raise RuntimeError("the tag registry is not loaded (TagService.load)")
        return self.store


class StoreFirstGateway:
    """The gateway client as the MAC sees it: each transmit first waits for the store writes the
    tag registry queued before it. So an assignment is on disk before a tag hears it, and a daemon
    killed with ``kill -9`` and restarted knows every slot a tag may hold. Everything else is the
    gateway's."""

    def __init__(self, gateway: Any, writes_committed: Callable[[], Awaitable[None]]) -> None:
        object.__setattr__(self, "_gateway", gateway)
        object.__setattr__(self, "_writes_committed", writes_committed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._gateway, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._gateway, name, value)  # e.g. the MAC's on_packet

    async def transmit(self, packet: bytes, **kw: Any) -> Any:
        await self._writes_committed()
        return await self._gateway.transmit(packet, **kw)


def _mac_call(fn: Callable[..., TagAssignment], *args: Any) -> TagAssignment:
    """A MAC reservation, its refusals as the registry's domain errors."""
    try:
        return fn(*args)
    except CapacityError as exc:
        raise Conflict(f"no MAC capacity: {exc}", code="capacity") from None
    except ScheduleError as exc:
        raise Invalid(str(exc)) from None


def _log_failure(fut: Future) -> None:
    exc = fut.exception()
    if exc is not None:
        log.error("state store write failed: %s", exc, exc_info=exc)
