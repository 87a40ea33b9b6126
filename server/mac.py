"""The MAC controller: onboarding, slot assignment, time sync and slot policing over LoRa.

The paper's gateway (section 5) does three things, and so does :class:`MacController`:

* **Discovery and onboarding**, in seconds (docs/mac.md). Before it joins, a tag blinks unscheduled
  with its factory address (its EUI's low 16 bits, or 8 with 13-byte reports), and the receivers hear
  it: :meth:`MacController.observe_blink` hands every address nobody holds to the onboarding queue
  (:class:`xrloc_core.onboarding.Onboarding`), which runs *join rounds* (JOIN_SLOTS: a polled slot
  per heard address, plus open slots for tags the receivers cannot hear). A JOIN_REQUEST (EUI-64,
  wanted rate) is admitted when ``allow_join(eui)`` agrees (or the tag was added through
  :meth:`MacController.add_tag`): a short id (the tag address the UWB reports carry) and a
  collision-free slot class from :class:`xrloc_core.schedule.Schedule`, answered by JOIN_ACCEPT, up
  to 15 tags a packet, which carries the time, so the tag blinks in its slot at once. An accept not
  confirmed (the tag heard in its slot) is repeated; the gateway transmits nothing while a round lasts.
* **Global time sync.** A TIME_SYNC broadcast every ``sync_period_s`` (default 100 s) carries the
  gateway time at which it goes on air (sent with TX_AT, so the stamp is exact) and the superframe
  number. A tag that just joined gets extra syncs after ``join_sync_delays_s`` so it can discipline
  its rate before the long period starts (docs/mac.md: 10 ppm undisciplined would leave the guard
  in 36 s).
* **Correcting erroneous tags.** Every assembled blink goes through :meth:`observe_blink` into a
  :class:`xrloc_core.schedule.SlotMonitor`. A tag repeatedly off its slot centre gets a RESLOT to
  its own slot and an extra sync (its sync failed); a tag losing many blinks is colliding: the tag
  that is off its slot is corrected, and if none is, the losing tag moves to another free slot.

Tags unheard for ``silence_timeout_s`` time out: their slots and short id are freed and
``on_removed(eui)`` is called. ``on_assignment(TagAssignment)`` is called for every assignment the
controller makes on its own (joins, re-slots, tags moved to make room); :meth:`add_tag` and
:meth:`set_rate` return theirs to the caller. Callbacks that raise are logged and counted.

Short ids are 16 bits when the receivers send extended (14-byte) reports and 8 bits (1..254) with
13-byte ones: ``short_id_bits = "auto"`` (the default) follows the reports seen
(:meth:`MacController.reports_seen`), 8 or 16 fixes it.

Rules of the air: one downlink at a time. Accepts, rounds, re-slots and leaves go through one
sender task, syncs through the sync task, both under one lock and never inside a join round's
listening window, and all through the gateway client's air-time book; no method blocks the loop.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

from xrloc_core.errors import ConfigError, FrameError, XrlocError
from xrloc_core.onboarding import OPEN_SLOTS, POLL_ROUND, POLL_SETTLE_S, AcceptPlan, Onboarding, RoundPlan
from xrloc_core.schedule import (
    DRIFT_TOLERANCE_S,
    Allocation,
    CapacityError,
    Schedule,
    ScheduleError,
    SlotEvent,
    SlotMonitor,
)
from xrloc_core.wire.airtime import lora_airtime_s
from xrloc_core.wire.mac import (
    JOIN_SLOTS_FLAG_8BIT,
    POLL_MAX,
    SHORT_ID_MAX,
    SHORT_ID_MAX_COMPACT,
    SHORT_ID_MIN,
    AcceptEntry,
    JoinAccept,
    JoinRequest,
    JoinSlots,
    Leave,
    LeaveReason,
    Reslot,
    TimeSync,
    decode_mac,
)

from .gateway import GatewayUnavailable
from .logs import LogOnce
from .records import TagAssignment
from .tasks import TaskSet

__all__ = ["CapacityError", "MacConfig", "MacController", "TagAssignment"]

log = logging.getLogger(__name__)

SILENCE_TIMEOUT_S = 60.0
"""A tag unheard for a minute has left (or its UWB is dead); 6000 missed blinks at 100 Hz, 60 at 1 Hz."""
ASSIGN_RETRY_S = 1.0
"""Repeat an unconfirmed assignment this often: a LoRa packet is ~50 ms on air, a tag needs its first
sync too, and a lost downlink should cost a second, not a join period."""
ASSIGN_ATTEMPTS = 10
"""Give up repeating after this many; the tag's next join request starts over."""
JOIN_SYNC_DELAYS_S = (10.0, 40.0)
"""Extra syncs after a join, so the tag can learn its rate (10 s and 40 s baselines from the accept,
which carries the time itself) before the 100 s period; an undisciplined 10 ppm tag stays inside
the guard for 36 s."""
RESLOT_SYNC_DELAY_S = 0.3
"""A sync this soon after a re-slot: a tag that drifted needs a fresh time reference."""
DOWNLINK_LEAD_S = 0.05
"""A JOIN_ACCEPT or JOIN_SLOTS is booked this far ahead of the gateway clock (it carries its own
transmit time, like a sync): serial and loop latency are a few ms; a late one is refused TOO_LATE
by the gateway and simply built again."""
SENDER_POLL_S = 0.02
"""The sender looks at the onboarding queue at least this often (a round waits for addresses to
settle, an accept for its repeat time); joins, new addresses and queued downlinks wake it at once."""
SENDER_RETRY_S = 0.1
"""After a downlink the gateway could not send, the sender waits this long before the next try."""
MIN_SYNC_GAP_S = 1.0
"""Extra syncs closer than this to another are merged: one reference serves every tag."""
RESLOT_HOLDOFF_S = 3.0
"""Do not correct the same tag again before its last correction could have taken effect."""
RESLOT_LEAD_SUPERFRAMES = 2
"""A re-slot takes effect this many superframes ahead: room for the downlink's air time and a retry."""
SYNC_LEAD_S = 0.15
"""A timed sync is booked this far ahead of the gateway clock: serial and scheduling latency."""
SYNC_RETRY_S = 1.0
"""After a failed sync (gateway busy, late or away) try again this soon."""
TICK_S = 0.1
"""Housekeeping period: assignment repeats and silence timeouts need no finer grain."""
DOWNLINK_ATTEMPTS = 3
"""A downlink the gateway could not send (busy, not ready, timeout) is tried this often in all."""
UNASSIGNED_MEMORY = 256
"""Refused tags remembered so that no short id equal to their factory address is handed out."""
WIRE_FIELD_MAX = 0xFFFF
"""TIME_SYNC carries the slot length (us) and the slots per superframe in 16-bit fields."""
SLOT_US_TOLERANCE = 1e-6
"""slot_s * 1e6 may miss a whole number by float round-off (0.001 * 1e6), never by more."""
MIN_SUPERFRAME_S = 0.1
"""TIME_SYNC numbers superframes in 32 bits: at 0.1 s or longer that lasts 13.6 years of gateway uptime."""
SHORT_ID_BITS = ("auto", 8, 16)
SETTLE_S = 0.05
"""After the sync that gives a tag its time reference, blinks older than this were unscheduled."""


@dataclass(frozen=True)
class MacConfig:
    """MAC settings (the ``[mac]`` table of the daemon's config). Times in seconds."""

    sync_period_s: float = 100.0
    superframe_slots: int = 1000
    slot_s: float = 0.001
    join: str = "open"
    """``"open"``: any tag ``allow_join`` accepts; ``"registered"``: without an ``allow_join`` only tags
    added through :meth:`MacController.add_tag` or restored."""
    silence_timeout_s: float = SILENCE_TIMEOUT_S
    assign_retry_s: float = ASSIGN_RETRY_S
    assign_attempts: int = ASSIGN_ATTEMPTS
    join_sync_delays_s: tuple[float, ...] = JOIN_SYNC_DELAYS_S
    min_sync_gap_s: float = MIN_SYNC_GAP_S
    drift_tolerance_s: float = DRIFT_TOLERANCE_S
    confirm_blinks: int = 3
    drift_blinks: int = 5
    loss_window_s: float = 2.0
    loss_threshold: float = 0.2
    loss_min: int = 10
    reslot_holdoff_s: float = RESLOT_HOLDOFF_S
    reslot_lead_superframes: int = RESLOT_LEAD_SUPERFRAMES
    sync_lead_s: float = SYNC_LEAD_S
    tick_s: float = TICK_S
    short_id_bits: int | str = "auto"
    """Short ids (= report tag addresses): ``"auto"`` 16 bits once the receivers are seen sending
    extended reports only, else 8; or fixed at 8 or 16."""
    poll_round: int = POLL_ROUND
    open_slots: int = OPEN_SLOTS
    poll_settle_s: float = POLL_SETTLE_S
    downlink_lead_s: float = DOWNLINK_LEAD_S

    def __post_init__(self) -> None:
        def bad(key: str, msg: str) -> ConfigError:
            return ConfigError(None, f"mac.{key}", msg)

        def number(v: object) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        positive = ("sync_period_s", "slot_s", "silence_timeout_s", "assign_retry_s", "min_sync_gap_s",
                    "drift_tolerance_s", "loss_window_s", "sync_lead_s", "tick_s", "poll_settle_s",
                    "downlink_lead_s")
        for key in positive:
            v = getattr(self, key)
            if not number(v) or not v > 0:
                raise bad(key, f"must be a positive number of seconds, got {v!r}")
        holdoff = self.reslot_holdoff_s
        if not number(holdoff) or holdoff < 0:
            raise bad("reslot_holdoff_s", f"must be a non-negative number of seconds, got {holdoff!r}")
        for key in ("superframe_slots", "assign_attempts", "confirm_blinks", "drift_blinks", "loss_min",
                    "reslot_lead_superframes"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise bad(key, f"must be a positive integer, got {v!r}")
        if self.superframe_slots > WIRE_FIELD_MAX:
            raise bad("superframe_slots", f"must be at most {WIRE_FIELD_MAX} (a 16-bit field of TIME_SYNC), "
                                          f"got {self.superframe_slots}")
        slot_us = self.slot_s * 1e6
        if not 1 <= round(slot_us) <= WIRE_FIELD_MAX or abs(slot_us - round(slot_us)) > SLOT_US_TOLERANCE:
            raise bad("slot_s", f"must be a whole number of microseconds from 1e-6 to {WIRE_FIELD_MAX}e-6 s "
                                f"(TIME_SYNC carries it in us), got {self.slot_s!r}")
        if self.superframe_slots * round(slot_us) < round(MIN_SUPERFRAME_S * 1e6):
            raise bad("superframe_slots", f"superframe_slots * slot_s must be at least {MIN_SUPERFRAME_S:g} s "
                                          "(TIME_SYNC numbers superframes in 32 bits), "
                                          f"got {self.superframe_s:g} s")
        if self.short_id_bits not in SHORT_ID_BITS or isinstance(self.short_id_bits, bool):
            raise bad("short_id_bits", f'must be "auto", 8 or 16, got {self.short_id_bits!r}')
        if not isinstance(self.poll_round, int) or isinstance(self.poll_round, bool) \
                or not 1 <= self.poll_round <= POLL_MAX:
            raise bad("poll_round", f"must be an integer 1..{POLL_MAX} (addresses a JOIN_SLOTS carries), "
                                    f"got {self.poll_round!r}")
        if not isinstance(self.open_slots, int) or isinstance(self.open_slots, bool) \
                or not 0 <= self.open_slots <= 255:
            raise bad("open_slots", f"must be an integer 0..255, got {self.open_slots!r}")
        if not isinstance(self.join, str) or self.join not in ("open", "registered"):
            raise bad("join", f'must be "open" or "registered", got {self.join!r}')
        if self.drift_tolerance_s >= self.slot_s / 2:
            raise bad("drift_tolerance_s", f"must be below half a slot ({self.slot_s / 2:g} s)")
        if not number(self.loss_threshold) or not 0 < self.loss_threshold < 1:
            raise bad("loss_threshold", f"must be a fraction between 0 and 1, got {self.loss_threshold!r}")
        delays = self.join_sync_delays_s
        if (not isinstance(delays, (tuple, list))
                or any(not number(d) or d < 0 for d in delays)):
            raise bad("join_sync_delays_s", f"must be a list of non-negative seconds, got {delays!r}")
        object.__setattr__(self, "join_sync_delays_s", tuple(float(d) for d in delays))

    @property
    def superframe_s(self) -> float:
        return self.superframe_slots * self.slot_s


class Gateway(Protocol):
    """What the controller needs of :class:`server.gateway.GatewayClient` (tests pass a fake)."""

    on_packet: Callable[[Any], None] | None

    @property
    def ready(self) -> bool: ...
    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    async def transmit(self, packet: bytes, *, at_us: int | None = None) -> Any: ...
    def gateway_time_us(self, host_s: float | None = None) -> int | None: ...
    def earliest_start_us(self, at_us: int, n_bytes: int) -> int: ...
    def airtime_s(self, n_bytes: int) -> float: ...
    def status(self) -> dict[str, Any]: ...


@dataclass
class _Tag:
    """The controller's view of one tag (mutable; never leaves this module)."""

    eui: str
    short_id: int
    alloc: Allocation
    epoch: int
    state: str = "reserved"
    """reserved (added, never heard) -> assigning (join seen, accept out) -> active (heard in slot)."""
    last_heard: float | None = None
    watch_after: float | None = None
    """Loop time after which its blinks are checked against the slot (its time reference is out)."""
    waiting_sync: bool = False
    correcting: bool = False
    """A re-slot is on its way and the tag is not watched again yet."""
    hold_until: float = -math.inf
    """Loop time at which a sent re-slot takes effect."""
    last_correction: float = -math.inf
    corrections: int = 0
    blinks: int = 0

    def assignment(self) -> TagAssignment:
        a = self.alloc
        return TagAssignment(self.eui, self.short_id, a.slot, a.period_slots, a.rate_hz, self.epoch)


@dataclass
class _Counters:
    joins: int = 0
    joins_accepted: int = 0
    joins_rejected: int = 0
    """Refused by the join policy (``allow_join``)."""
    joins_refused: int = 0
    """Accepted but no capacity (slots or short ids)."""
    assignments_sent: int = 0
    """Tags' entries in JOIN_ACCEPTs sent (first ones and repeats)."""
    accepts_sent: int = 0
    """JOIN_ACCEPT packets sent."""
    join_rounds: int = 0
    """JOIN_SLOTS packets sent (join rounds)."""
    syncs_sent: int = 0
    sync_failures: int = 0
    reslots: int = 0
    """RESLOT corrections sent (same slot or a new one)."""
    moves: int = 0
    """Tags moved to another slot (collisions, rate changes, repacking)."""
    drift_events: int = 0
    loss_events: int = 0
    timeouts: int = 0
    leaves_sent: int = 0
    leaves_received: int = 0
    uplinks: int = 0
    uplink_errors: int = 0
    """Malformed or unexpected LoRa packets, counted and skipped."""
    downlink_failures: int = 0
    unknown_blinks: int = 0
    callback_errors: int = 0
    task_errors: int = 0
    """Downlinks or syncs that raised while being built or sent; the task carried on."""

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class _Downlink:
    kind: str
    build: Callable[[], bytes | None]
    """Builds the packet when it is sent (so assignments carry the latest state); ``None`` drops it."""
    attempts: int = 0
    eui: str | None = None
    sent: Callable[[], None] | None = None
    """Called once the gateway has transmitted it."""
    failed: Callable[[], None] | None = None
    """Called when every attempt failed."""


def eui_text(eui: int) -> str:
    """The 16-hex-digit lower-case form of an EUI-64 used throughout the daemon."""
    return f"{eui:016x}"


def eui_int(eui: str) -> int:
    """Parse an EUI-64 given as 16 hex digits (``:`` and ``-`` separators allowed)."""
    s = eui.replace(":", "").replace("-", "").strip().lower()
    if len(s) != 16:
        raise ValueError(f"an EUI-64 has 16 hex digits, got {eui!r}")
    return int(s, 16)


class MacController:
    """Runs the MAC over ``gateway``. Synchronous methods are safe to call from the event loop only."""

    def __init__(self, gateway: Gateway, config: MacConfig | None = None, *,
                 on_assignment: Callable[[TagAssignment], None] | None = None,
                 on_removed: Callable[[str], None] | None = None,
                 allow_join: Callable[[str], bool] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.gateway = gateway
        self.config = config or MacConfig()
        cfg = self.config
        self.on_assignment = on_assignment
        self.on_removed = on_removed
        self.allow_join = allow_join
        self._now = clock
        self.schedule = Schedule(cfg.superframe_slots, cfg.slot_s)
        self.monitor = SlotMonitor(cfg.slot_s, tolerance_s=cfg.drift_tolerance_s,
                                   confirm_blinks=cfg.confirm_blinks, drift_blinks=cfg.drift_blinks,
                                   loss_window_s=cfg.loss_window_s, loss_threshold=cfg.loss_threshold,
                                   loss_min=cfg.loss_min)
        airtime = getattr(gateway, "airtime_s", None) or lora_airtime_s
        self.onboarding = Onboarding(self.schedule, airtime=airtime, address_bits=16, poll_round=cfg.poll_round,
                                     open_slots=cfg.open_slots, assign_retry_s=cfg.assign_retry_s,
                                     assign_attempts=cfg.assign_attempts, poll_settle_s=cfg.poll_settle_s,
                                     confirm_periods=cfg.confirm_blinks + 2.0)
        self._airtime = airtime
        self.counters = _Counters()
        self._tags: dict[str, _Tag] = {}
        self._by_short: dict[int, str] = {}
        self._queue: asyncio.Queue[_Downlink] | None = None
        self._tasks = TaskSet("mac")
        self._wake_sync: asyncio.Event | None = None
        self._wake_sender: asyncio.Event | None = None
        self._air: asyncio.Lock | None = None
        self._sending = "downlink"
        self._extra_syncs: list[float] = []
        self._next_sync = 0.0
        self._last_sync: dict[str, Any] | None = None
        self._freed: dict[int, tuple[str, float]] = {}
        """Short id -> (last owner, loop time freed)."""
        self._unassigned: dict[str, None] = {}
        """Tags heard joining that got no short id (policy, capacity): they blink with factory addresses."""
        self._bits = 16 if cfg.short_id_bits == 16 else 8
        self.reports_seen: Callable[[], tuple[int, int]] | None = None
        """``() -> (compact, extended)``: reports of each kind seen from the receivers so far (the
        daemon sets it); with ``short_id_bits = "auto"`` it decides the width of new short ids."""
        self._warn = LogOnce(log)
        self._running = False
        gateway.on_packet = self.packet_received

    # -- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the gateway client and the MAC tasks; the first sync goes out once the gateway is ready."""
        if self._running:
            return
        self._running = True
        self._queue = asyncio.Queue()
        self._wake_sync = asyncio.Event()
        self._wake_sender = asyncio.Event()
        self._air = asyncio.Lock()
        self._next_sync = self._now()
        await self.gateway.start()
        self._tasks.spawn("sender", self._sender())
        self._tasks.spawn("sync", self._sync_loop())
        self._tasks.spawn("housekeeping", self._housekeeping())

    async def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        await self._tasks.close()
        await self.gateway.stop()

    # -- the daemon's API -----------------------------------------------------------------------

    @property
    def address_bits(self) -> int:
        """Width of the short ids handed out now: 8 (13-byte reports) or 16 (extended reports)."""
        return self._bits

    def restore(self, assignments: list[TagAssignment]) -> None:
        """Reinstate persisted assignments exactly (no new slots, no callbacks). A record that clashes
        with one already restored (slot or short id) is skipped with a warning and not lost from the
        store: its tag simply joins afresh."""
        now = self._now()
        for a in assignments:
            try:
                if a.eui in self._tags:
                    raise ScheduleError(f"tag {a.eui} restored twice")
                if a.short_id in self._by_short or not SHORT_ID_MIN <= a.short_id <= SHORT_ID_MAX:
                    raise ScheduleError(f"short id {a.short_id} is taken or out of range")
                eui_int(a.eui)
                alloc = self.schedule.place(a.eui, a.slot, a.period_slots)
            except (ScheduleError, ValueError) as exc:
                log.warning("MAC: not restoring %s: %s", a.eui, exc)
                continue
            # Tags that were running before the restart keep blinking in their slots. Whether this one
            # had joined or was only reserved the record does not say: it times out only once heard.
            tag = _Tag(a.eui, a.short_id, alloc, a.epoch, state="active")
            tag.watch_after = now
            self._tags[a.eui] = tag
            self._by_short[a.short_id] = a.eui

    def add_tag(self, eui: str, rate_hz: float) -> TagAssignment:
        """Reserve slots and a short id for ``eui`` at ``rate_hz`` (rounded up to a rate that divides
        the superframe). Already known: same as :meth:`set_rate`. Raises :class:`CapacityError`."""
        if eui in self._tags:
            return self.set_rate(eui, rate_hz)
        try:
            eui_int(eui)
        except ValueError as exc:
            raise ScheduleError(str(exc)) from None
        tag = self._allocate(eui, rate_hz)
        return tag.assignment()

    def set_rate(self, eui: str, rate_hz: float) -> TagAssignment:
        """Change a tag's rate; it is re-slotted over the air if it has joined. Raises
        :class:`CapacityError` (the old assignment stays) or ``KeyError`` for an unknown tag."""
        tag = self._tags.get(eui)
        if tag is None:
            raise KeyError(eui)
        old = tag.alloc
        try:
            new = self.schedule.reallocate(eui, rate_hz)
        except CapacityError:
            # It may fit if other tags move: a fresh packing, applied by re-slotting who moves.
            plan = self.schedule.plan_repack(rates={eui: rate_hz})
            if plan is None:
                raise
            for a in self.schedule.apply(plan):
                if a.key != eui:
                    self._moved(self._tags[a.key], a)
            new = self.schedule.get(eui)
        if new != old:
            tag.alloc = new
            tag.epoch = self._effective_superframe()
            self.counters.moves += 1
            if tag.state != "reserved":
                self._send_reslot(tag)
        return tag.assignment()

    def remove_tag(self, eui: str) -> None:
        """Tell the tag to leave (best effort) and free its slots and short id. Unknown: no-op."""
        tag = self._tags.get(eui)
        if tag is None:
            return
        if tag.state != "reserved":
            self._send_leave(tag.short_id, LeaveReason.EVICTED)
        self._drop(tag)

    def observe_blink(self, short_id: int, seq: int, rx_time_s: float) -> None:
        """Every assembled blink: tag address ``short_id``, sequence number, receiver time (s).

        An address nobody holds is an unjoined tag's factory address: the onboarding queue polls it
        in its next join round."""
        eui = self._by_short.get(short_id)
        now = self._now()
        if eui is None:
            pending = self.onboarding.eui_of_factory(short_id)
            tag = self._tags.get(eui_text(pending)) if pending is not None else None
            if tag is not None:  # blinking with its factory address until its accept arrives
                tag.last_heard = now
                return
            self.counters.unknown_blinks += 1
            self.onboarding.address_heard(short_id, now)
            self._wake()
            return
        tag = self._tags[eui]
        if tag.state == "reserved":
            # Not told its short id yet: whoever blinks with that address is another tag (a factory
            # address of an unassigned tag) - or this one, with a factory address equal to its id.
            self.counters.unknown_blinks += 1
            self.onboarding.address_heard(short_id, now)
            self._wake()
            return
        tag.last_heard = now
        tag.blinks += 1
        if tag.watch_after is not None and now >= tag.watch_after:
            if not self.monitor.watching(eui):
                self.monitor.expect(eui, tag.alloc.slot, tag.alloc.period_slots)
            tag.watch_after = None
            tag.correcting = False
        for ev in self.monitor.observe(eui, seq, rx_time_s):
            self._event(tag, ev, now)

    def eui_for(self, address: int) -> str | None:
        """The tag a report's address names: its short id, or the factory address it blinks with
        while its accept is under way; ``None`` for an unjoined tag."""
        eui = self._by_short.get(address)
        if eui is not None:
            return eui
        pending = self.onboarding.eui_of_factory(address)
        return None if pending is None else eui_text(pending)

    def factory_address(self, eui: str) -> int:
        """The address ``eui`` blinks with before it joins: its low 16 bits (8 with 13-byte reports)."""
        return eui_int(eui) & ((1 << self._bits) - 1)

    def assignment(self, eui: str) -> TagAssignment | None:
        tag = self._tags.get(eui)
        return None if tag is None else tag.assignment()

    def status(self) -> dict[str, Any]:
        """Occupancy, counters, last sync, per-tag state and the gateway's own status."""
        now = self._now()
        tags = {}
        for t in self._tags.values():
            tags[t.eui] = {
                "short_id": t.short_id, "slot": t.alloc.slot, "period_slots": t.alloc.period_slots,
                "rate_hz": t.alloc.rate_hz, "epoch": t.epoch, "state": t.state, "blinks": t.blinks,
                "corrections": t.corrections,
                "silent_s": None if t.last_heard is None else round(now - t.last_heard, 3),
                "residual_us": None if self.monitor.residual_s(t.eui) is None
                else round(self.monitor.residual_s(t.eui) * 1e6, 1),
            }
        occ = self.schedule.occupancy()
        c = self.counters
        ob = self.onboarding.status()
        return {
            "running": self._running,
            "join": self.config.join,
            "sync_period_s": self.config.sync_period_s,
            "short_id_bits": self._bits,
            # flat figures first (exported as metrics), then the detail
            "occupancy": occ["fraction"],
            "used_slots": occ["used_slots"],
            "free_slots": occ["free_slots"],
            "max_free_rate_hz": occ["max_free_rate_hz"],
            "tags_assigned": len(self._tags),
            "tags_active": sum(1 for t in self._tags.values() if t.state == "active"),
            "tags_waiting": ob["waiting"],
            "syncs": c.syncs_sent,
            "reslots": c.reslots,
            "moves": c.moves,
            "joins": c.joins,
            "joins_refused": c.joins_refused,
            "joins_rejected": c.joins_rejected,
            "join_rounds": c.join_rounds,
            "accepts": c.accepts_sent,
            "timeouts": c.timeouts,
            "uplink_errors": c.uplink_errors,
            "downlink_failures": c.downlink_failures,
            "schedule": occ,
            "counters": c.as_dict(),
            "onboarding": ob,
            "last_sync": self._last_sync,
            "tags": tags,
            "gateway": self.gateway.status(),
        }

    # -- uplinks --------------------------------------------------------------------------------

    def packet_received(self, pkt: Any) -> None:
        """A LoRa packet from the gateway (``pkt.packet`` bytes); malformed ones are counted."""
        self.counters.uplinks += 1
        try:
            msg = decode_mac(pkt.packet)
        except FrameError as exc:
            self.counters.uplink_errors += 1
            self._warn("uplink", "MAC: dropped a LoRa packet: %s", exc)
            return
        if isinstance(msg, JoinRequest):
            self._join(eui_text(msg.eui), msg.rate_hz)
        elif isinstance(msg, Leave):
            eui = self._by_short.get(msg.short_id)
            self.counters.leaves_received += 1
            if eui is not None:
                log.info("MAC: tag %s left", eui)
                self._drop(self._tags[eui])
                self._call(self.on_removed, eui)
        else:
            self.counters.uplink_errors += 1  # a downlink message heard back: another gateway?
            self._warn("uplink-type", "MAC: unexpected uplink %s", type(msg).__name__)

    def _join(self, eui: str, rate_hz: float) -> None:
        self.counters.joins += 1
        tag = self._tags.get(eui)
        if tag is None:
            if not self._may_join(eui):
                self.counters.joins_rejected += 1
                self._note_unassigned(eui)
                self._warn(f"reject:{eui}", "MAC: join of %s refused by the join policy", eui)
                return
            try:
                tag = self._allocate(eui, rate_hz, epoch=self._current_superframe())
            except (CapacityError, ScheduleError) as exc:
                self.counters.joins_refused += 1
                self._note_unassigned(eui)
                self._warn(f"full:{eui}", "MAC: cannot admit %s: %s", eui, exc)
                return
            self._unassigned.pop(eui, None)
            self._call(self.on_assignment, tag.assignment())
        self.counters.joins_accepted += 1
        now = self._now()
        tag.state = "assigning"
        tag.last_heard = now
        self.monitor.forget(eui)
        tag.watch_after = None
        self.onboarding.admit(eui_int(eui), tag.short_id, tag.alloc, now, factory=self.factory_address(eui))
        self._wake()

    def _note_unassigned(self, eui: str) -> None:
        self._unassigned.pop(eui, None)
        self._unassigned[eui] = None
        while len(self._unassigned) > UNASSIGNED_MEMORY:
            del self._unassigned[next(iter(self._unassigned))]

    def _may_join(self, eui: str) -> bool:
        if self.allow_join is not None:
            try:
                return bool(self.allow_join(eui))
            except Exception as exc:
                self.counters.callback_errors += 1
                self._warn("allow_join", "MAC: allow_join(%s) failed: %s", eui, exc, exc_info=exc)
                return False
        return self.config.join == "open"

    # -- assignments ----------------------------------------------------------------------------

    def _allocate(self, eui: str, rate_hz: float, *, epoch: int | None = None) -> _Tag:
        short = self._free_short_id(eui)
        if short is None:
            g = self.schedule.grant(rate_hz)
            most = self._short_id_max()
            why = ("the receivers send 13-byte reports with an 8-bit tag address" if most == SHORT_ID_MAX_COMPACT
                   else "16-bit short ids")
            raise CapacityError(rate_hz, g.rate_hz, g.period_slots, self.schedule.free_slots,
                                self.schedule.superframe_slots, self.schedule.max_free_rate_hz(),
                                message=f"all {most - SHORT_ID_MIN + 1} short ids are in use ({why}); "
                                        f"remove a tag first")
        moved_any = False
        try:
            alloc = self.schedule.allocate(eui, rate_hz)
        except CapacityError:
            plan = self.schedule.plan_repack([(eui, rate_hz)])
            if plan is None:
                raise
            moved = [a for a in self.schedule.apply(plan) if a.key != eui]
            alloc = self.schedule.get(eui)
            for a in moved:
                self._moved(self._tags[a.key], a)
            moved_any = bool(moved)
        # A join takes slots that are free now: its accept holds from the current superframe. Slots
        # freed by tags moved away are handed over a few superframes ahead, as their re-slots take effect.
        if epoch is None or moved_any:
            epoch = self._effective_superframe()
        tag = _Tag(eui, short, alloc, epoch)
        self._tags[eui] = tag
        self._by_short[short] = eui
        return tag

    def _moved(self, tag: _Tag, alloc: Allocation) -> None:
        tag.alloc = alloc
        tag.epoch = self._effective_superframe()
        self.counters.moves += 1
        if tag.state != "reserved":
            self._send_reslot(tag)
        self._call(self.on_assignment, tag.assignment())

    def _short_id_max(self) -> int:
        return SHORT_ID_MAX if self._bits == 16 else SHORT_ID_MAX_COMPACT

    def _free_short_id(self, eui: str) -> int | None:
        """The EUI's factory address when free, else the lowest free id.

        Before it has a short id a tag blinks with its factory address (the EUI's low 16 bits, or
        its low byte with 13-byte reports); keeping that as its short id means its address never
        changes, and no other tag is given an address that an unassigned tag may still be blinking
        with. An id freed less than a silence timeout ago goes to another tag only when nothing else
        is left: its old owner may not have heard the leave and still blink with it.
        """
        now = self._now()
        most = self._short_id_max()
        quarantined = {s for s, (owner, t) in self._freed.items()
                       if owner != eui and now - t < self.config.silence_timeout_s}
        own = self.factory_address(eui)
        if SHORT_ID_MIN <= own <= most and own not in self._by_short and own not in quarantined:
            return own
        taken_by_factory = {self.factory_address(t) for t in self._unassigned}
        for avoid in (taken_by_factory | quarantined, quarantined, set()):
            for s in range(SHORT_ID_MIN, most + 1):
                if s not in self._by_short and s not in avoid:
                    return s
        return None

    def _send_reslot(self, tag: _Tag) -> None:
        eui = tag.eui
        self.counters.reslots += 1
        tag.corrections += 1
        tag.correcting = True
        self.monitor.forget(eui)
        tag.watch_after = None

        def build() -> bytes | None:
            t = self._tags.get(eui)
            if t is None:
                return None
            a = t.alloc
            return Reslot(t.short_id, a.slot, a.period_slots, t.epoch).encode()

        def sent() -> None:
            t = self._tags.get(eui)
            if t is not None:
                # Checked again once the new slot holds and a sync has refreshed the tag's time.
                t.waiting_sync = True
                t.hold_until = self._host_time_of_superframe(t.epoch)

        # Sent or not, watch it again after the next sync: still off means another correction.
        self._enqueue(_Downlink("reslot", build, eui=eui, sent=sent, failed=sent))
        self._request_syncs(self._now(), (RESLOT_SYNC_DELAY_S,))

    def _send_leave(self, short_id: int, reason: int) -> None:
        self.counters.leaves_sent += 1
        self._enqueue(_Downlink("leave", lambda: Leave(short_id, reason).encode()))

    def _drop(self, tag: _Tag) -> None:
        self._tags.pop(tag.eui, None)
        if self._by_short.get(tag.short_id) == tag.eui:
            del self._by_short[tag.short_id]
            self._freed[tag.short_id] = (tag.eui, self._now())
        if tag.eui in self.schedule:
            self.schedule.free(tag.eui)
        self.monitor.forget(tag.eui)
        self.onboarding.remove(eui_int(tag.eui))

    # -- slot policing --------------------------------------------------------------------------

    def _event(self, tag: _Tag, ev: SlotEvent, now: float) -> None:
        if ev.kind == "confirmed":
            if tag.state != "active":
                log.info("MAC: tag %s heard in slot %d/%d", tag.eui, tag.alloc.slot, tag.alloc.period_slots)
            tag.state = "active"
            self.onboarding.confirmed(eui_int(tag.eui))
            return
        if ev.kind == "drift":
            self.counters.drift_events += 1
        else:
            self.counters.loss_events += 1
        if tag.state == "assigning":
            return  # not heard in its slot yet: its accept may be lost, and is repeated anyway
        if now - tag.last_correction < self.config.reslot_holdoff_s:
            return
        if ev.kind == "drift":
            # Off its own slot: the tag's time is wrong. Remind it of its slot and give it a sync.
            log.info("MAC: tag %s is %.0f us off its slot: correcting", tag.eui, ev.residual_s * 1e6)
            tag.last_correction = now
            self._send_reslot(tag)
            return
        # Losing blinks: who is off? Correct the offender; if everyone keeps time, move the victim.
        # A tag whose correction is still on its way (sent, not yet watched again) is the likely
        # offender too: give that correction time before moving anyone.
        # Tags still waiting for their accept, or to be polled, blink unscheduled: they are the likely
        # interferers, and will be slotted without anyone moving.
        tol = self.config.drift_tolerance_s
        pending = self.onboarding.waiting > 0 or any(
            t is not tag and (t.correcting or t.state == "assigning") for t in self._tags.values())
        offenders = [t for t in self._tags.values() if t is not tag and t.state == "active"
                     and (r := self.monitor.residual_s(t.eui)) is not None and abs(r) > tol
                     and now - t.last_correction >= self.config.reslot_holdoff_s]
        if abs(ev.residual_s) > tol:
            offenders.append(tag)
        tag.last_correction = now
        if offenders or pending:
            for t in offenders:
                t.last_correction = now
                self._send_reslot(t)
            return
        try:
            alloc = self.schedule.reallocate(tag.eui, move=True)
        except CapacityError:
            self._warn(f"stuck:{tag.eui}", "MAC: tag %s loses %.0f %% of its blinks and no other slot is free",
                       tag.eui, ev.loss_fraction * 100)
            return
        log.info("MAC: tag %s loses %.0f %% of its blinks: moving it to slot %d", tag.eui,
                 ev.loss_fraction * 100, alloc.slot)
        self._moved(tag, alloc)

    # -- the sender: accepts, join rounds, re-slots, leaves --------------------------------------

    def _wake(self) -> None:
        if self._wake_sender is not None:
            self._wake_sender.set()

    def _enqueue(self, d: _Downlink) -> None:
        if self._queue is None:
            return  # not started: the tag is told when it asks again
        self._queue.put_nowait(d)
        self._wake()

    async def _sender(self) -> None:
        assert self._queue is not None and self._wake_sender is not None
        while True:
            await self._until_ready()
            self._sending = "downlink"
            try:
                busy = await self._send_next()
            except Exception as exc:  # a packet that cannot be built or encoded must not stop the sender
                self.counters.task_errors += 1
                self.counters.downlink_failures += 1
                self._warn(f"loop:sender:{self._sending}", "MAC: %s dropped: %s", self._sending, exc, exc_info=exc)
                busy = False
            if busy:
                continue
            self._wake_sender.clear()
            wait = SENDER_POLL_S
            listen = self.onboarding.listening_until() - self._now()
            if listen > 0:
                wait = listen  # nothing goes out while a join round listens
            await _wait(self._wake_sender, wait)

    async def _send_next(self) -> bool:
        """Send one downlink if one is due; returns whether the sender should look again at once."""
        assert self._queue is not None and self._air is not None
        if self._now() < self.onboarding.listening_until():
            return False
        if not self._queue.empty():
            d = self._queue.get_nowait()
            self._sending = d.kind
            try:
                await self._send_downlink(d)
            except Exception:
                if d.failed is not None:
                    self._call(lambda _: d.failed(), None)
                raise
            return True
        plan = self.onboarding.next_downlink(self._now())
        if plan is None:
            return False
        self._sending = "accept" if isinstance(plan, AcceptPlan) else "join round"
        ok = await self._send_plan(plan)
        if not ok:
            await asyncio.sleep(SENDER_RETRY_S)
        return ok

    async def _until_ready(self) -> None:
        """Hold downlinks while the gateway is opening or away; repeats are rebuilt when it is back."""
        while not self.gateway.ready:
            await asyncio.sleep(self.config.tick_s)

    async def _send_downlink(self, d: _Downlink) -> None:
        assert self._queue is not None
        packet = d.build()
        if packet is None:
            return
        ok = await self._transmit(packet, None, d.kind)
        if ok:
            if d.sent is not None:
                d.sent()
            return
        d.attempts += 1
        if d.attempts < DOWNLINK_ATTEMPTS:
            await asyncio.sleep(SYNC_RETRY_S)
            self._queue.put_nowait(d)
        else:
            self.counters.downlink_failures += 1
            if d.failed is not None:
                d.failed()

    async def _send_plan(self, plan: AcceptPlan | RoundPlan) -> bool:
        """One JOIN_ACCEPT or JOIN_SLOTS, timed (it carries its own transmit time, as a sync does)."""
        slot_us = int(round(self.config.slot_s * 1e6))
        slots = self.config.superframe_slots
        superframe_us = self.config.superframe_s * 1e6
        if isinstance(plan, AcceptPlan):
            tags = [t for g in plan.tags if (t := self._tags.get(eui_text(g.eui))) is not None
                    and t.state == "assigning"]
            if not tags:
                for g in plan.tags:  # all left or were removed meanwhile
                    self.onboarding.remove(g.eui)
                return True
            entries = tuple(AcceptEntry(eui_int(t.eui), t.short_id, t.alloc.slot, t.alloc.period_slots) for t in tags)
            size = len(JoinAccept(0, 0, 0, entries, slot_us, slots).encode())
            epoch = [0]

            def build(at_us: int) -> bytes:
                sf = int(at_us // superframe_us)
                # the slots are the tags' from the accept's superframe on (later for slots handed over)
                epoch[0] = max([sf, *(t.epoch for t in tags)])
                return JoinAccept(at_us, sf, epoch[0], entries, slot_us, slots).encode()
            kind = "accept"
        else:
            flags = JOIN_SLOTS_FLAG_8BIT if self._bits == 8 else 0
            slot_ms = max(1, int(round(plan.slot_s * 1000)))
            size = len(JoinSlots(0, 0, slot_ms, plan.open_slots, plan.polled, flags).encode())

            def build(at_us: int) -> bytes:
                return JoinSlots(at_us, int(at_us // superframe_us), slot_ms, plan.open_slots, plan.polled,
                                 flags).encode()
            kind = "join round"
        sent = await self._timed(size, build, self.config.downlink_lead_s, kind)
        if sent is None:
            self.counters.downlink_failures += 1
            return False
        start, air, _at_us = sent
        self.onboarding.sent(plan, start, air)
        self._time_carried(start)
        if isinstance(plan, AcceptPlan):
            self.counters.accepts_sent += 1
            self.counters.assignments_sent += len(tags)
            settle = start + air + SETTLE_S
            for t in tags:
                t.epoch = epoch[0]
                # it blinks in its slot from the accept on: watch it from then
                t.waiting_sync = False
                t.watch_after = max(settle, self._host_time_of_superframe(epoch[0]))
            self._request_syncs(start, self.config.join_sync_delays_s)
        else:
            self.counters.join_rounds += 1
        return True

    async def _timed(self, size: int, build: Callable[[int], bytes], lead_s: float,
                     kind: str) -> tuple[float, float, int] | None:
        """A packet that carries its own transmit time: booked ``lead_s`` ahead of the gateway clock,
        built for that time and sent with TX_AT, all under the air lock (nothing can move its start).
        Returns (loop time it started, air time, gateway start us) or ``None``."""
        gw = self.gateway
        assert self._air is not None
        async with self._air:
            await self._listening()
            now_us = gw.gateway_time_us()
            if now_us is None:
                return None
            at_us = gw.earliest_start_us(now_us + int(lead_s * 1e6), size)
            packet = build(at_us)
            res = await self._tx(packet, at_us, kind)
        if res is None:
            return None
        started_us = int(getattr(res, "t_us", 0) or at_us)
        now_gw = gw.gateway_time_us()
        # the result comes back as the packet goes on air: its start is now, give or take the serial hop
        start = self._now() - max(0.0, ((now_gw if now_gw is not None else started_us) - started_us) * 1e-6)
        return start, self._airtime(len(packet)), started_us

    async def _transmit(self, packet: bytes, at_us: int | None, kind: str) -> Any:
        """An untimed downlink (re-slot, leave), under the air lock."""
        assert self._air is not None
        async with self._air:  # one downlink at a time, and none while a join round listens
            await self._listening()
            return await self._tx(packet, at_us, kind)

    async def _listening(self) -> None:
        while (wait := self.onboarding.listening_until() - self._now()) > 0:
            await asyncio.sleep(wait)

    async def _tx(self, packet: bytes, at_us: int | None, kind: str) -> Any:
        try:
            res = await self.gateway.transmit(packet, at_us=at_us)
        except GatewayUnavailable as exc:
            # The gateway's own supervisor reports its port; here it only means "try again later".
            log.debug("MAC: %s not sent: %s", kind, exc)
            return None
        except XrlocError as exc:
            self._warn(f"tx:{type(exc).__name__}", "MAC: %s not sent: %s", kind, exc)
            return None
        if getattr(res, "status", 0) != 0:
            self._warn(f"tx-status:{kind}", "MAC: %s not sent: gateway status %s", kind, res.status)
            return None
        return res

    # -- syncs ----------------------------------------------------------------------------------

    def _request_syncs(self, now: float, delays: tuple[float, ...]) -> None:
        gap = self.config.min_sync_gap_s
        for d in delays:
            t = now + d
            if any(abs(t - x) < gap for x in self._extra_syncs):
                continue
            self._extra_syncs.append(t)
        self._extra_syncs.sort()
        if self._wake_sync is not None:
            self._wake_sync.set()

    def _time_carried(self, t: float) -> None:
        """A downlink that carries the time went out at ``t``: extra syncs close to it are served."""
        gap = self.config.min_sync_gap_s
        self._extra_syncs = [x for x in self._extra_syncs if abs(x - t) >= gap]

    async def _sync_loop(self) -> None:
        assert self._wake_sync is not None
        while True:
            due = min([self._next_sync, *self._extra_syncs])
            wait = due - self._now()
            if wait > 0:
                self._wake_sync.clear()
                await _wait(self._wake_sync, wait)
                continue
            now = self._now()
            self._extra_syncs = [t for t in self._extra_syncs if t > now + self.config.min_sync_gap_s]
            ready = self.gateway.ready
            try:
                sent = await self._send_sync()
            except Exception as exc:  # a sync that cannot be built or encoded must not stop the syncs
                self.counters.task_errors += 1
                self._warn("loop:sync", "MAC: sync failed: %s", exc, exc_info=exc)
                sent = False
            if sent:
                self._next_sync = self._now() + self.config.sync_period_s
                continue
            if ready:
                self.counters.sync_failures += 1
            retry = self._now() + SYNC_RETRY_S
            # A failed sync is retried soon, whichever (regular or extra) it was.
            self._next_sync = retry if self._next_sync <= now else min(self._next_sync, retry)

    async def _send_sync(self) -> bool:
        gw = self.gateway
        if not gw.ready or self._air is None:
            return False
        superframe_us = self.config.superframe_s * 1e6

        def build(at_us: int) -> bytes:
            return TimeSync(at_us, int(at_us // superframe_us), int(round(self.config.slot_s * 1e6)),
                            self.config.superframe_slots).encode()

        sent_at = self._now()
        sent = await self._timed(len(TimeSync(0, 0).encode()), build, self.config.sync_lead_s, "sync")
        if sent is None:
            return False
        _start, _air, at_us = sent
        self.counters.syncs_sent += 1
        self._last_sync = {"gateway_time_us": at_us, "superframe": int(at_us // superframe_us),
                           "host_time_s": sent_at}
        self._refresh_epochs(int(at_us // superframe_us))
        # Tags that were waiting for a time reference blink in their slots from now on.
        settle = self._now() + SETTLE_S
        for t in self._tags.values():
            if t.waiting_sync:
                t.waiting_sync = False
                t.watch_after = max(settle, t.hold_until)
        return True

    def _refresh_epochs(self, superframe: int) -> None:
        """Move assignments whose epoch lies beyond reach to a near one.

        A gateway that rebooted restarts its clock (and so its superframe count); assignments restored
        from the store may then start thousands of superframes ahead, and their tags would wait that
        long before blinking. Such tags are re-slotted to their own slots with a fresh epoch.
        """
        lead = self.config.reslot_lead_superframes
        for tag in list(self._tags.values()):
            if tag.epoch <= superframe + lead + 1:
                continue
            log.info("MAC: tag %s had epoch %d, the gateway is at superframe %d: re-slotting",
                     tag.eui, tag.epoch, superframe)
            tag.epoch = superframe + lead
            if tag.state != "reserved":
                self._send_reslot(tag)
            self._call(self.on_assignment, tag.assignment())

    # -- housekeeping ---------------------------------------------------------------------------

    async def _housekeeping(self) -> None:
        while True:
            await asyncio.sleep(self.config.tick_s)
            try:
                self._tick(self._now())
            except Exception as exc:  # one bad tag must not stop the MAC
                self._warn("tick", "MAC: housekeeping failed: %s", exc, exc_info=exc)

    def _tick(self, now: float) -> None:
        cfg = self.config
        self._update_bits()
        for tag in list(self._tags.values()):
            # A tag still being assigned may be quiet while it waits for its epoch or a lost accept
            # is repeated: its silence counts once the repeats are spent.
            assigning = tag.state == "assigning" and self.onboarding.pending(eui_int(tag.eui))
            if (not assigning and tag.last_heard is not None
                    and now - tag.last_heard > cfg.silence_timeout_s):
                log.info("MAC: tag %s silent for %.0f s: removed", tag.eui, now - tag.last_heard)
                self.counters.timeouts += 1
                self._send_leave(tag.short_id, LeaveReason.TIMEOUT)
                self._drop(tag)
                self._call(self.on_removed, tag.eui)

    def _update_bits(self) -> None:
        """``short_id_bits = "auto"``: 16-bit ids once the receivers send extended reports only."""
        if self.config.short_id_bits != "auto" or self.reports_seen is None:
            return
        compact, extended = self.reports_seen()
        bits = 16 if extended and not compact else 8
        if bits != self._bits:
            log.info("MAC: the receivers send %s reports: %d-bit short ids from now on",
                     "extended" if bits == 16 else "13-byte", bits)
            if bits == 8 and any(t.short_id > SHORT_ID_MAX_COMPACT for t in self._tags.values()):
                self._warn("bits", "MAC: receivers send 13-byte reports again: tags with short ids above "
                                   "%d cannot be told apart by them", SHORT_ID_MAX_COMPACT)
            self._bits = bits

    # -- helpers --------------------------------------------------------------------------------

    def _current_superframe(self) -> int:
        us = self.gateway.gateway_time_us()
        return 0 if us is None else int(us // (self.config.superframe_s * 1e6))

    def _host_time_of_superframe(self, superframe: int) -> float:
        """Loop time at which ``superframe`` starts, by the gateway clock (now if unknown)."""
        now = self._now()
        us = self.gateway.gateway_time_us()
        if us is None:
            return now
        return now + max(superframe * self.config.superframe_s - us * 1e-6, 0.0)

    def _effective_superframe(self) -> int:
        """The superframe from which a change made now holds (a few ahead of the gateway clock)."""
        us = self.gateway.gateway_time_us()
        if us is None:
            return 0
        return int(us // (self.config.superframe_s * 1e6)) + self.config.reslot_lead_superframes

    def _call(self, cb: Callable[[Any], Any] | None, arg: Any) -> None:
        if cb is None:
            return
        try:
            cb(arg)
        except Exception as exc:
            self.counters.callback_errors += 1
            self._warn("callback", "MAC: callback %s failed: %s", getattr(cb, "__name__", cb), exc,
                       exc_info=exc)


async def _wait(event: asyncio.Event, timeout_s: float) -> None:
    """Until ``event`` is set or ``timeout_s`` passed. (``asyncio.wait_for`` on 3.11 can swallow a
    cancellation that coincides with the event; ``asyncio.timeout`` cannot.)"""
    try:
        async with asyncio.timeout(timeout_s):
            await event.wait()
    except TimeoutError:
        pass


def config_from_options(options: dict[str, Any], join: str = "open") -> MacConfig:
    """A :class:`MacConfig` from the ``[mac]`` table's keys; unknown keys raise :class:`ConfigError`."""
    names = {f.name for f in dataclasses.fields(MacConfig)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(None, f"mac.{unknown[0]}", f"unknown key (known: {', '.join(sorted(names))})")
    opts = dict(options)
    if "join_sync_delays_s" in opts and isinstance(opts["join_sync_delays_s"], list):
        opts["join_sync_delays_s"] = tuple(opts["join_sync_delays_s"])
    return MacConfig(**{"join": join, **opts})
