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


def success_study(n_tags: int = 10, rate_hz: float = 100.0, duration_s: float = 1800.0, *, mac: bool,
                  seed: int = 0, warmup_s: float = 30.0, sync_period_s: float = 100.0) -> dict[str, float]:
    """Blink success per tag for static tags, the paper's MAC experiment (section 7.5).

    With ``mac`` the :class:`ReferenceController` assigns slots; blinks in the first ``warmup_s`` (joining)
    are not counted. Returns ``{tag name: fraction of blinks heard by at least one receiver}``.
    """
    from ..geometry import paper_setup
    from . import trajectory
    from .engine import BlinkTruth, RoomConfig
    from .tag import TagSpec

    setup = paper_setup()
    tags = tuple(TagSpec(f"t{i + 1}", 0x70B3D5_9000_000000 + i + 1,
                         trajectory.static((0.6 + 1.8 * (i % 5) / 4, 1.0 + 0.8 * (i // 5)), duration_s), rate_hz)
                 for i in range(n_tags))
    sim = RoomSimulation(RoomConfig(setup, tags, mac=mac, reports=False), seed=seed)
    ctl = ReferenceController(sim, sync_period_s=sync_period_s) if mac else None
    sent = dict.fromkeys((t.name for t in tags), 0)
    heard = dict(sent)
    t = 0.0
    while t < duration_s:
        t = min(duration_s, t + 0.5)
        outs = sim.run_until(t)
        if ctl is not None:
            ctl.step(outs)
        for o in outs:
            if isinstance(o, BlinkTruth) and (not mac or o.t >= warmup_s):
                sent[o.tag] += 1
                heard[o.tag] += bool(o.received.any())
    return {k: heard[k] / sent[k] for k in sent if sent[k]}


if __name__ == "__main__":
    import argparse
    import statistics

    ap = argparse.ArgumentParser(description="blink success of static tags with and without the MAC")
    ap.add_argument("--tags", type=int, default=10)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--duration", type=float, default=1800.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for use_mac in (False, True):
        s = success_study(a.tags, a.rate, a.duration, mac=use_mac, seed=a.seed)
        v = list(s.values())
        print(f"MAC {'on ' if use_mac else 'off'}: mean {100 * statistics.mean(v):.1f} %, "
              f"per tag {100 * min(v):.1f}-{100 * max(v):.1f} %")
