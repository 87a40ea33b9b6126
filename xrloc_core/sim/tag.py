"""A simulated UWB + LoRa tag: its trajectory, its crystal, its blink schedule and its MAC state.

Without a slot (MAC off, or no controller has answered yet) a tag blinks *unscheduled*: every
``1 / rate_hz`` of its own drifting clock, which is strictly periodic, not Poisson. Two tags whose
clocks differ by a few ppm slide past each other slowly and collide in long bursts, which is what
the paper measured (10 tags at 100 Hz: 76 % mean success, 56-87 % per tag).

With the MAC on, the tag joins over LoRa: in its slot of a join round (JOIN_SLOTS) when the gateway
polls its factory address, or in an open slot of a round that polled everyone else; without rounds
it asks unsolicited, at random intervals that double after each unanswered request (binary
exponential back-off, from ``join_interval_s`` up to ``join_backoff_max_s``). It asks again when it
loses its slot or hears no sync for ``sync_timeout_s``. Then it listens for time syncs. Each sync gives a pair (own clock L_k, gateway clock G_k); the tag maps its clock to the
gateway's by ``G = G_k + b (L - L_k)`` with the rate ``b`` estimated from successive syncs, so a tag and
a gateway that are 20 ppm apart still agree within microseconds after 100 s. Without a sync for
``sync_timeout_s`` the tag gives up its slot timing and blinks unscheduled again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .clock import Crystal
from .messages import SLOT_S, SLOTS_PER_SUPERFRAME, JoinAccept, JoinSlots, Release, SlotAssign, TimeSync
from .trajectory import Path

SYNC_TIMEOUT_S = 350.0
"""Three and a half paper sync periods (100 s): a couple of lost syncs never unslot a tag."""

RATE_BASELINE_MAX_S = 1000.0
"""Older sync pairs are not used for the rate estimate: crystal wander makes them misleading."""

JOIN_INTERVAL_S = 2.0
"""Mean gap before the first unsolicited join request; randomised +-50 % so that tags switched on
together spread out. It doubles after each unanswered request, up to :data:`JOIN_BACKOFF_MAX_S`."""

JOIN_BACKOFF_MAX_S = 32.0
"""Longest mean gap between unsolicited requests: 1000 tags asking every 32 s load the channel with
G = 1000 x 51.5 ms / 32 s = 1.6 (mostly collisions) - unsolicited joins are the fallback for tags the
receivers do not hear; join rounds serve the rest."""

ROUND_HOLD_S = 30.0
"""A tag that heard a join round keeps quiet (no unsolicited request) this long: rounds are running
and the gateway will poll it or offer open slots; unsolicited requests would only collide with them."""

UNSCHEDULED_DITHER = 0.1
"""A MAC tag without a slot blinks every period x (1 +- 10 %, uniform): the same mean rate, but its
blink moves by up to a tenth of a period each time, never stuck in another tag's slot."""

JOIN_GAP_S = 0.001
"""A join round's first slot starts this long after the JOIN_SLOTS packet ends (radio turnaround)."""

RATE_BASELINE_MIN_S = 2.0
"""Shortest sync pair used for a rate estimate: 2 us of jitter over 2 s is a 1.4 ppm error at worst."""

SYNC_RX_JITTER_S = 2e-6
"""Standard deviation of the tag's time-stamp of a sync: the SX1272 RxDone interrupt latency is fixed to
within a couple of microseconds (LongShoT reaches microseconds over LoRa)."""


@dataclass(frozen=True)
class TagSpec:
    """A tag to simulate: ``name``, EUI-64 ``eui`` (its low byte is the address in receiver reports),
    a trajectory, the blink rate (Hz) and, optionally, a fixed crystal error (ppm, ``None``: random)."""

    name: str
    eui: int
    path: Path
    rate_hz: float = 100.0
    ppm: float | None = None

    def __post_init__(self) -> None:
        if not (0 < self.rate_hz <= 1000):
            raise ValueError(f"tag {self.name}: rate_hz must be in (0, 1000], got {self.rate_hz}")
        if not 0 <= self.eui < 1 << 64:
            raise ValueError(f"tag {self.name}: eui must be a 64-bit unsigned integer")

    @property
    def address(self) -> int:
        """The factory UWB address: the EUI's low byte."""
        return self.eui & 0xFF


class SimTag:
    """The firmware state of one tag. All times passed in are true (simulation) times in seconds."""

    def __init__(self, spec: TagSpec, clock: Crystal, rng: np.random.Generator, *, mac: bool,
                 blink_airtime_s: float, sync_timeout_s: float = SYNC_TIMEOUT_S,
                 join_interval_s: float = JOIN_INTERVAL_S, join_backoff_max_s: float = JOIN_BACKOFF_MAX_S,
                 address_bits: int = 8) -> None:
        self.spec = spec
        self.clock = clock
        self.mac = mac
        self.rng = rng
        self.blink_airtime_s = blink_airtime_s
        self.sync_timeout_s = sync_timeout_s
        self.join_interval_s = join_interval_s
        self.join_backoff_max_s = max(join_backoff_max_s, join_interval_s)
        self.address_bits = address_bits
        self.unanswered = 0
        """Unsolicited join requests since the last assignment (the back-off exponent)."""
        self.open_attempts = 0
        """Requests in open join slots since the last assignment (their back-off exponent)."""
        self.round_heard_local = -math.inf
        self.solicited: float | None = None
        """True time of a join request a round asked for, until the engine has scheduled it."""
        self.seq = int(rng.integers(256))
        self.assignment: SlotAssign | None = None
        self._assigned_local = 0.0
        self._syncs: list[tuple[float, float]] = []   # (own clock, gateway clock) at each sync
        self._rate = 1.0
        self._next_local = clock.local(0.0) + rng.uniform(0.0, 1.0 / spec.rate_hz)
        self.lora_busy_until = -1.0
        self.generation = 0   # bumped when the blink schedule changes: pending blink events go stale

    @property
    def factory_address(self) -> int:
        """The address it blinks with before joining: the low ``address_bits`` bits of its EUI."""
        return self.spec.eui & ((1 << self.address_bits) - 1)

    @property
    def address(self) -> int:
        """The address its blinks carry: the assigned short id, else the factory address."""
        a = self.assignment
        return a.short_id if a is not None and a.short_id is not None else self.factory_address

    # -- MAC ------------------------------------------------------------------------------------------

    def slotted(self, t: float) -> bool:
        """Whether the tag blinks in its slots at true time ``t``."""
        return (self.mac and self.assignment is not None and bool(self._syncs)
                and self.clock.local(t) - self._syncs[-1][0] < self.sync_timeout_s)

    def wants_join(self, t: float) -> bool:
        """Whether the tag asks to join at true time ``t``: it has no slot, or its controller has gone
        quiet (no sync for ``sync_timeout_s``, counted from the assignment if no sync came at all)."""
        if not self.mac:
            return False
        if self.assignment is None:
            return True
        last = self._syncs[-1][0] if self._syncs else self._assigned_local
        return self.clock.local(t) - last >= self.sync_timeout_s

    def next_join(self, t: float) -> float | None:
        """True time of the next unsolicited join opportunity after ``t`` (``None``: MAC off)."""
        if not self.mac:
            return None
        mean = min(self.join_interval_s * 2.0 ** min(self.unanswered, 30), self.join_backoff_max_s)
        return t + mean * float(self.rng.uniform(0.5, 1.5))

    def asks_unsolicited(self, t: float) -> bool:
        """Whether to send an unsolicited request now: it wants to join and hears no join rounds."""
        return self.wants_join(t) and self.clock.local(t) - self.round_heard_local >= ROUND_HOLD_S

    def message_received(self, message: object, t: float, airtime_s: float) -> bool:
        """Handle a downlink that ended at true time ``t``; returns True if the blink schedule changed."""
        if not self.mac:
            return False
        if isinstance(message, SlotAssign) and message.eui == self.spec.eui:
            self.assignment = message
            self._assigned_local = self.clock.local(t)
            self.unanswered = self.open_attempts = 0
            self.generation += 1
            return True
        if isinstance(message, JoinAccept):
            mine = next((a for a in message.assignments if a.eui == self.spec.eui), None)
            changed = False
            if mine is not None and mine != self.assignment:
                self.assignment = mine
                self._assigned_local = self.clock.local(t)
                self.unanswered = self.open_attempts = 0
                changed = True
            return self._synced(message.gateway_time_s, t, airtime_s) or changed
        if isinstance(message, JoinSlots):
            self.round_heard_local = self.clock.local(t)
            if self.wants_join(t):
                k = message.slot_for(self.factory_address)
                if k is None and message.open_slots:
                    # open slots: binary exponential back-off across rounds (probability halves with
                    # each attempt that brought no assignment)
                    if self.rng.random() < 0.5 ** min(self.open_attempts, 10):
                        self.open_attempts += 1
                        k = len(message.polled) + int(self.rng.integers(message.open_slots))
                if k is not None:
                    start_local = self.clock.local(t) + JOIN_GAP_S + k * message.slot_s
                    self.solicited = self.clock.true(start_local)
            return self._synced(message.gateway_time_s, t, airtime_s)
        if isinstance(message, Release) and message.eui == self.spec.eui:
            self.assignment = None
            # told to leave: it may ask again at once, whether rounds are running or not
            self.round_heard_local = -math.inf
            self.unanswered = self.open_attempts = 0
            self.generation += 1
            return True
        if isinstance(message, TimeSync):
            return self._synced(message.gateway_time_s, t, airtime_s)
        return False

    def _synced(self, gateway_time_s: float | None, t: float, airtime_s: float) -> bool:
        """A packet that went on air at gateway time ``gateway_time_s`` ended at true time ``t``."""
        if gateway_time_s is None:
            return False
        local = self.clock.local(t) + float(self.rng.normal(0.0, SYNC_RX_JITTER_S))
        gateway = gateway_time_s + airtime_s
        self._syncs = [s for s in self._syncs if local - s[0] < RATE_BASELINE_MAX_S]
        # The rate comes from the longest baseline available: the sync jitter divided by it is the error.
        if self._syncs and local - self._syncs[0][0] >= RATE_BASELINE_MIN_S:
            l0, g0 = self._syncs[0]
            self._rate = (gateway - g0) / (local - l0)
        self._syncs = self._syncs[:1] + [(local, gateway)]
        if self.assignment is not None:
            self.generation += 1
            return True
        return False

    def gateway_time(self, local: float) -> float:
        """The tag's estimate of the gateway clock (s) when its own clock reads ``local``."""
        l0, g0 = self._syncs[-1]
        return g0 + self._rate * (local - l0)

    # -- blinks ---------------------------------------------------------------------------------------

    def next_blink(self, t: float) -> tuple[float, int | None]:
        """True time of the next blink strictly after ``t`` and its slot number (``None``: unscheduled)."""
        if self.slotted(t):
            a = self.assignment
            g_now = self.gateway_time(self.clock.local(t))
            centre = (SLOT_S - self.blink_airtime_s) / 2.0
            # Half a slot of margin: the blink just sent (now, give or take rounding) is never repeated.
            base = a.epoch * SLOTS_PER_SUPERFRAME + a.offset_slots
            n = max(0, math.floor((g_now / SLOT_S - base - centre / SLOT_S + 0.5) / a.period_slots) + 1)
            slot = base + n * a.period_slots
            g = slot * SLOT_S + centre
            l0, g0 = self._syncs[-1]
            local = l0 + (g - g0) / self._rate
            t_next = self.clock.true(max(local, self.clock.local(t)))
            # Keep the unscheduled phase continuous if the tag later loses its slot.
            self._next_local = self.clock.local(t_next) + 1.0 / self.spec.rate_hz
            return max(t_next, t + 1e-9), int(slot)
        period = 1.0 / self.spec.rate_hz
        while True:
            t_next = self.clock.true(self._next_local)
            # A MAC tag waiting for its slot dithers its blinks: strictly periodic, it could sit in a
            # slotted tag's blinks for minutes (clocks a few ppm apart slide slowly) and never be heard.
            self._next_local += period * (1.0 + UNSCHEDULED_DITHER * float(self.rng.uniform(-1.0, 1.0))
                                          if self.mac else 1.0)
            if t_next > t:
                return t_next, None

    def blinked(self) -> int:
        """Count a transmitted blink; returns its sequence number (mod 256)."""
        s = self.seq
        self.seq = (self.seq + 1) & 0xFF
        return s

    def position(self, t: float) -> np.ndarray:
        """Position (2,) metres at true time ``t``."""
        return self.spec.path.position(t)[0]
