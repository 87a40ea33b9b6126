"""A minimal reference MAC controller for simulation tests (the daemon has the real one, server/mac.py).

It answers every join request with a slot pattern of its own (``offset + n * period``, the period the
largest divisor of 1000 slots that meets the requested rate), never giving two tags the same slot,
and broadcasts time syncs: right after an assignment, once more ``rate_sync_s`` later so that the new
tag can estimate its clock rate, then every ``sync_period_s``.
"""

from __future__ import annotations

from .engine import RoomSimulation, UplinkOutput
from .messages import SLOTS_PER_SUPERFRAME, JoinRequest, SlotAssign, TimeSync

_DIVISORS = [d for d in range(1, SLOTS_PER_SUPERFRAME + 1) if SLOTS_PER_SUPERFRAME % d == 0]


def period_for_rate(rate_hz: float) -> int:
    """The slot period (slots) for a blink rate: the largest divisor of 1000 giving at least that rate."""
    want = SLOTS_PER_SUPERFRAME / rate_hz
    return max([d for d in _DIVISORS if d <= want], default=1)


class ReferenceController:
    """Drives a :class:`RoomSimulation`'s gateway. Call :meth:`step` with each batch of outputs."""

    def __init__(self, sim: RoomSimulation, *, sync_period_s: float = 100.0, rate_sync_s: float = 5.0) -> None:
        self.sim = sim
        self.sync_period_s = sync_period_s
        self.rate_sync_s = rate_sync_s
        self.used = [False] * SLOTS_PER_SUPERFRAME
        self.assigned: dict[int, SlotAssign] = {}
        self._next_sync = 0.0
        self._extra_syncs: list[float] = []

    def _allocate(self, period: int) -> int | None:
        for offset in range(period):
            slots = range(offset, SLOTS_PER_SUPERFRAME, period)
            if not any(self.used[s] for s in slots):
                for s in slots:
                    self.used[s] = True
                return offset
        return None

    def step(self, outputs) -> None:
        """Handle uplinks among ``outputs`` and send any syncs that are due at the simulation's time."""
        now = self.sim.now
        for out in outputs:
            if isinstance(out, UplinkOutput) and isinstance(out.message, JoinRequest):
                eui = out.message.eui
                if eui not in self.assigned:
                    period = period_for_rate(out.message.rate_hz)
                    offset = self._allocate(period)
                    if offset is None:
                        continue  # the superframe is full: the tag keeps blinking unscheduled
                    self.assigned[eui] = SlotAssign(eui, offset, period, short_id=len(self.assigned) + 1)
                # Re-send on repeated requests: the first assignment may have been lost.
                self.sim.gateway_transmit(self.assigned[eui])
                self.sim.gateway_transmit(TimeSync())
                self._extra_syncs.append(now + self.rate_sync_s)
        due = [t for t in self._extra_syncs if t <= now]
        self._extra_syncs = [t for t in self._extra_syncs if t > now]
        if now >= self._next_sync or due:
            self.sim.gateway_transmit(TimeSync())
            if now >= self._next_sync:
                self._next_sync = now + self.sync_period_s
