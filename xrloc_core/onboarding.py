"""Onboarding many tags over LoRa: short ids, join rounds and the gateway's downlink queue. Pure.

The arithmetic (docs/mac.md, SF7 / 125 kHz / CR 4/5): a JOIN_REQUEST is 51.5 ms on air, a one-tag
assignment 56.6 ms, and the gateway is half duplex. Tags asking at random (pure ALOHA) reach at most
18 % of the channel, so 1000 tags would need 280 s of uplink time alone; 10 tags switched on
together collide for seconds. But the receivers hear every tag before it joins - it blinks
unscheduled with its factory address (the low 16 bits of its EUI, or 8 with 13-byte reports) - so
the gateway knows who is waiting without asking. It therefore *polls*:

1. **Join round.** JOIN_SLOTS names up to ``poll_max`` factory addresses heard on UWB and not yet
   assigned; slot ``i`` (``slot_s`` long, starting 1 ms after the packet ends) belongs to the
   ``i``-th. When it has polled everyone it knows, ``open_slots`` random-access slots follow for
   tags the receivers cannot hear. The gateway transmits nothing while the round lasts.
2. **Batched accepts.** Every join heard is assigned at once (a short id, a slot class from the
   :class:`~xrloc_core.schedule.Schedule`) and answered by JOIN_ACCEPT, 15 tags per packet (24.6 ms
   of air per tag instead of 56.6), carrying the time so the tag blinks in its slot right away.
3. **Repeat** until no unknown address is left. An accept not confirmed (the tag heard in its slot)
   within ``assign_retry_s`` is sent again; a tag whose join request was lost is polled again.

Tags the receivers do not hear join by unsolicited requests (binary exponential back-off, the tag
side) or in open slots. :class:`Onboarding` decides what to send; the caller owns the radio and the
clock (all times are the caller's seconds) and the syncs.

Admission either happens here (:meth:`Onboarding.join_heard`: a short id from :class:`ShortIds` and
slots from the schedule, as the simulated room's reference controller does) or in the caller
(:meth:`Onboarding.admit`: the daemon's MAC applies its join policy, reservations and short-id rules
and hands over the result); the round and accept queue is the same for both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from .schedule import Allocation, CapacityError, Schedule, ScheduleError
from .wire.mac import ACCEPT_MAX, POLL_MAX, SHORT_ID_MAX, SHORT_ID_MAX_COMPACT, SHORT_ID_MIN

JOIN_REQUEST_B = 16
"""LoRa payload of a JOIN_REQUEST (wire.mac, version 2)."""
JOIN_GAP_S = 0.001
"""From the end of JOIN_SLOTS to its first slot: the SX1272's TX-to-RX turnaround and the tag's."""
JOIN_GUARD_S = 0.002
"""Join slot = request airtime + this: a tag's timing error after one downlink is microseconds;
the rest is its radio's RX-to-TX turnaround."""
POLL_ROUND = 50
"""Addresses polled per round: 50 x 54 ms = 2.7 s of slots, then 4 accept packets (1.5 s). Smaller
rounds start answering sooner, larger ones spend less on the JOIN_SLOTS packet itself; 1000 tags
take about the same time either way (docs/mac.md)."""
OPEN_SLOTS = 2
"""Random-access slots after a round that polled everyone: for tags the receivers do not hear."""
ASSIGN_RETRY_S = 1.0
"""An accept not confirmed this long after it went out is repeated (lost downlink); a slow tag gets
two of its blink periods more, since it is confirmed only by a blink in its slot."""
POLL_SETTLE_S = 0.2
"""A round that would poll fewer than ``poll_round`` addresses waits until no new address has come
for this long: tags switched on together are all heard within a few of their blinks (10 ms at
100 Hz), and a round of 50 costs little more air than a round of 5."""
CONFIRM_PERIODS = 2.0
"""Blink periods a tag has to be heard in its slot after the accept (on top of ``assign_retry_s``)
before the accept is repeated: a caller that confirms after several blinks passes more."""
ASSIGN_ATTEMPTS = 10
UNKNOWN_FORGET_S = 5.0
"""An address not heard on UWB for this long is not polled (it left, or it was a corrupted report)."""


def join_slot_s(airtime: Callable[[int], float]) -> float:
    """Length of one join slot, rounded up to whole milliseconds (JOIN_SLOTS carries milliseconds)."""
    return math.ceil((airtime(JOIN_REQUEST_B) + JOIN_GUARD_S) * 1000.0) / 1000.0


class ShortIds:
    """Short id allocation. 16-bit ids by default; ``bits=8`` for receivers with 13-byte reports.

    A tag keeps its factory address (EUI low 16 or 8 bits) as its short id when that is free, so its
    UWB address never changes on joining; otherwise the lowest free id that is nobody's factory
    address that we know of is taken.
    """

    def __init__(self, bits: int = 16) -> None:
        if bits not in (8, 16):
            raise ValueError("short ids are 8 or 16 bits")
        self.bits = bits
        self.max = SHORT_ID_MAX if bits == 16 else SHORT_ID_MAX_COMPACT
        self.owner: dict[int, int] = {}
        self._next = SHORT_ID_MIN

    def factory(self, eui: int) -> int:
        return eui & ((1 << self.bits) - 1)

    def take(self, eui: int, avoid: set[int] | frozenset[int] = frozenset()) -> int | None:
        own = self.factory(eui)
        if SHORT_ID_MIN <= own <= self.max and self.owner.get(own, eui) == eui:
            self.owner[own] = eui
            return own
        for s in range(SHORT_ID_MIN, self.max + 1):
            if s not in self.owner and s not in avoid:
                self.owner[s] = eui
                return s
        return None

    def free(self, short_id: int) -> None:
        self.owner.pop(short_id, None)


@dataclass
class Joined:
    """One tag the onboarding has assigned."""

    eui: int
    short_id: int
    alloc: Allocation
    heard_t: float
    accepts_sent: int = 0
    next_accept: float = 0.0
    confirmed: bool = False
    owned: bool = True
    """Its short id and slots were allocated here (:meth:`Onboarding.join_heard`), not by the caller."""
    factory: int | None = None
    """The address it blinks with until its accept arrives (its EUI's low bits)."""


@dataclass(frozen=True)
class RoundPlan:
    """A JOIN_SLOTS to send: ``polled`` factory addresses, ``open_slots``, slot length (s)."""

    polled: tuple[int, ...]
    open_slots: int
    slot_s: float


@dataclass(frozen=True)
class AcceptPlan:
    """A JOIN_ACCEPT to send: its tags (at most 15), assigned from the superframe the caller stamps."""

    tags: tuple[Joined, ...]


@dataclass
class OnboardingCounters:
    rounds: int = 0
    polled: int = 0
    accepts: int = 0
    accepted_tags: int = 0
    repeats: int = 0
    joins: int = 0
    refused: int = 0
    round_airtime_s: float = 0.0
    accept_airtime_s: float = 0.0
    extra: dict[str, int] = field(default_factory=dict)


class Onboarding:
    """The gateway's onboarding queue: join rounds, assignments and batched accepts. Pure, synchronous.

    Feed it :meth:`address_heard` for UWB blinks, :meth:`join_heard` for JOIN_REQUESTs and
    :meth:`confirmed` when a tag is heard in its slot; when the radio is free and
    :meth:`listening_until` has passed, :meth:`next_downlink` says what to send (an
    :class:`AcceptPlan`, a :class:`RoundPlan` or ``None``); after sending, :meth:`sent` with the
    transmission's start and airtime.
    """

    def __init__(self, schedule: Schedule, *, airtime: Callable[[int], float], address_bits: int = 16,
                 poll_round: int = POLL_ROUND, open_slots: int = OPEN_SLOTS,
                 assign_retry_s: float = ASSIGN_RETRY_S, assign_attempts: int = ASSIGN_ATTEMPTS,
                 poll_settle_s: float = POLL_SETTLE_S, confirm_periods: float = CONFIRM_PERIODS) -> None:
        if not 1 <= poll_round <= POLL_MAX:
            raise ValueError(f"poll_round must be 1..{POLL_MAX}")
        self.schedule = schedule
        self.airtime = airtime
        self.ids = ShortIds(address_bits)
        self.poll_round = poll_round
        self.open_slots = open_slots
        self.assign_retry_s = assign_retry_s
        self.assign_attempts = assign_attempts
        self.poll_settle_s = poll_settle_s
        self.confirm_periods = confirm_periods
        self._last_new = -math.inf
        self.slot_s = join_slot_s(airtime)
        self.tags: dict[int, Joined] = {}
        self._by_short: dict[int, int] = {}
        self._factory: dict[int, int] = {}
        """Factory address -> EUI of assigned tags (still blinking with it until their accept arrives)."""
        self._unknown: dict[int, float] = {}
        """Factory addresses heard on UWB and assigned to nobody -> last heard."""
        self._listen_until = -math.inf
        self._round: RoundPlan | None = None
        self.counters = OnboardingCounters()

    # -- inputs ---------------------------------------------------------------------------------

    def address_heard(self, address: int, t: float) -> None:
        """A UWB blink carried ``address``: if no tag has it, an unjoined tag is waiting."""
        if address in self._by_short or address in self._factory or not address:
            return
        if address not in self._unknown:
            self._last_new = t
        self._unknown[address] = t

    def join_heard(self, eui: int, rate_hz: float, t: float) -> Joined | None:
        """A JOIN_REQUEST: assign (or find) the tag; ``None`` when it cannot be admitted (full)."""
        self.counters.joins += 1
        tag = self.tags.get(eui)
        if tag is None:
            short = self.ids.take(eui, avoid=set(self._unknown))
            if short is None:
                self.counters.refused += 1
                return None
            try:
                alloc = self.schedule.allocate(f"{eui:016x}", rate_hz)
            except (CapacityError, ScheduleError):
                self.ids.free(short)
                self.counters.refused += 1
                return None
            tag = Joined(eui, short, alloc, t, factory=self.ids.factory(eui))
            self._insert(tag)
        else:
            self._again(tag, t)
        self._unknown.pop(self.ids.factory(eui), None)
        self._unknown.pop(tag.short_id, None)
        return tag

    def admit(self, eui: int, short_id: int, alloc: Allocation, t: float, *, factory: int) -> Joined:
        """Queue the JOIN_ACCEPT of a tag the caller admitted itself (``short_id`` and ``alloc`` are
        the caller's, never freed here; ``factory``: the address it blinks with until then). A tag
        already queued takes the new id and slots; one that asks again is answered at once."""
        self.counters.joins += 1
        tag = self.tags.get(eui)
        if tag is None:
            tag = Joined(eui, short_id, alloc, t, owned=False, factory=factory)
            self._insert(tag)
        else:
            if tag.short_id != short_id:
                self._by_short.pop(tag.short_id, None)
                self._by_short[short_id] = eui
                tag.short_id = short_id
            tag.alloc = alloc
            self._again(tag, t)
        self._unknown.pop(factory, None)
        self._unknown.pop(short_id, None)
        return tag

    def _insert(self, tag: Joined) -> None:
        self.tags[tag.eui] = tag
        self._by_short[tag.short_id] = tag.eui
        if tag.factory is not None:
            self._factory[tag.factory] = tag.eui

    @staticmethod
    def _again(tag: Joined, t: float) -> None:
        if tag.confirmed or tag.accepts_sent:
            # asked again: it lost its assignment (or never heard the accept); answer at once
            tag.confirmed = False
            tag.accepts_sent = 0
            tag.next_accept = t

    def confirmed(self, eui: int) -> None:
        """The tag was heard in its slot: no more accepts for it."""
        tag = self.tags.get(eui)
        if tag is not None:
            tag.confirmed = True

    def remove(self, eui: int) -> None:
        """Forget a tag (left, removed); what was allocated here is freed."""
        tag = self.tags.pop(eui, None)
        if tag is None:
            return
        if self._by_short.get(tag.short_id) == eui:
            del self._by_short[tag.short_id]
        if tag.factory is not None and self._factory.get(tag.factory) == eui:
            del self._factory[tag.factory]
        if not tag.owned:
            return
        self.ids.free(tag.short_id)
        key = f"{eui:016x}"
        if key in self.schedule:
            self.schedule.free(key)

    def pending(self, eui: int) -> bool:
        """Whether the tag's accept is still being repeated (sent or due, not confirmed, attempts left)."""
        tag = self.tags.get(eui)
        return tag is not None and not tag.confirmed and tag.accepts_sent < self.assign_attempts

    def eui_of_factory(self, address: int) -> int | None:
        """The tag that blinks with factory ``address`` while its accept is under way, else ``None``."""
        eui = self._factory.get(address)
        tag = None if eui is None else self.tags.get(eui)
        return eui if tag is not None and not tag.confirmed else None

    # -- outputs --------------------------------------------------------------------------------

    @property
    def waiting(self) -> int:
        """Addresses heard that nobody holds: unjoined tags blinking unscheduled."""
        return len(self._unknown)

    def listening_until(self) -> float:
        """While a join round lasts the gateway must not transmit."""
        return self._listen_until

    def next_downlink(self, t: float) -> AcceptPlan | RoundPlan | None:
        """What to send now (the radio is free and no round is open), or ``None``."""
        if t < self._listen_until:
            return None
        due = [g for g in self.tags.values()
               if not g.confirmed and g.next_accept <= t and g.accepts_sent < self.assign_attempts]
        if due:
            due.sort(key=lambda g: (g.accepts_sent, g.heard_t))
            return AcceptPlan(tuple(due[:ACCEPT_MAX]))
        horizon = t - UNKNOWN_FORGET_S
        for a in [a for a, seen in self._unknown.items() if seen < horizon]:
            del self._unknown[a]
        if not self._unknown:
            return None
        if len(self._unknown) < self.poll_round and t - self._last_new < self.poll_settle_s:
            return None  # more are being heard: one larger round is cheaper than several small ones
        waiting = sorted(self._unknown, key=self._unknown.__getitem__)
        polled = tuple(waiting[:self.poll_round])
        open_slots = self.open_slots if len(waiting) <= self.poll_round else 0
        return RoundPlan(polled, open_slots, self.slot_s)

    def sent(self, plan: AcceptPlan | RoundPlan, start: float, airtime_s: float) -> None:
        """``plan`` went on air at ``start`` for ``airtime_s``."""
        c = self.counters
        end = start + airtime_s
        if isinstance(plan, AcceptPlan):
            c.accepts += 1
            c.accepted_tags += len(plan.tags)
            c.accept_airtime_s += airtime_s
            for g in plan.tags:
                c.repeats += g.accepts_sent > 0
                g.accepts_sent += 1
                g.next_accept = end + self.assign_retry_s + self.confirm_periods / g.alloc.rate_hz
            return
        c.rounds += 1
        c.polled += len(plan.polled)
        c.round_airtime_s += airtime_s
        n = len(plan.polled) + plan.open_slots
        self._listen_until = end + JOIN_GAP_S + n * plan.slot_s + JOIN_GAP_S
        for a in plan.polled:
            # polled now: wait for its request (it is polled again in the next round if it was lost)
            self._unknown.pop(a, None)

    def status(self) -> dict[str, object]:
        c = self.counters
        return {"tags": len(self.tags), "confirmed": sum(g.confirmed for g in self.tags.values()),
                "waiting": len(self._unknown), "rounds": c.rounds, "polled": c.polled, "accepts": c.accepts,
                "accepted_tags": c.accepted_tags, "repeats": c.repeats, "joins": c.joins, "refused": c.refused,
                "round_airtime_s": round(c.round_airtime_s, 3), "accept_airtime_s": round(c.accept_airtime_s, 3)}
