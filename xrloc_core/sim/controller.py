"""A reference MAC controller for the simulated room, and the MAC study (``xrloc bench mac``).

:class:`ReferenceController` drives a :class:`~xrloc_core.sim.engine.RoomSimulation`'s gateway with
the pure onboarding queue of :mod:`xrloc_core.onboarding` (join rounds polling the factory
addresses the receivers hear, batched JOIN_ACCEPTs, unsolicited joins answered the same way) and a
:class:`~xrloc_core.schedule.Schedule`; it broadcasts time syncs after joins (``rate_sync_s``, so new
tags learn their clock rate) and every ``sync_period_s``. A tag counts as confirmed once a blink of
it is heard in its slot (the daemon learns the same from its slot monitor).

:func:`mac_study` runs static tags with and without the MAC in simulated time and returns the
figures: blink success overall, per tag and over time, how many tags joined and when.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..onboarding import AcceptPlan, Onboarding, RoundPlan
from ..schedule import Schedule
from .engine import BlinkTruth, RoomSimulation, UplinkOutput
from .messages import SLOT_S, SLOTS_PER_SUPERFRAME, JoinAccept, JoinRequest, JoinSlots, SlotAssign, TimeSync

_DIVISORS = [d for d in range(1, SLOTS_PER_SUPERFRAME + 1) if SLOTS_PER_SUPERFRAME % d == 0]

RATE_SYNC_S = (10.0, 40.0)
"""Extra syncs after a tag joined (s): baselines over which it learns its clock rate (docs/mac.md)."""
MIN_SYNC_GAP_S = 1.0
"""Extra syncs closer than this to another (or to a round or accept, which carry the time) merge."""
STEP_S = 0.02
"""How often the study lets the controller act: join slots are 54 ms, so 20 ms keeps the radio busy."""


def period_for_rate(rate_hz: float) -> int:
    """The slot period (slots) for a blink rate: the largest divisor of 1000 giving at least that rate."""
    want = SLOTS_PER_SUPERFRAME / rate_hz
    return max([d for d in _DIVISORS if d <= want], default=1)


class ReferenceController:
    """Drives a :class:`RoomSimulation`'s gateway. Call :meth:`step` with each batch of outputs.

    ``poll`` off answers only unsolicited join requests (no join rounds). :attr:`assigned` maps EUI to
    the tag's :class:`SlotAssign`; :attr:`joined_at` EUI to the true time of its first blink in its slot.
    """

    def __init__(self, sim: RoomSimulation, *, sync_period_s: float = 100.0,
                 rate_sync_s: tuple[float, ...] = RATE_SYNC_S, poll: bool = True, **onboarding_options) -> None:
        self.sim = sim
        self.sync_period_s = sync_period_s
        self.rate_sync_s = tuple(rate_sync_s)
        self.poll = poll
        self.schedule = Schedule(SLOTS_PER_SUPERFRAME, SLOT_S)
        self.onboarding = Onboarding(self.schedule, airtime=sim.lora_airtime,
                                     address_bits=sim.config.address_bits, **onboarding_options)
        self.assigned: dict[int, SlotAssign] = {}
        self.joined_at: dict[int, float] = {}
        self._next_sync = 0.0
        self._extra_syncs: list[float] = []
        self._last_time_tx = -math.inf

    def _superframe(self) -> int:
        return int(self.sim.gateway_time() // (SLOTS_PER_SUPERFRAME * SLOT_S))

    def step(self, outputs) -> None:
        """Take in ``outputs`` and send whatever is due at the simulation's time."""
        now = self.sim.now
        ob = self.onboarding
        for out in outputs:
            if isinstance(out, BlinkTruth):
                if out.received.any():
                    if self.poll:
                        ob.address_heard(out.address, out.t)
                    if out.slot is not None and out.eui not in self.joined_at and out.eui in self.assigned:
                        self.joined_at[out.eui] = out.t
                        ob.confirmed(out.eui)
            elif isinstance(out, UplinkOutput) and isinstance(out.message, JoinRequest):
                ob.join_heard(out.message.eui, out.message.rate_hz, now)
        if self.sim.gateway_busy_until() > now or now < ob.listening_until():
            return
        plan = ob.next_downlink(now)
        if plan is not None:
            self._send(plan, now)
            return
        due = [t for t in self._extra_syncs if t <= now]
        if now >= self._next_sync or due:
            self._extra_syncs = [t for t in self._extra_syncs if t > now]
            self._transmit_time(TimeSync(), now)
            if now >= self._next_sync:
                self._next_sync = now + self.sync_period_s

    def _send(self, plan: AcceptPlan | RoundPlan, now: float) -> None:
        if isinstance(plan, AcceptPlan):
            entries = []
            for g in plan.tags:
                a = g.alloc
                sa = SlotAssign(g.eui, a.slot, a.period_slots, self._superframe(), g.short_id)
                # a repeat keeps the slot's epoch: the tag may already blink by it
                old = self.assigned.get(g.eui)
                if old is not None and (old.offset_slots, old.period_slots) == (a.slot, a.period_slots):
                    sa = old
                self.assigned[g.eui] = sa
                entries.append(sa)
            msg = JoinAccept(tuple(entries))
            for d in self.rate_sync_s:
                self._request_sync(now + d)
        else:
            msg = JoinSlots(plan.polled, plan.open_slots, plan.slot_s, self.sim.config.address_bits)
        start, air = self._transmit_time(msg, now)
        if start is not None:
            ob_air = air
            self.onboarding.sent(plan, start, ob_air)

    def _transmit_time(self, msg, now: float) -> tuple[float | None, float]:
        size = self.sim.config.sizer(msg)
        status, start = self.sim.gateway_transmit(msg, size)
        if status != "sent":
            return None, 0.0
        self._last_time_tx = start
        # every packet with the time serves as a sync: merge extra syncs due close to it
        self._extra_syncs = [t for t in self._extra_syncs if abs(t - start) >= MIN_SYNC_GAP_S]
        return start, self.sim.lora_airtime(size)

    def _request_sync(self, t: float) -> None:
        if any(abs(t - x) < MIN_SYNC_GAP_S for x in self._extra_syncs):
            return
        self._extra_syncs.append(t)
        self._extra_syncs.sort()


@dataclass
class MacStudy:
    """Figures of one run of :func:`mac_study`. Success is per blink: heard by at least one receiver.

    ``success_pct`` counts blinks sent from ``steady_from_s`` on (with the MAC: once every tag had
    joined, unless a warm-up was given); ``success_all_pct`` counts every blink from the start.
    ``per_tag`` is each tag's success from ``steady_from_s``; ``over_time`` the success of all tags per
    ``bin_s`` bin, ``(bin start s, fraction, blinks)``, and ``per_tag_over_time`` each tag's
    fraction per bin (NaN where it sent nothing; the paper's figure of the best and the worst tag).
    ``join_s`` maps tag name to the true time of its first blink in its slot (MAC only); ``joined``
    counts them.
    """

    tags: int
    rate_hz: float
    duration_s: float
    mac: bool
    seed: int
    steady_from_s: float
    success_pct: float | None
    success_all_pct: float
    per_tag: dict[str, float]
    over_time: list[tuple[float, float, int]]
    joined: int = 0
    join_s: dict[str, float] = field(default_factory=dict)
    onboarding: dict[str, object] = field(default_factory=dict)
    lora: dict[str, float] = field(default_factory=dict)
    per_tag_over_time: dict[str, list[float]] = field(default_factory=dict)

    @property
    def join_s_p95(self) -> float | None:
        return float(np.percentile(list(self.join_s.values()), 95)) if self.join_s else None

    @property
    def join_s_max(self) -> float | None:
        return max(self.join_s.values()) if self.join_s else None

    def summary(self) -> dict[str, object]:
        """The flat figures (JSON-able)."""
        out: dict[str, object] = {"success_pct": _r(self.success_pct), "success_all_pct": _r(self.success_all_pct)}
        if self.mac:
            out.update(joined=self.joined, join_s_p95=_r(self.join_s_p95), join_s_max=_r(self.join_s_max),
                       steady_from_s=_r(self.steady_from_s))
        pt = list(self.per_tag.values())
        if pt:
            out.update(per_tag_min_pct=_r(100 * min(pt)), per_tag_max_pct=_r(100 * max(pt)))
        return out


def _r(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(float(v), nd)


def study_tags(n_tags: int, rate_hz: float, duration_s: float):
    """Static tags on a grid over the paper's room, EUIs differing in their low 16 bits."""
    from ..geometry import paper_setup
    from . import trajectory
    from .tag import TagSpec

    room = paper_setup().room
    cols = max(1, math.ceil(math.sqrt(n_tags)))
    rows = math.ceil(n_tags / cols)
    tags = []
    for i in range(n_tags):
        x = room.min[0] + (room.max[0] - room.min[0]) * ((i % cols) + 0.5) / cols
        y = room.min[1] + 0.3 + (room.max[1] - room.min[1] - 0.3) * ((i // cols) + 0.5) / rows
        tags.append(TagSpec(f"t{i + 1}", 0x70B3D5_9000_000000 + i + 1, trajectory.static((x, y), duration_s),
                            rate_hz))
    return tuple(tags)


def mac_study(n_tags: int = 10, rate_hz: float = 100.0, duration_s: float = 300.0, *, mac: bool, seed: int = 0,
              warmup_s: float | None = None, sync_period_s: float = 100.0, address_bits: int | None = None,
              bin_s: float = 1.0, poll: bool = True, lora_loss_prob: float = 0.0) -> MacStudy:
    """Blink success of ``n_tags`` static tags at ``rate_hz`` over ``duration_s`` of simulated time.

    With ``mac`` the :class:`ReferenceController` onboards the tags (``poll``: join rounds) and keeps
    them in their slots. ``address_bits`` defaults to 8 up to 254 tags (13-byte reports), else 16.
    """
    from ..geometry import paper_setup
    from .engine import RoomConfig

    if n_tags < 1 or rate_hz <= 0 or duration_s <= 0:
        raise ValueError("need at least one tag, a positive rate and a positive duration")
    bits = address_bits if address_bits is not None else (8 if n_tags <= 254 else 16)
    tags = study_tags(n_tags, rate_hz, duration_s)
    sim = RoomSimulation(RoomConfig(paper_setup(), tags, mac=mac, reports=False, address_bits=bits,
                                    lora_loss_prob=lora_loss_prob), seed=seed)
    ctl = ReferenceController(sim, sync_period_s=sync_period_s, poll=poll) if mac else None
    names = [t.name for t in tags]
    n_bins = int(math.ceil(duration_s / bin_s))
    bins_sent = np.zeros(n_bins, np.int64)
    bins_heard = np.zeros(n_bins, np.int64)
    blinks: list[tuple[float, int, bool]] = []   # (t, tag index, heard)
    index = {t.name: i for i, t in enumerate(tags)}
    t = 0.0
    step = STEP_S if mac else 0.5
    while t < duration_s:
        t = min(duration_s, t + step)
        outs = sim.run_until(t)
        if ctl is not None:
            ctl.step(outs)
        for o in outs:
            if isinstance(o, BlinkTruth) and o.t < duration_s:
                ok = bool(o.received.any())
                b = min(int(o.t // bin_s), n_bins - 1)
                bins_sent[b] += 1
                bins_heard[b] += ok
                blinks.append((o.t, index[o.tag], ok))
    join_s: dict[str, float] = {}
    if ctl is not None:
        by_eui = {t.eui: t.name for t in tags}
        join_s = {by_eui[e]: t for e, t in ctl.joined_at.items()}
    if warmup_s is not None:
        steady = float(warmup_s)
    elif mac:
        steady = max(join_s.values()) if len(join_s) == n_tags else duration_s
    else:
        steady = 0.0
    arr = np.array(blinks, dtype=np.float64).reshape(-1, 3)
    late = arr[arr[:, 0] >= steady]
    success = float(100 * late[:, 2].mean()) if len(late) else None
    per_tag = {}
    for i, name in enumerate(names):
        mine = late[late[:, 1] == i]
        if len(mine):
            per_tag[name] = float(mine[:, 2].mean())
    over = [(k * bin_s, float(bins_heard[k] / bins_sent[k]) if bins_sent[k] else math.nan, int(bins_sent[k]))
            for k in range(n_bins)]
    tag_bin = np.minimum((arr[:, 0] // bin_s).astype(np.int64), n_bins - 1)
    per_tag_over_time = {}
    for i, name in enumerate(names):
        mine = arr[:, 1] == i
        sent = np.bincount(tag_bin[mine], minlength=n_bins)
        heard = np.bincount(tag_bin[mine], weights=arr[mine, 2], minlength=n_bins)
        per_tag_over_time[name] = [float(v) for v in np.where(sent > 0, heard / np.maximum(sent, 1), math.nan)]
    c = sim.counters
    return MacStudy(n_tags, rate_hz, duration_s, mac, seed, steady, success,
                    float(100 * arr[:, 2].mean()) if len(arr) else math.nan, per_tag, over,
                    joined=len(join_s), join_s=join_s,
                    onboarding=ctl.onboarding.status() if ctl is not None else {},
                    lora={"uplinks_sent": c.uplinks_sent, "uplinks_received": c.uplinks_received,
                          "downlinks_sent": c.downlinks_sent},
                    per_tag_over_time=per_tag_over_time)


def success_study(n_tags: int = 10, rate_hz: float = 100.0, duration_s: float = 1800.0, *, mac: bool,
                  seed: int = 0, warmup_s: float = 30.0, sync_period_s: float = 100.0) -> dict[str, float]:
    """Blink success per tag for static tags, the paper's MAC experiment (section 7.5): ``{tag name:
    fraction of blinks heard}``, blinks of the first ``warmup_s`` left out with the MAC."""
    s = mac_study(n_tags, rate_hz, duration_s, mac=mac, seed=seed, warmup_s=warmup_s if mac else 0.0,
                  sync_period_s=sync_period_s)
    return s.per_tag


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
