"""The MAC end to end on real pseudo-terminals: the emulator's gateway and tags, our gateway client and
controller, and the blinks as receiver 0 reports them."""

from __future__ import annotations

import asyncio
import logging
import os
import time
from dataclasses import dataclass, field

import pytest

from xrloc_core.constants import DW_STAMP_WRAP_S, DW_TICK_S
from xrloc_core.sim import messages as sim_mac
from xrloc_core.sim.scenario import Scenario, room_config
from xrloc_core.wire.dw1000 import decode_compact
from xrloc_core.wire.min import MinDecoder

from server.emulator.emulator import Emulator, EmulatorOptions
from server.gateway import GatewayClient
from server.mac import MacConfig, MacController

EUI_RESERVED = 0x00AA000000000000

MAC = dict(reslot_lead_superframes=1, silence_timeout_s=1.5, assign_retry_s=0.5, sync_period_s=20.0,
           join_sync_delays_s=(0.3, 3.0), tick_s=0.05)
"""Shrunk time constants: joins settle within a few seconds of real time."""


@dataclass
class Receiver:
    """Reads one emulated receiver's compact reports and hands every blink to the controller."""

    path: str
    mac: MacController
    drop: set[str] = field(default_factory=set)
    """EUIs of tags whose blinks are not passed on (out of the receivers' reach)."""
    heard: dict[int, list[tuple[int, float]]] = field(default_factory=dict)
    fd: int | None = None
    decoder: MinDecoder = field(default_factory=MinDecoder)
    _last_stamp: int | None = None
    _wraps: int = 0

    def open(self) -> None:
        self.fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
        asyncio.get_running_loop().add_reader(self.fd, self._readable)

    def close(self) -> None:
        if self.fd is not None:
            asyncio.get_running_loop().remove_reader(self.fd)
            os.close(self.fd)
            self.fd = None

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        for frame in self.decoder.feed(data):
            rep = decode_compact(frame.payload)
            if self._last_stamp is not None and rep.rx_stamp < self._last_stamp - (1 << 39):
                self._wraps += 1  # the 40-bit stamp wrapped (every 17.2 s)
            self._last_stamp = rep.rx_stamp
            t = rep.rx_stamp * DW_TICK_S + self._wraps * DW_STAMP_WRAP_S
            self.heard.setdefault(rep.tag, []).append((rep.seq, t))
            if self.mac.eui_for(rep.tag) not in self.drop:
                self.mac.observe_blink(rep.tag, rep.seq, t)

    def count_since(self, short_id: int, t0: float) -> int:
        return sum(1 for _, t in self.heard.get(short_id, []) if t >= t0)

    def last_time(self) -> float:
        return max((v[-1][1] for v in self.heard.values() if v), default=0.0)


@dataclass
class Rig:
    emu: Emulator
    gateway: GatewayClient
    mac: MacController
    rx: Receiver
    assigned: list
    removed: list
    banned: set

    def active(self) -> dict[str, dict]:
        return {e: t for e, t in self.mac.status()["tags"].items() if t["state"] == "active"}


async def wait_for(cond, timeout_s: float, step_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        await asyncio.sleep(step_s)
    return cond()


async def rig(n_tags: int, seed: int, *, rate_hz: float = 100.0, reserve: list[tuple[str, float]] = (),
              **mac_overrides) -> Rig:
    sc = Scenario(n_tags=n_tags, rate_hz=rate_hz, mac=True, seed=seed, trajectory="walk")
    emu = Emulator(EmulatorOptions(scenario=sc, truth_port=None), room=room_config(sc, join_interval_s=0.5))
    await emu.start()
    gw = GatewayClient(emu.gateway_link, seed=seed)
    assigned, removed, banned = [], [], set()
    mac = MacController(gw, MacConfig(**{**MAC, **mac_overrides}), on_assignment=assigned.append,
                        on_removed=removed.append, allow_join=lambda eui: eui not in banned)
    for eui, rate in reserve:
        mac.add_tag(eui, rate)
    rx = Receiver(emu.receiver_links[0], mac)
    rx.open()
    await mac.start()
    return Rig(emu, gw, mac, rx, assigned, removed, banned)


async def teardown(r: Rig) -> None:
    r.rx.close()
    await r.mac.stop()
    await r.emu.stop()


@pytest.mark.parametrize("seed", [3])
async def test_ten_tags_at_100_hz_join_and_get_distinct_slots(seed, caplog):
    caplog.set_level(logging.DEBUG, logger="server.mac")
    r = await rig(10, seed)
    try:
        assert await wait_for(lambda: len(r.active()) == 10, 20.0), r.mac.status()["tags"]
        tags = r.mac.status()["tags"]
        slots = sorted(t["slot"] for t in tags.values())
        assert slots == list(range(10)) and {t["period_slots"] for t in tags.values()} == {10}
        assert len({t["short_id"] for t in tags.values()}) == 10
        assert {a.eui for a in r.assigned} == set(tags)
        # Scheduled, nobody collides: receiver 0 hears practically every blink of every tag.
        await asyncio.sleep(0.5)
        t0 = r.rx.last_time()
        await asyncio.sleep(2.0)
        span = r.rx.last_time() - t0
        counts = [r.rx.count_since(t["short_id"], t0) for t in tags.values()]
        assert min(counts) >= 0.97 * 100 * span, counts
        st = r.mac.status()
        assert st["counters"]["syncs_sent"] >= 2 and st["free_slots"] == 0
        assert r.emu.status()["emulator"]["tx_refused"] == 0
        # Joins heard while the gateway was still being set up waited for it, without a warning.
        warnings = [m.getMessage() for m in caplog.records
                    if m.name == "server.mac" and m.levelno >= logging.WARNING]
        assert warnings == []
    finally:
        await teardown(r)


async def test_capacity_refusal_and_a_silent_tag_timing_out():
    # 990 of the 1000 slots are reserved for registered tags: one 10 Hz tag fits, the other does not.
    # (A refused tag keeps blinking unscheduled; at 10 Hz it seldom hits the admitted one.)
    reserve = [(f"{EUI_RESERVED + i:016x}", 100.0) for i in range(9)]
    reserve += [(f"{EUI_RESERVED + 20 + i:016x}", 10.0) for i in range(9)]
    r = await rig(2, 5, rate_hz=10.0, reserve=reserve)
    try:
        assert r.mac.status()["free_slots"] == 10
        assert await wait_for(lambda: len(r.active()) == 1 and r.mac.status()["counters"]["joins_refused"] >= 1,
                              15.0), r.mac.status()["counters"]
        (eui, tag), = r.active().items()
        assert tag["period_slots"] == 100 and r.mac.status()["free_slots"] == 0
        refused = [t for t in r.emu.room.tags if f"{t.eui:016x}" != eui]
        assert len(refused) == 1 and f"{refused[0].eui:016x}" not in r.mac.status()["tags"]
        # Now the admitted tag goes out of the receivers' reach: it times out and its slots are freed.
        # (Its LoRa still works and it would join again: the join policy keeps it out from now on.)
        r.rx.drop.add(eui)
        r.banned.add(eui)
        assert await wait_for(lambda: eui in r.removed, 5.0)
        assert eui not in r.mac.status()["tags"] and r.mac.eui_for(tag["short_id"]) is None
        assert r.mac.status()["counters"]["timeouts"] == 1 and r.removed == [eui]
        # The freed slots let the refused tag in at its next join request.
        assert await wait_for(lambda: f"{refused[0].eui:016x}" in r.active(), 15.0)
    finally:
        await teardown(r)


async def test_a_tag_forced_out_of_its_slot_is_reslotted():
    r = await rig(4, 7)
    try:
        assert await wait_for(lambda: len(r.active()) == 4, 20.0), r.mac.status()["tags"]
        tags = r.mac.status()["tags"]
        victim_eui, victim = sorted(tags.items(), key=lambda kv: kv[1]["slot"])[0]
        free = sorted(set(range(10)) - {t["slot"] for t in tags.values()})[0]
        sim_tag = next(t for t in r.emu.sim.tags if f"{t.spec.eui:016x}" == victim_eui)
        # A spurious downlink (another gateway, a firmware fault) moves the tag into a slot it does not own.
        epoch = int(r.emu.sim.gateway_time()) + 1
        r.emu.sim.gateway_transmit(sim_mac.SlotAssign(sim_tag.spec.eui, free, 10, epoch, victim["short_id"]))
        assert await wait_for(lambda: r.mac.status()["counters"]["reslots"] >= 1, 10.0)
        assert r.mac.status()["counters"]["drift_events"] >= 1
        # Corrected over the air: the tag is back in its own slot and confirmed there again.
        assert await wait_for(lambda: sim_tag.assignment.offset_slots == victim["slot"], 10.0)
        assert await wait_for(lambda: r.mac.status()["tags"][victim_eui]["state"] == "active"
                              and abs(r.mac.status()["tags"][victim_eui]["residual_us"] or 0) < 100, 10.0)
        assert r.mac.assignment(victim_eui).slot == victim["slot"]
    finally:
        await teardown(r)


async def test_a_mute_gateway_costs_syncs_not_the_schedule():
    r = await rig(2, 11, sync_period_s=1.0)
    try:
        assert await wait_for(lambda: len(r.active()) == 2, 15.0), r.mac.status()["tags"]
        before = r.mac.status()
        r.emu.mute_gateway(2.5)  # it ignores the host: requests time out
        assert await wait_for(lambda: r.mac.status()["counters"]["sync_failures"] >= 1, 5.0)
        assert r.gateway.counters.timeouts >= 1
        syncs = r.mac.status()["syncs"]
        assert await wait_for(lambda: r.mac.status()["syncs"] >= syncs + 2, 8.0)  # back to normal
        after = r.mac.status()
        assert after["tags_active"] == 2 and after["reslots"] == before["reslots"]
        assert {e: (t["slot"], t["short_id"]) for e, t in after["tags"].items()} == \
               {e: (t["slot"], t["short_id"]) for e, t in before["tags"].items()}
        assert r.gateway.status()["port"]["losses"] == 0
    finally:
        await teardown(r)
