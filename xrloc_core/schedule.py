"""The TDMA schedule of the UWB blinks: a superframe of slots, periodic tags, and the drift budget.

The superframe is ``superframe_slots`` slots of ``slot_s`` (the paper: 1000 x 1 ms = 1 s). A tag with
period ``p`` slots and offset ``o`` (``0 <= o < p``) blinks in slots ``o, o + p, o + 2p, ...`` of every
superframe, i.e. it owns the residue class ``o mod p``. Only periods that divide the superframe keep
that pattern identical in every superframe, so the schedule grants only those periods (for 1000 slots:
1, 2, 4, 5, 8, 10, 20, 25, 40, 50, 100, 125, 200, 250, 500, 1000 slots, i.e. 1000 ... 1 Hz).

Rate policy: a request of ``r`` Hz gets the *largest* granted period whose rate is at least ``r``
(rounded up: the tag blinks at least as often as asked, never less), e.g. 60 Hz -> 100 Hz, 30 Hz ->
40 Hz, 0.2 Hz -> 1 Hz. The granted rate is reported in the :class:`Grant` / :class:`Allocation`.
Rates above one blink per slot are refused with :class:`ScheduleError`.

Collision freedom: two classes ``o1 mod p1`` and ``o2 mod p2`` share a slot iff
``o1 = o2 (mod gcd(p1, p2))``. The schedule keeps an owner per slot and only hands out a class whose
slots are all free, so assigned slot sets are disjoint by construction. Note what this implies for
capacity: a 500 Hz tag (period 2) and a 200 Hz tag (period 5) can never coexist although they use
70 % of the slots, because gcd(2, 5) = 1. Capacity is therefore "a free class of the asked period
exists", not "enough free slots"; :class:`CapacityError` reports both.

Placement (which free class to take) decides how much room is left for later, faster tags. The
policy is buddy-like over the divisor lattice: among the free offsets, take the one that breaks the
fewest still-whole classes, modulus by modulus in :attr:`Schedule.priority` order, lowest offset last.
That order is first the *main chain* of periods that divide each other, built by alternating the
superframe's prime factors (1000: 1 | 2 | 10 | 20 | 100 | 200 | 1000 slots, i.e. 1000, 500, 100, 50,
10, 5 and 1 Hz: the rates tags usually ask for), then the remaining divisors ascending. Slow tags
thereby pack into the classes other slow tags already opened and fast tags keep finding whole
classes: with main-chain rates only, additions never fail while the total rate fits. Frees can still
fragment the superframe; :meth:`Schedule.plan_repack` then computes a fresh packing that the MAC
applies by re-slotting the tags that move.

Drift budget (FACTS.md, paper section 5): ``drift_s(5, 100) = 500 us`` for one 5 ppm clock over the
100 s sync period; tag and gateway both at +-5 ppm give up to 1 ms, a whole slot. A blink takes about
0.17 ms on air, so centred in a 1 ms slot it has :func:`guard_s` = 0.415 ms of margin each side.
:class:`DriftBudget` combines these; docs/mac.md explains how rate discipline makes 100 s work.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

from .errors import XrlocError

SUPERFRAME_SLOTS = 1000
"""Slots per superframe (the paper: 1000 location updates per second in total)."""
SLOT_S = 1e-3
"""Slot width (the paper): about 6 blink airtimes, room for the guard against clock drift."""
BLINK_AIRTIME_S = 0.17e-3
"""Time on air of a 12-14 byte UWB blink at 6.8 Mb/s with its preamble (FACTS.md: about 0.17 ms)."""
CLOCK_TOLERANCE_PPM = 5.0
"""Crystal tolerance of tag and gateway (FACTS.md, paper section 5)."""
DISCIPLINED_RESIDUAL_PPM = 0.5
"""Rate error left after a tag disciplines its clock from two syncs 100 s apart: sync time stamps jitter
by tens of microseconds on LoRa, 50 us / 100 s = 0.5 ppm; temperature drift of a crystal is below that
within minutes."""


class ScheduleError(XrlocError):
    """A schedule request that can never be satisfied as asked (bad rate, unknown tag, overlap)."""


class CapacityError(XrlocError):
    """No free slot class for the asked rate. Attributes say what was asked and what is free.

    ``requested_rate_hz`` (as asked), ``rate_hz`` and ``period_slots`` (as it would be granted),
    ``free_slots`` (count), ``max_free_rate_hz`` (fastest rate still grantable, 0 when full).
    """

    def __init__(self, requested_rate_hz: float, rate_hz: float, period_slots: int, free_slots: int,
                 total_slots: int, max_free_rate_hz: float, message: str | None = None) -> None:
        self.requested_rate_hz = requested_rate_hz
        self.rate_hz = rate_hz
        self.period_slots = period_slots
        self.free_slots = free_slots
        self.total_slots = total_slots
        self.max_free_rate_hz = max_free_rate_hz
        if max_free_rate_hz > 0:
            what = f"the fastest rate still available is {max_free_rate_hz:g} Hz"
        else:
            what = "no rate is available"
        super().__init__(message or
            f"cannot schedule {requested_rate_hz:g} Hz (granted as {rate_hz:g} Hz, one slot in "
            f"{period_slots}): {free_slots} of {total_slots} slots are free and {what}; "
            f"lower the rate or remove a tag")


@dataclass(frozen=True)
class Grant:
    """A rate request rounded to the schedule: ``period_slots`` divides the superframe."""

    requested_rate_hz: float
    rate_hz: float
    period_slots: int


@dataclass(frozen=True)
class Allocation:
    """Tag ``key`` owns slots ``slot, slot + period_slots, ...`` of each superframe (``slot < period``)."""

    key: str
    slot: int
    period_slots: int
    rate_hz: float

    def slots(self, superframe_slots: int) -> range:
        """The slot numbers (0 .. superframe_slots - 1) this allocation occupies."""
        return range(self.slot, superframe_slots, self.period_slots)


def divisors(n: int) -> list[int]:
    """All positive divisors of ``n`` in ascending order."""
    small = [d for d in range(1, math.isqrt(n) + 1) if n % d == 0]
    return sorted(set(small + [n // d for d in small]))


def prime_factors(n: int) -> list[int]:
    """Prime factors of ``n`` with multiplicity, ascending (1000 -> 2, 2, 2, 5, 5, 5)."""
    out, d = [], 2
    while d * d <= n:
        while n % d == 0:
            out.append(d)
            n //= d
        d += 1
    if n > 1:
        out.append(n)
    return out


def main_chain(n: int) -> list[int]:
    """Divisors of ``n`` that divide each other, alternating prime factors (1000 -> 1, 2, 10, ..., 1000)."""
    left = prime_factors(n)
    chain, last = [1], 0
    while left:
        nxt = next((f for f in left if f != last), left[0])
        left.remove(nxt)
        chain.append(chain[-1] * nxt)
        last = nxt
    return chain


class Schedule:
    """Slot ownership of one superframe. Pure and synchronous; the MAC controller owns one.

    Keys are opaque strings (the MAC uses the tag's EUI-64). Every mutating method either succeeds
    completely or raises and leaves the schedule unchanged.
    """

    def __init__(self, superframe_slots: int = SUPERFRAME_SLOTS, slot_s: float = SLOT_S) -> None:
        if superframe_slots < 1 or int(superframe_slots) != superframe_slots:
            raise ScheduleError(f"superframe_slots must be a positive integer, got {superframe_slots!r}")
        if not (slot_s > 0 and math.isfinite(slot_s)):
            raise ScheduleError(f"slot_s must be a positive number of seconds, got {slot_s!r}")
        self.superframe_slots = int(superframe_slots)
        self.slot_s = float(slot_s)
        self.periods = divisors(self.superframe_slots)
        chain = main_chain(self.superframe_slots)
        # Moduli whose whole classes placement protects, most valuable first (1 and the frame itself
        # are trivially whole or broken for every candidate).
        self.priority = [q for q in chain + [d for d in self.periods if d not in chain]
                         if 1 < q < self.superframe_slots]
        self._owner = np.full(self.superframe_slots, -1, dtype=np.int64)
        self._alloc: dict[str, Allocation] = {}
        self._index: dict[str, int] = {}
        self._names: dict[int, str] = {}
        self._next_index = 0

    # -- rates ----------------------------------------------------------------------------------

    @property
    def superframe_s(self) -> float:
        return self.superframe_slots * self.slot_s

    def rate_of(self, period_slots: int) -> float:
        """Blink rate in Hz of a tag with this period."""
        return 1.0 / (period_slots * self.slot_s)

    def grant(self, rate_hz: float) -> Grant:
        """Round ``rate_hz`` up to the nearest rate whose period divides the superframe."""
        try:
            rate = float(rate_hz)
        except (TypeError, ValueError):
            raise ScheduleError(f"rate must be a number of Hz, got {rate_hz!r}") from None
        if not (rate > 0 and math.isfinite(rate)):
            raise ScheduleError(f"rate must be a positive number of Hz, got {rate_hz!r}")
        max_rate = self.rate_of(1)
        # A relative tolerance so that 100 Hz asked with float noise still maps onto 10 slots.
        ideal = 1.0 / (rate * self.slot_s)
        if ideal < 1.0 - 1e-9:
            raise ScheduleError(f"{rate:g} Hz is faster than one blink per {self.slot_s * 1e3:g} ms slot; "
                                f"the most a tag can get is {max_rate:g} Hz")
        period = max(p for p in self.periods if p <= ideal * (1.0 + 1e-9))
        return Grant(rate, self.rate_of(period), period)

    # -- queries --------------------------------------------------------------------------------

    def __contains__(self, key: object) -> bool:
        return key in self._alloc

    def __len__(self) -> int:
        return len(self._alloc)

    def __iter__(self) -> Iterator[Allocation]:
        return iter(list(self._alloc.values()))

    def get(self, key: str) -> Allocation | None:
        return self._alloc.get(key)

    def owner(self, slot: int) -> str | None:
        """Key of the tag owning ``slot`` (taken modulo the superframe), or ``None``."""
        idx = int(self._owner[int(slot) % self.superframe_slots])
        return None if idx < 0 else self._names[idx]

    def owner_at(self, time_in_superframe_s: float) -> str | None:
        """Key owning the slot in which a time (s since the superframe start) falls."""
        return self.owner(int(math.floor(time_in_superframe_s / self.slot_s)))

    @property
    def used_slots(self) -> int:
        return int(np.count_nonzero(self._owner >= 0))

    @property
    def free_slots(self) -> int:
        return self.superframe_slots - self.used_slots

    def free_offsets(self, period_slots: int) -> np.ndarray:
        """Offsets (ascending) whose whole class modulo ``period_slots`` is free."""
        busy = (self._owner >= 0).reshape(-1, period_slots).any(axis=0)
        return np.flatnonzero(~busy)

    def max_free_rate_hz(self) -> float:
        """The fastest rate a new tag could still get without moving anyone (0 when full)."""
        for p in self.periods:
            if self.free_offsets(p).size:
                return self.rate_of(p)
        return 0.0

    def occupancy(self) -> dict[str, object]:
        """A JSON-able summary: slot counts, fraction used, tags, fastest free rate."""
        used = self.used_slots
        return {
            "superframe_slots": self.superframe_slots,
            "slot_s": self.slot_s,
            "used_slots": used,
            "free_slots": self.superframe_slots - used,
            "fraction": used / self.superframe_slots,
            "tags": len(self._alloc),
            "max_free_rate_hz": self.max_free_rate_hz(),
        }

    # -- mutation -------------------------------------------------------------------------------

    def allocate(self, key: str, rate_hz: float) -> Allocation:
        """Give ``key`` (not yet scheduled) a collision-free class for ``rate_hz`` (rounded up).

        Raises :class:`CapacityError` when no class of that period is free and
        :class:`ScheduleError` when ``key`` is already scheduled or the rate is invalid.
        """
        if key in self._alloc:
            raise ScheduleError(f"tag {key} already has slot {self._alloc[key].slot}; use reallocate")
        g = self.grant(rate_hz)
        slot = self._choose(g.period_slots, self._owner >= 0)
        if slot is None:
            raise self._capacity_error(g)
        return self._put(Allocation(key, slot, g.period_slots, g.rate_hz))

    def place(self, key: str, slot: int, period_slots: int) -> Allocation:
        """Put ``key`` at an exact class (restoring persisted assignments). Raises on any overlap."""
        period = int(period_slots)
        if period not in self.periods:
            raise ScheduleError(f"period {period_slots!r} slots does not divide the "
                                f"{self.superframe_slots}-slot superframe")
        if not 0 <= int(slot) < period:
            raise ScheduleError(f"slot {slot!r} must lie in 0 .. {period - 1} for a period of {period}")
        old = self._alloc.get(key)
        owners = self._owner[int(slot)::period]
        clash = {int(i) for i in owners if i >= 0 and (old is None or i != self._index[key])}
        if clash:
            names = ", ".join(sorted(self._names[i] for i in clash))
            raise ScheduleError(f"slot {slot} every {period} overlaps the slots of {names}")
        if old is not None:
            self._drop(key)
        return self._put(Allocation(key, int(slot), period, self.rate_of(period)))

    def reallocate(self, key: str, rate_hz: float | None = None, *, move: bool = False) -> Allocation:
        """Re-slot ``key``: a new rate (``rate_hz``) and/or, with ``move``, a different offset.

        The tag's own slots count as free while choosing. Without ``move`` and with an unchanged
        period the current allocation is returned. On failure nothing changes.
        """
        old = self._alloc.get(key)
        if old is None:
            raise ScheduleError(f"tag {key} is not scheduled")
        g = self.grant(old.rate_hz if rate_hz is None else rate_hz)
        if not move and g.period_slots == old.period_slots:
            return old
        busy = (self._owner >= 0) & (self._owner != self._index[key])
        exclude = old.slot if move and g.period_slots == old.period_slots else None
        slot = self._choose(g.period_slots, busy, exclude=exclude)
        if slot is None:
            raise self._capacity_error(g, busy)
        self._drop(key)
        return self._put(Allocation(key, slot, g.period_slots, g.rate_hz))

    def free(self, key: str) -> Allocation:
        """Release ``key``'s slots; returns what it had."""
        if key not in self._alloc:
            raise ScheduleError(f"tag {key} is not scheduled")
        return self._drop(key)

    def plan_repack(self, extra: Iterable[tuple[str, float]] = (),
                    rates: dict[str, float] | None = None) -> dict[str, Allocation] | None:
        """A fresh packing of every tag plus ``extra`` (key, rate) requests, or ``None`` if none fits.

        ``rates`` gives scheduled tags a new rate (a rate change that fits only if others move).
        Tags are placed fastest first with the same placement policy, keeping a tag's current offset
        when it is still free so that as few tags as possible move. The schedule is not changed:
        apply the plan with :meth:`apply`.
        """
        rates = rates or {}
        unknown = sorted(set(rates) - set(self._alloc))
        if unknown:
            raise ScheduleError(f"tag {unknown[0]} is not scheduled")
        want = []
        for a in self._alloc.values():
            if a.key in rates:
                period = self.grant(rates[a.key]).period_slots
                want.append((a.key, period, a.slot if period == a.period_slots else -1))
            else:
                want.append((a.key, a.period_slots, a.slot))
        for key, rate in extra:
            if key in self._alloc:
                raise ScheduleError(f"tag {key} already has a slot")
            want.append((key, self.grant(rate).period_slots, -1))
        want.sort(key=lambda w: (w[1], w[0]))
        # Keeping offsets moves fewer tags but can block a packing that exists: then pack afresh.
        for keep_current in (True, False):
            plan = self._pack(want, keep_current)
            if plan is not None:
                return plan
        return None

    def _pack(self, want: list[tuple[str, int, int]], keep_current: bool) -> dict[str, Allocation] | None:
        busy = np.zeros(self.superframe_slots, dtype=bool)
        plan: dict[str, Allocation] = {}
        for period in sorted({w[1] for w in want}):
            group = [w for w in want if w[1] == period]
            movers = []
            for key, _, current in group:  # those who can stay go first, so that fewer move
                if keep_current and current >= 0 and not busy[current::period].any():
                    busy[current::period] = True
                    plan[key] = Allocation(key, current, period, self.rate_of(period))
                else:
                    movers.append(key)
            for key in movers:
                slot = self._choose(period, busy)
                if slot is None:
                    return None
                busy[slot::period] = True
                plan[key] = Allocation(key, slot, period, self.rate_of(period))
        return plan

    def apply(self, plan: dict[str, Allocation]) -> list[Allocation]:
        """Replace the schedule by ``plan`` (from :meth:`plan_repack`); returns the changed entries."""
        owner = np.full(self.superframe_slots, -1, dtype=np.int64)
        for a in plan.values():
            if (owner[a.slot::a.period_slots] >= 0).any():
                raise ScheduleError(f"plan overlaps at tag {a.key}")
            owner[a.slot::a.period_slots] = 0
        changed = [a for k, a in plan.items() if self._alloc.get(k) != a]
        for key in list(self._alloc):
            self._drop(key)
        for a in plan.values():
            self._put(a)
        return changed

    # -- internals ------------------------------------------------------------------------------

    def _capacity_error(self, g: Grant, busy: np.ndarray | None = None) -> CapacityError:
        busy = self._owner >= 0 if busy is None else busy
        free = int(np.count_nonzero(~busy))
        fastest = 0.0
        for p in self.periods:
            if (~busy.reshape(-1, p).any(axis=0)).any():
                fastest = self.rate_of(p)
                break
        return CapacityError(g.requested_rate_hz, g.rate_hz, g.period_slots, free,
                             self.superframe_slots, fastest)

    def _choose(self, period: int, busy: np.ndarray, exclude: int | None = None) -> int | None:
        """The free offset for ``period`` that breaks the fewest whole classes of small moduli."""
        cand = np.flatnonzero(~busy.reshape(-1, period).any(axis=0))
        if exclude is not None:
            cand = cand[cand != exclude]
        if cand.size == 0:
            return None
        for q in self.priority:
            if cand.size == 1:
                break
            whole = ~busy.reshape(-1, q).any(axis=0)  # (q,) class r mod q entirely free
            g = math.gcd(period, q)
            # The tag's slots fall into the classes r = o (mod g) of modulus q: count the whole ones.
            broken = whole.reshape(q // g, g).sum(axis=0)[cand % g]
            cand = cand[broken == broken.min()]
        return int(cand[0])

    def _put(self, a: Allocation) -> Allocation:
        idx = self._next_index
        self._next_index += 1
        self._owner[a.slot::a.period_slots] = idx
        self._alloc[a.key] = a
        self._index[a.key] = idx
        self._names[idx] = a.key
        return a

    def _drop(self, key: str) -> Allocation:
        a = self._alloc.pop(key)
        idx = self._index.pop(key)
        del self._names[idx]
        self._owner[self._owner == idx] = -1
        return a


# -- drift arithmetic ------------------------------------------------------------------------------

def drift_s(ppm: float, interval_s: float) -> float:
    """Time error (s) a clock off by ``ppm`` accumulates over ``interval_s``."""
    return abs(ppm) * 1e-6 * interval_s


def guard_s(slot_s: float = SLOT_S, airtime_s: float = BLINK_AIRTIME_S) -> float:
    """Margin (s) on each side of a blink centred in its slot before it spills into a neighbour."""
    if airtime_s >= slot_s:
        raise ScheduleError(f"a blink of {airtime_s * 1e3:g} ms does not fit a {slot_s * 1e3:g} ms slot")
    return (slot_s - airtime_s) / 2.0


def max_sync_period_s(guard: float, relative_ppm: float, sync_error_s: float = 0.0) -> float:
    """Longest sync period keeping a clock ``relative_ppm`` off within ``guard`` s of its slot centre."""
    budget = guard - sync_error_s
    if budget <= 0:
        return 0.0
    if relative_ppm == 0:
        return math.inf
    return budget / (abs(relative_ppm) * 1e-6)


@dataclass(frozen=True)
class DriftBudget:
    """The worst-case timing of a blink within its slot between two syncs.

    ``relative_ppm`` is the tag-versus-gateway rate error before discipline (both crystals at their
    tolerance: 2 x 5 ppm); ``residual_ppm`` after the tag has disciplined its rate from two syncs;
    ``sync_error_s`` the error of one sync time stamp as the tag sees it.
    """

    slot_s: float = SLOT_S
    airtime_s: float = BLINK_AIRTIME_S
    sync_period_s: float = 100.0
    relative_ppm: float = 2 * CLOCK_TOLERANCE_PPM
    residual_ppm: float = DISCIPLINED_RESIDUAL_PPM
    sync_error_s: float = 50e-6

    @property
    def guard_s(self) -> float:
        return guard_s(self.slot_s, self.airtime_s)

    @property
    def undisciplined_drift_s(self) -> float:
        return drift_s(self.relative_ppm, self.sync_period_s) + self.sync_error_s

    @property
    def disciplined_drift_s(self) -> float:
        return drift_s(self.residual_ppm, self.sync_period_s) + self.sync_error_s

    @property
    def max_undisciplined_period_s(self) -> float:
        """Sync period a tag needs while it has not yet learnt its rate (its first syncs)."""
        return max_sync_period_s(self.guard_s, self.relative_ppm, self.sync_error_s)

    @property
    def max_disciplined_period_s(self) -> float:
        return max_sync_period_s(self.guard_s, self.residual_ppm, self.sync_error_s)

    @property
    def holds(self) -> bool:
        """Whether a disciplined tag stays inside the guard for the whole sync period."""
        return self.disciplined_drift_s <= self.guard_s


# -- where blinks fall -----------------------------------------------------------------------------

def slot_deviation_s(t_s: float, frame_start_s: float, slot: int, period_slots: int, slot_s: float,
                     centre_s: float | None = None) -> float:
    """How far (s) a blink at ``t_s`` lies from the nearest centre of its assigned slots.

    ``frame_start_s`` is a superframe start on the same time base; the result is wrapped into
    ``[-period/2, period/2)``, so a blink in the neighbour slot shows as about +-``slot_s``.
    """
    period_s = period_slots * slot_s
    centre = slot_s / 2.0 if centre_s is None else centre_s
    x = t_s - frame_start_s - slot * slot_s - centre
    return (x + period_s / 2.0) % period_s - period_s / 2.0


# -- watching the blinks -------------------------------------------------------------------------

DRIFT_TOLERANCE_S = 0.25e-3
"""A blink this far from its slot centre has used 60 % of the 0.415 ms guard: correct it before it
spills into the neighbour slot (a disciplined tag moves < 0.1 ms between syncs, so this is a fault)."""
RECENTRE_PERIOD_S = 0.5
"""How often the common receiver-versus-superframe offset is re-estimated: the receivers' and the
gateway's crystals differ by up to 10 ppm, 5 us per half second, far below the tolerance. With slow
tags the window grows to their period, so that it holds a blink of every tag."""
LOSS_WINDOW_BLINKS = 50
"""The loss window spans at least this many blink periods: 20 % of 50 is 10 missing blinks, as many as a
100 Hz tag misses in a tenth of its 2 s window; a 1 Hz tag needs 50 s for the same evidence."""
STALE_AFTER_S = 20.0
"""With no blink for this long the offset may have drifted 200 us (10 ppm): estimate it afresh."""


@dataclass(frozen=True)
class SlotEvent:
    """What :class:`SlotMonitor` concluded about tag ``key`` from its latest blinks.

    ``kind``: ``"confirmed"`` (heard in its slot after an assignment), ``"drift"`` (repeatedly more
    than the tolerance off its slot centre; ``wrong_slot`` when more than half a slot, i.e. in
    another slot), ``"loss"`` (too many missing sequence numbers: collisions or a faded link).
    ``residual_s`` is the median offset from the slot centre over the blinks that led to it;
    ``loss_fraction`` the share of blinks missing in the loss window.
    """

    key: str
    kind: str
    residual_s: float = 0.0
    loss_fraction: float = 0.0
    wrong_slot: bool = False


@dataclass
class _Watch:
    slot: int
    period_slots: int
    confirmed: bool = False
    in_slot: int = 0
    off: list[float] | None = None
    window: list[float] | None = None
    last_seq: int | None = None
    last_t: float | None = None
    losses: deque[tuple[float, int]] = field(default_factory=deque)  # (t, lost before it)
    lost_in_window: int = 0
    last_residual_s: float = 0.0


class SlotMonitor:
    """Checks that blinks arrive in their assigned slots and that few go missing. Pure.

    Blink times ``t_s`` are on the receivers' time base, which runs on its own crystal: it is not the
    gateway clock that defines the superframe. The monitor therefore keeps one *common* offset of
    the superframe on that time base (its first estimate is the per-tag reference of the first blink
    it sees; afterwards every :data:`RECENTRE_PERIOD_S` it moves by the median over tags of their
    offsets from their slot centres, which follows the receiver-versus-gateway rate difference and
    is robust to a minority of misbehaving tags). A tag's residual is its offset from the centre of
    its own slot under that common offset; with a single tag the residual is zero by construction
    and only sequence gaps reveal trouble.

    Until that first window has passed (:attr:`settled`) no verdicts are given: the first blink may
    be a stale one sent before the tag had its slot. Then ``confirm_blinks`` consecutive blinks within
    ``tolerance_s`` confirm an assignment, and every ``drift_blinks`` consecutive ones outside it raise
    a ``"drift"`` event;
    more than ``loss_threshold`` of the blinks missing over ``loss_window_s`` (at least
    :data:`LOSS_WINDOW_BLINKS` periods) with at least ``loss_min`` missing raise a ``"loss"`` event
    (then the window starts over).
    """

    def __init__(self, slot_s: float = SLOT_S, *, tolerance_s: float = DRIFT_TOLERANCE_S,
                 confirm_blinks: int = 3, drift_blinks: int = 5, loss_window_s: float = 2.0,
                 loss_threshold: float = 0.2, loss_min: int = 10,
                 recentre_period_s: float = RECENTRE_PERIOD_S, stale_after_s: float = STALE_AFTER_S) -> None:
        if not 0 < tolerance_s < slot_s:
            raise ScheduleError(f"tolerance must be within the slot, got {tolerance_s!r} s")
        self.slot_s = slot_s
        self.tolerance_s = tolerance_s
        self.confirm_blinks = confirm_blinks
        self.drift_blinks = drift_blinks
        self.loss_window_s = loss_window_s
        self.loss_threshold = loss_threshold
        self.loss_min = loss_min
        self.recentre_period_s = recentre_period_s
        self.stale_after_s = stale_after_s
        self.frame0_s: float | None = None
        """Receiver time of a superframe start (s), as currently estimated."""
        self._tags: dict[str, _Watch] = {}
        self._window_start = 0.0
        self._last_t = -math.inf
        self._settled = False
        self._window_s = recentre_period_s
        self.blinks = 0
        self.recentres = 0

    @property
    def settled(self) -> bool:
        """Whether the common offset has been estimated from a whole window (not from one blink)."""
        return self._settled

    def expect(self, key: str, slot: int, period_slots: int) -> None:
        """From now on ``key`` should blink in ``slot`` every ``period_slots`` (a new assignment)."""
        self._tags[key] = _Watch(int(slot), int(period_slots), off=[], window=[])
        self._set_window()

    def forget(self, key: str) -> None:
        self._tags.pop(key, None)
        self._set_window()

    def _set_window(self) -> None:
        # A window holds at least one blink of every tag, so the median sees them all.
        longest = max((w.period_slots for w in self._tags.values()), default=1) * self.slot_s
        self._window_s = max(self.recentre_period_s, longest * 1.01)

    def watching(self, key: str) -> bool:
        return key in self._tags

    def residual_s(self, key: str) -> float | None:
        w = self._tags.get(key)
        return None if w is None else w.last_residual_s

    def observe(self, key: str, seq: int, t_s: float) -> list[SlotEvent]:
        """One blink of ``key`` (sequence number mod 256) received at ``t_s``; returns new events."""
        w = self._tags.get(key)
        if w is None or not math.isfinite(t_s):
            return []
        self.blinks += 1
        if self.frame0_s is None or t_s - self._last_t > self.stale_after_s:
            # The per-tag reference: this blink is taken to sit at the centre of its slot.
            self.frame0_s = t_s - (w.slot + 0.5) * self.slot_s
            self._window_start = t_s
            self._settled = False
            for other in self._tags.values():
                other.window = []
        self._last_t = max(self._last_t, t_s)
        r = slot_deviation_s(t_s, self.frame0_s, w.slot, w.period_slots, self.slot_s)
        w.last_residual_s = r
        w.window.append(r)
        events: list[SlotEvent] = []
        events += self._check_losses(key, w, seq, t_s)
        if abs(r) <= self.tolerance_s:
            w.in_slot += 1
            w.off = []
            if not w.confirmed and w.in_slot >= self.confirm_blinks and self.settled:
                w.confirmed = True
                events.append(SlotEvent(key, "confirmed", r))
        else:
            w.in_slot = 0
            w.off.append(r)
            if len(w.off) >= self.drift_blinks and self.settled:
                med = float(np.median(w.off))
                w.off = []  # one event per run of drift_blinks: the caller rate-limits its answers
                events.append(SlotEvent(key, "drift", med, wrong_slot=abs(med) > self.slot_s / 2))
        if t_s - self._window_start >= self._window_s:
            self._recentre(t_s)
        return events

    def _check_losses(self, key: str, w: _Watch, seq: int, t_s: float) -> list[SlotEvent]:
        seq &= 0xFF
        if w.last_seq is None or w.last_t is None:
            w.last_seq, w.last_t = seq, t_s
            w.losses.append((t_s, 0))
            return []
        dt = t_s - w.last_t
        if dt <= 0:
            return []  # a duplicate or a reordered blink says nothing about losses
        period_s = w.period_slots * self.slot_s
        elapsed = int(round(dt / period_s))
        if elapsed < 200:
            lost = (seq - w.last_seq - 1) % 256  # sequence numbers are exact below their wrap
            if lost > elapsed + 2:
                lost = max(elapsed - 1, 0)  # the tag restarted its counter: trust the clock
        else:
            lost = max(elapsed - 1, 0)
        w.last_seq, w.last_t = seq, t_s
        w.losses.append((t_s, lost))
        w.lost_in_window += lost
        # Slow tags need a longer window to collect as many blinks as fast ones do.
        horizon = t_s - max(self.loss_window_s, LOSS_WINDOW_BLINKS * period_s)
        while w.losses and w.losses[0][0] < horizon:
            w.lost_in_window -= w.losses.popleft()[1]
        missing = w.lost_in_window
        frac = missing / (len(w.losses) + missing)
        if missing >= self.loss_min and frac > self.loss_threshold:
            w.losses.clear()
            w.lost_in_window = 0
            return [SlotEvent(key, "loss", w.last_residual_s, loss_fraction=frac)]
        return []

    def _recentre(self, t_s: float) -> None:
        meds = [float(np.median(w.window)) for w in self._tags.values() if w.window]
        if meds and self.frame0_s is not None:
            shift = float(np.median(meds))
            self.frame0_s += shift
            self.recentres += 1
            self._settled = True
        for w in self._tags.values():
            w.window = []
        self._window_start = t_s
