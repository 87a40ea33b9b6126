"""The MAC controller against an in-memory gateway: joins, syncs, corrections, timeouts, the API."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import pytest

from xrloc_core.errors import ConfigError
from xrloc_core.wire.gateway import TxStatus
from xrloc_core.wire.mac import (JOIN_SLOTS_FLAG_8BIT, JoinAccept, JoinRequest, JoinSlots, Leave, LeaveReason,
                                 Reslot, TimeSync, decode_mac)

from server.gateway import GatewayUnavailable
from server.mac import CapacityError, MacConfig, MacController, TagAssignment, config_from_options

EUI0 = 0x70B3D5499A1C0000
SLOT_S = 1e-3


@dataclass
class Tx:
    msg: object
    at_us: int | None


@dataclass
class Rx:
    packet: bytes
    gateway_time_us: int = 0
    rssi_dbm: float = -60.0
    snr_db: float = 9.0
    host_time_s: float = 0.0


class FakeGateway:
    """The GatewayClient surface the controller uses; records what it is asked to send."""

    def __init__(self, *, offset_us: int = 5_000_000_000) -> None:
        self.on_packet = None
        self.sent: list[Tx] = []
        self.offset_us = offset_us
        self.ready = True
        self.fail_next = 0
        self.started = False

    async def start(self) -> None:
        self.started = True

    async def stop(self) -> None:
        self.started = False

    def gateway_time_us(self, host_s=None):
        return self.offset_us + int(time.monotonic() * 1e6)

    def earliest_start_us(self, at_us, n_bytes):
        return at_us

    def airtime_s(self, n_bytes):
        return 1e-4 * n_bytes  # a fast radio: the tests' time goes into the MAC's own timing

    async def transmit(self, packet, *, at_us=None):
        if not self.ready:
            raise GatewayUnavailable("gateway fake is not ready (opening)")
        await asyncio.sleep(0)
        if self.fail_next and isinstance(decode_mac(packet), TimeSync):  # fail syncs only
            self.fail_next -= 1

            @dataclass
            class R:
                status: TxStatus = TxStatus.BUSY
                t_us: int = 0
            return R()
        self.sent.append(Tx(decode_mac(packet), at_us))

        @dataclass
        class Ok:
            status: TxStatus = TxStatus.SENT
            t_us: int = at_us or self.gateway_time_us()
        return Ok()

    def status(self):
        return {"fake": True}

    # helpers for the tests
    def of(self, kind):
        return [t.msg for t in self.sent if isinstance(t.msg, kind)]

    def entries(self):
        """Every tag entry of every JOIN_ACCEPT sent, in order (first ones and repeats)."""
        return [e for a in self.of(JoinAccept) for e in a.entries]

    def join(self, eui: int, rate_hz: float = 100.0) -> None:
        self.on_packet(Rx(JoinRequest(eui, rate_hz, 3000).encode()))


FAST = dict(sync_period_s=0.5, silence_timeout_s=2.0, assign_retry_s=0.05, assign_attempts=5,
            join_sync_delays_s=(0.02, 0.2), min_sync_gap_s=0.01, reslot_holdoff_s=0.0, tick_s=0.01,
            sync_lead_s=0.01, poll_settle_s=0.02, downlink_lead_s=0.005)


async def until(cond, timeout_s: float = 3.0) -> None:
    """Wait (polling) until ``cond()`` holds; fails the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.005)


class Blinks:
    """Receiver-time blinks of scheduled tags: slot centres on a receiver clock with an offset."""

    def __init__(self, mac: MacController, rx_offset_s: float = 7.77) -> None:
        self.mac = mac
        self.k: dict[int, int] = {}
        self.rx_offset_s = rx_offset_s
        self.frame = 0

    def superframe(self, *, shift_s: dict[int, float] | None = None, skip=lambda sid, k: False) -> None:
        """One superframe (1 s of receiver time) of blinks of every assigned tag, time-ordered."""
        out = []
        for a in self.assignments():
            for n in range(a.slot, 1000, a.period_slots):
                t = self.rx_offset_s + self.frame + (n + 0.5) * SLOT_S + (shift_s or {}).get(a.short_id, 0.0)
                out.append((t, a.short_id))
        for t, sid in sorted(out):
            k = self.k.get(sid, 0)
            self.k[sid] = k + 1
            if not skip(sid, k):
                self.mac.observe_blink(sid, k % 256, t)
        self.frame += 1

    def assignments(self) -> list[TagAssignment]:
        return [a for e in list(self.mac.status()["tags"]) if (a := self.mac.assignment(e)) is not None]


def make_mac(*, clock=time.monotonic, **overrides) -> MacController:
    gw = FakeGateway()
    events = {"assigned": [], "removed": []}
    allowed = {"deny": set()}
    m = MacController(gw, MacConfig(**{**FAST, **overrides}), on_assignment=events["assigned"].append,
                      on_removed=events["removed"].append, allow_join=lambda e: e not in allowed["deny"],
                      clock=clock)
    m.events = events
    m.deny = allowed["deny"]
    return m


@pytest.fixture
async def mac():
    m = make_mac()
    await m.start()
    yield m
    await m.stop()


def eui(i: int) -> str:
    return f"{EUI0 + i:016x}"


async def test_join_is_accepted_with_the_time_and_repeated_until_heard(mac):
    gw = mac.gateway
    gw.join(EUI0 + 1, 100.0)
    await until(lambda: len(gw.entries()) >= 3)  # repeated: the tag has not blinked yet
    a = gw.entries()[0]
    assert a.eui == EUI0 + 1 and a.period_slots == 10 and 1 <= a.short_id <= 254
    assert mac.eui_for(a.short_id) == eui(1)
    first = next(t for t in gw.sent if isinstance(t.msg, JoinAccept))
    # the accept carries its own transmit time and superframe, like a sync: the tag can blink in its
    # slot at once, from the accept's superframe on
    assert first.msg.gateway_time_us == first.at_us and first.msg.superframe == first.at_us // 1_000_000
    assert first.msg.epoch == first.msg.superframe
    assert mac.events["assigned"] == [TagAssignment(eui(1), a.short_id, a.slot_offset, 10, 100.0,
                                                    mac.events["assigned"][0].epoch)]
    b = Blinks(mac)
    for _ in range(100):
        b.superframe()
        if mac.status()["tags"][eui(1)]["state"] == "active":
            break
        await asyncio.sleep(0.02)
    assert mac.status()["tags"][eui(1)]["state"] == "active"
    n = len(gw.entries())
    await asyncio.sleep(0.3)
    assert len(gw.entries()) == n  # heard in its slot: no more repeats


async def test_repeats_stop_after_the_attempts(mac):
    gw = mac.gateway
    gw.join(EUI0 + 2)
    await until(lambda: len(gw.entries()) == 5)
    await asyncio.sleep(0.5)
    assert len(gw.entries()) == 5
    gw.join(EUI0 + 2)  # asks again: starts over with the same slot
    await until(lambda: len(gw.entries()) >= 6)
    assert len({(m.short_id, m.slot_offset) for m in gw.entries()}) == 1


async def test_ten_tags_at_100_hz_get_distinct_slots_and_the_eleventh_is_refused(mac):
    gw = mac.gateway
    for i in range(11):
        gw.join(EUI0 + i, 100.0)
    await until(lambda: len({m.eui for m in gw.entries()}) == 10)
    await asyncio.sleep(0.05)
    msgs = {m.eui: m for m in gw.entries()}
    assert EUI0 + 10 not in msgs
    assert len(gw.of(JoinAccept)[0].entries) == 10  # one packet answers all of them
    assert sorted(m.slot_offset for m in msgs.values()) == list(range(10))
    assert len({m.short_id for m in msgs.values()}) == 10
    st = mac.status()
    assert st["counters"]["joins_refused"] >= 1 and st["free_slots"] == 0
    with pytest.raises(CapacityError) as err:
        mac.add_tag(eui(20), 1.0)
    assert err.value.free_slots == 0 and "0 of 1000 slots are free" in str(err.value)


async def test_join_policy_and_malformed_uplinks(mac):
    gw = mac.gateway
    mac.deny.add(eui(3))
    gw.join(EUI0 + 3)
    gw.on_packet(Rx(b"\x01\x02garbage"))
    packet = JoinRequest(EUI0 + 4, 10.0, 3000).encode()
    gw.on_packet(Rx(packet[:-1] + bytes([packet[-1] ^ 1])))  # CRC broken
    gw.on_packet(Rx(TimeSync(1, 1).encode()))  # a downlink type heard as an uplink
    await asyncio.sleep(0.05)
    c = mac.status()["counters"]
    assert c["joins_rejected"] == 1 and c["uplink_errors"] == 3 and c["uplinks"] == 4
    assert gw.entries() == [] and mac.status()["tags"] == {}


async def test_syncs_carry_their_own_air_time_and_superframe(mac):
    gw = mac.gateway
    await until(lambda: len(gw.of(TimeSync)) >= 2, timeout_s=2.0)  # start-up sync + one period
    for tx in (t for t in gw.sent if isinstance(t.msg, TimeSync)):
        assert tx.msg.gateway_time_us == tx.at_us
        assert tx.msg.superframe == tx.at_us // 1_000_000
        assert tx.msg.slot_us == 1000 and tx.msg.slots_per_superframe == 1000
    assert mac.status()["last_sync"]["superframe"] == gw.of(TimeSync)[-1].superframe


async def test_a_failed_sync_is_retried_and_counted(mac):
    gw = mac.gateway
    await until(lambda: gw.of(TimeSync))
    gw.fail_next = 1
    n = len(gw.of(TimeSync))
    gw.join(EUI0 + 5)  # asks for extra syncs; the first attempt fails
    await until(lambda: len(gw.of(TimeSync)) > n)
    assert mac.gateway.fail_next == 0 and mac.status()["counters"]["sync_failures"] == 1


def fail_first(monkeypatch, cls, n: int) -> list[int]:
    """Make ``cls.encode`` raise ValueError on its first ``n`` calls; returns the call counter."""
    real = cls.encode
    calls = [0]

    def encode(self):
        calls[0] += 1
        if calls[0] <= n:
            raise ValueError(f"{cls.__name__} cannot be encoded")
        return real(self)
    monkeypatch.setattr(cls, "encode", encode)
    return calls


async def test_a_failing_encoder_stops_neither_downlinks_nor_syncs(mac, monkeypatch, caplog):
    gw = mac.gateway
    await until(lambda: gw.of(TimeSync))
    n_syncs = len(gw.of(TimeSync))
    assignments = fail_first(monkeypatch, JoinAccept, 2)
    syncs = fail_first(monkeypatch, TimeSync, 2)
    caplog.set_level("DEBUG", logger="server.mac")
    gw.join(EUI0 + 1)  # its accept and its extra sync both fail twice, then go out
    await until(lambda: gw.entries() and len(gw.of(TimeSync)) > n_syncs)
    assert assignments[0] >= 3 and syncs[0] >= 3
    assert gw.entries()[0].eui == EUI0 + 1
    c = mac.status()["counters"]
    assert c["task_errors"] == 4 and c["downlink_failures"] == 2
    mac.remove_tag(eui(1))  # the sender still works for other kinds too
    await until(lambda: gw.of(Leave))
    for what in ("accept dropped", "sync failed"):
        levels = [r.levelname for r in caplog.records if what in r.getMessage()]
        assert levels == ["WARNING", "DEBUG"], (what, levels)


async def test_downlinks_wait_quietly_for_a_gateway_that_is_opening(caplog):
    m = make_mac()
    m.gateway.ready = False
    caplog.set_level("DEBUG", logger="server.mac")
    await m.start()
    try:
        m.gateway.join(EUI0 + 1)
        await until(lambda: m.status()["tags"].get(eui(1), {}).get("state") == "assigning")
        await asyncio.sleep(0.1)  # several assignment repeats and sync attempts fall in here
        assert m.gateway.sent == []
        m.gateway.ready = True
        await until(lambda: m.gateway.entries() and m.gateway.of(TimeSync))
        assert m.gateway.entries()[0].eui == EUI0 + 1
        c = m.status()["counters"]
        assert c["downlink_failures"] == 0 and c["sync_failures"] == 0
    finally:
        await m.stop()
    assert [r for r in caplog.records if r.levelno >= 30] == []


async def joined(mac, n, rate=100.0):
    gw = mac.gateway
    for i in range(n):
        gw.join(EUI0 + 100 + i, rate)
    await until(lambda: len({m.eui for m in gw.entries()}) == n)
    b = Blinks(mac)
    # The tags blink in their slots from their accept on (it carries the time).
    for _ in range(100):
        b.superframe()
        if all(t["state"] == "active" for t in mac.status()["tags"].values()):
            break
        await asyncio.sleep(0.02)
    assert all(t["state"] == "active" for t in mac.status()["tags"].values())
    assert mac.status()["counters"]["reslots"] == 0
    return b


async def test_a_tag_drifting_out_of_its_slot_is_corrected(mac):
    b = await joined(mac, 4)
    victim = b.assignments()[2]
    before = len(mac.gateway.of(Reslot))
    b.superframe(shift_s={victim.short_id: 0.35e-3})
    fixes = mac.gateway.of(Reslot)[before:]
    await until(lambda: len(mac.gateway.of(Reslot)) > before)
    fixes = mac.gateway.of(Reslot)[before:]
    assert {f.short_id for f in fixes} == {victim.short_id}
    assert (fixes[0].slot_offset, fixes[0].period_slots) == (victim.slot, victim.period_slots)  # same slot
    assert mac.status()["counters"]["drift_events"] >= 1
    assert mac.status()["tags"][victim.eui]["corrections"] >= 1


async def test_a_tag_losing_blinks_while_all_keep_time_is_moved(mac):
    b = await joined(mac, 3)
    victim = b.assignments()[0]
    n_assigned = len(mac.events["assigned"])
    for _ in range(3):
        b.superframe(skip=lambda sid, k: sid == victim.short_id and k % 2 == 0)
    await until(lambda: mac.gateway.of(Reslot))
    r = mac.gateway.of(Reslot)[-1]
    assert r.short_id == victim.short_id and r.slot_offset != victim.slot
    new = mac.assignment(victim.eui)
    assert new.slot == r.slot_offset and new.epoch == r.effective
    assert mac.events["assigned"][n_assigned:] == [new]
    slots = [a.slot for a in b.assignments()]
    assert len(set(slots)) == len(slots)


async def test_the_drifting_tag_not_its_victim_is_corrected_on_collisions(mac):
    b = await joined(mac, 4)
    tags = sorted(b.assignments(), key=lambda a: a.slot)
    offender, victim = tags[1], tags[0]
    # The offender keeps slipping; the victim loses blinks to it.
    b.superframe(shift_s={offender.short_id: 0.3e-3}, skip=lambda sid, k: sid == victim.short_id and k % 2 == 0)
    await until(lambda: mac.gateway.of(Reslot))
    assert offender.short_id in {r.short_id for r in mac.gateway.of(Reslot)}
    assert mac.assignment(victim.eui).slot == victim.slot  # the victim keeps its slot


async def test_a_silent_tag_times_out():
    # MAC time jumps ahead of the wall clock; the margins dwarf the real time the test takes on a
    # loaded machine, so only the jumps decide who times out
    skipped = [0.0]
    mac = make_mac(silence_timeout_s=10.0, clock=lambda: time.monotonic() + skipped[0])
    await mac.start()
    try:
        b = await joined(mac, 2)
        quiet, loud = b.assignments()
        skipped[0] += 6.0  # both silent for 6 s of MAC time: inside the timeout, with seconds to spare
        b.superframe(skip=lambda sid, k: sid == quiet.short_id)
        await asyncio.sleep(5 * FAST["tick_s"])
        assert mac.events["removed"] == [] and mac.gateway.of(Leave) == []
        skipped[0] += 6.0  # the quiet tag has now been silent for 12 s, the loud one for 6 s
        b.superframe(skip=lambda sid, k: sid == quiet.short_id)
        await until(lambda: mac.events["removed"])
        assert mac.events["removed"] == [quiet.eui]
        assert mac.eui_for(quiet.short_id) is None and mac.assignment(loud.eui) is not None
        await until(lambda: mac.gateway.of(Leave))  # the downlink goes out from the sender task
        leave = mac.gateway.of(Leave)
        assert leave[-1].short_id == quiet.short_id and leave[-1].reason == LeaveReason.TIMEOUT
        assert mac.status()["used_slots"] == 100
    finally:
        await mac.stop()


async def test_remove_tag_sends_leave_and_frees_slots(mac):
    b = await joined(mac, 2)
    gone = b.assignments()[0]
    mac.remove_tag(gone.eui)
    await until(lambda: mac.gateway.of(Leave))
    assert mac.gateway.of(Leave)[-1] == Leave(gone.short_id, LeaveReason.EVICTED)
    assert mac.eui_for(gone.short_id) is None and mac.status()["used_slots"] == 100
    assert mac.events["removed"] == []  # the caller asked for it
    mac.remove_tag(gone.eui)  # unknown now: nothing happens


async def test_a_tag_asking_to_leave_is_removed(mac):
    b = await joined(mac, 1)
    a = b.assignments()[0]
    mac.gateway.on_packet(Rx(Leave(a.short_id, LeaveReason.TAG_REQUEST).encode()))
    assert mac.events["removed"] == [a.eui] and mac.eui_for(a.short_id) is None


async def test_set_rate_reslots_and_keeps_the_old_slot_when_full(mac):
    b = await joined(mac, 2, rate=10.0)
    a = b.assignments()[0]
    new = mac.set_rate(a.eui, 100.0)
    assert new.period_slots == 10 and new.rate_hz == 100.0
    await until(lambda: mac.gateway.of(Reslot))
    assert mac.gateway.of(Reslot)[-1].period_slots == 10
    for i in range(8):
        mac.add_tag(eui(50 + i), 100.0)
    with pytest.raises(CapacityError):
        mac.set_rate(a.eui, 500.0)
    assert mac.assignment(a.eui) == new
    with pytest.raises(KeyError):
        mac.set_rate(eui(999), 1.0)


async def test_registered_tag_gets_its_reserved_slot_on_join(mac):
    reserved = mac.add_tag(eui(7), 50.0)
    assert reserved.rate_hz == 50.0 and reserved.period_slots == 20
    assert mac.add_tag(eui(7), 50.0) == reserved  # idempotent
    assert mac.gateway.entries() == []  # nobody to tell yet
    mac.gateway.join(EUI0 + 7, 100.0)
    await until(lambda: mac.gateway.entries())
    m = mac.gateway.entries()[0]
    assert (m.short_id, m.slot_offset, m.period_slots) == (reserved.short_id, reserved.slot, 20)
    assert mac.events["assigned"] == []  # the daemon already has it from add_tag


async def test_restore_keeps_assignments_and_skips_clashes():
    gw = FakeGateway()
    assigned = []
    m = MacController(gw, MacConfig(**FAST), on_assignment=assigned.append, on_removed=None, allow_join=None)
    saved = [TagAssignment(eui(1), 5, 3, 10, 100.0, 42), TagAssignment(eui(2), 6, 15, 20, 50.0, 42),
             TagAssignment(eui(3), 5, 4, 10, 100.0, 42)]  # short id 5 twice: skipped
    m.restore(saved)
    assert m.assignment(eui(1)) == saved[0] and m.eui_for(6) == eui(2) and m.assignment(eui(3)) is None
    assert assigned == []
    assert m.add_tag(eui(4), 100.0).slot not in (3, 5)
    m._tick(time.monotonic() + 10 * FAST["silence_timeout_s"])  # never heard since: kept
    assert m.assignment(eui(1)) == saved[0]
    m.observe_blink(5, 0, 1.0)  # heard once, then silent: times out
    m._tick(time.monotonic() + 10 * FAST["silence_timeout_s"])
    assert m.assignment(eui(1)) is None and m.assignment(eui(2)) == saved[1]


@pytest.mark.parametrize("key, value", [("sync_period_s", 0), ("sync_period_s", -1.0), ("join", "closed"),
                                        ("drift_tolerance_s", 0.6e-3), ("superframe_slots", 0),
                                        ("loss_threshold", 1.5), ("join_sync_delays_s", (-1.0,)),
                                        ("tick_s", "fast"), ("sync_period_s", True), ("slot_s", None),
                                        ("reslot_holdoff_s", "0"), ("loss_threshold", "0.2"),
                                        ("join_sync_delays_s", 5), ("join_sync_delays_s", "0.3"),
                                        ("join_sync_delays_s", (0.3, "10")), ("join", ["open"]),
                                        ("superframe_slots", 65536), ("superframe_slots", 1000.0),
                                        ("slot_s", 1.5e-6), ("slot_s", 0.0655351), ("slot_s", 0.070),
                                        ("slot_s", 1e-7), ("superframe_slots", 99)])
def test_bad_config_names_the_key(key, value):
    with pytest.raises(ConfigError) as err:
        MacConfig(**{key: value})
    assert err.value.key == f"mac.{key}"
    with pytest.raises(ConfigError) as err:
        config_from_options({key: value})
    assert err.value.key == f"mac.{key}" and str(err.value).startswith(f"<config>: mac.{key}: ")


@pytest.mark.parametrize("slot_s, slots", [(2e-6, 50_000), (0.001, 100), (0.001, 1000), (0.000488, 2048),
                                           (0.065535, 65535)])
def test_any_accepted_slot_layout_fits_a_time_sync(slot_s, slots):
    cfg = MacConfig(slot_s=slot_s, superframe_slots=slots, drift_tolerance_s=slot_s / 4)
    at_us = 10 * 365 * 86400 * 10**6  # a gateway up for ten years
    sync = TimeSync(at_us, int(at_us // (cfg.superframe_s * 1e6)), int(round(cfg.slot_s * 1e6)),
                    cfg.superframe_slots)
    assert decode_mac(sync.encode()) == sync and sync.slot_us == round(slot_s * 1e6)


def test_config_from_the_mac_table():
    cfg = config_from_options({"sync_period_s": 30.0, "join_sync_delays_s": [0.5, 5.0]}, join="registered")
    assert cfg.sync_period_s == 30.0 and cfg.join_sync_delays_s == (0.5, 5.0) and cfg.join == "registered"
    with pytest.raises(ConfigError):
        config_from_options({"sync_period": 30.0})


async def test_registered_join_policy_without_callback():
    gw = FakeGateway()
    m = MacController(gw, MacConfig(**{**FAST, "join": "registered"}), on_assignment=None, on_removed=None,
                      allow_join=None)
    await m.start()
    try:
        gw.join(EUI0 + 1)
        m.add_tag(eui(2), 10.0)
        gw.join(EUI0 + 2)
        await until(lambda: gw.entries())
        assert {x.eui for x in gw.entries()} == {EUI0 + 2}
        assert m.status()["counters"]["joins_rejected"] == 1
    finally:
        await m.stop()


async def test_status_has_flat_figures_for_the_metrics(mac):
    await joined(mac, 3, rate=50.0)
    st = mac.status()
    assert st["tags_assigned"] == st["tags_active"] == 3
    assert st["used_slots"] == 150 and st["free_slots"] == 850 and st["occupancy"] == pytest.approx(0.15)
    assert st["syncs"] == st["counters"]["syncs_sent"] >= 1 and st["schedule"]["tags"] == 3
    assert st["gateway"] == {"fake": True}


def test_short_ids_follow_the_factory_address_and_are_not_reused_at_once():
    gw = FakeGateway()
    t = [0.0]
    m = MacController(gw, MacConfig(**FAST), clock=lambda: t[0])
    a = m.add_tag(f"{0x70B3D50000000007:016x}", 10.0)
    assert a.short_id == 7  # the EUI's low byte: the address it blinks with before joining
    b = m.add_tag(f"{0x1122330000000007:016x}", 10.0)  # same low byte: another id
    assert b.short_id not in (0, 7, 255)
    m.remove_tag(b.eui)
    c = m.add_tag(f"{0x99AA000000000000:016x}", 10.0)  # low byte 0 is no short id
    assert c.short_id not in (0, 7, b.short_id)  # b's id rests for a silence timeout
    t[0] += FAST["silence_timeout_s"] + 0.1
    m.remove_tag(c.eui)
    t[0] += FAST["silence_timeout_s"] + 0.1
    d = m.add_tag(f"{0x99AA000000000000:016x}", 10.0)
    assert d.short_id == b.short_id  # the lowest free one again


def test_blinks_of_a_reserved_address_are_not_its_tag():
    gw = FakeGateway()
    m = MacController(gw, MacConfig(**FAST))
    a = m.add_tag(eui(9), 100.0)
    m.observe_blink(a.short_id, 1, 10.0)  # someone's factory address: the reserved tag never joined
    st = m.status()
    assert st["tags"][a.eui]["state"] == "reserved" and st["tags"][a.eui]["blinks"] == 0
    assert st["counters"]["unknown_blinks"] == 1


async def test_a_tag_being_assigned_is_not_timed_out_while_repeats_remain():
    gw = FakeGateway()
    cfg = MacConfig(**{**FAST, "assign_retry_s": 0.1, "assign_attempts": 6, "silence_timeout_s": 0.2})
    removed = []
    m = MacController(gw, cfg, on_removed=removed.append)
    await m.start()
    try:
        gw.join(EUI0 + 1)
        await asyncio.sleep(0.4)  # silent for twice the timeout, but still being assigned
        assert removed == [] and len(gw.entries()) >= 2
        await until(lambda: removed == [eui(1)], timeout_s=3.0)  # repeats spent, still silent
    finally:
        await m.stop()


async def test_assignments_from_a_later_gateway_clock_get_a_fresh_epoch():
    """The gateway rebooted (its clock restarted) since these assignments were stored."""
    gw = FakeGateway(offset_us=0)
    assigned = []
    m = MacController(gw, MacConfig(**FAST), on_assignment=assigned.append)
    far = gw.gateway_time_us() // 1_000_000 + 50_000
    m.restore([TagAssignment(eui(1), 1, 3, 10, 100.0, far), TagAssignment(eui(2), 2, 4, 10, 100.0, 5)])
    await m.start()
    try:
        await until(lambda: gw.of(Reslot))
        r = gw.of(Reslot)[0]
        now_sf = gw.gateway_time_us() // 1_000_000
        assert (r.short_id, r.slot_offset, r.period_slots) == (1, 3, 10) and now_sf <= r.effective <= now_sf + 3
        assert [a.eui for a in assigned] == [eui(1)] and m.assignment(eui(1)).epoch == r.effective
        assert m.assignment(eui(2)).epoch == 5  # in the past: nothing to do
    finally:
        await m.stop()


async def test_set_rate_moves_others_when_only_a_repack_fits():
    gw = FakeGateway()
    assigned = []
    m = MacController(gw, MacConfig(**FAST), on_assignment=assigned.append)
    saved = [TagAssignment(eui(i), 10 + i, i, 10, 100.0, 0) for i in range(9)]
    saved += [TagAssignment(eui(20), 30, 9, 100, 10.0, 0), TagAssignment(eui(21), 31, 19, 100, 10.0, 0),
              TagAssignment(eui(22), 32, 29, 100, 10.0, 0)]
    m.restore(saved)
    await m.start()
    try:
        new = m.set_rate(eui(22), 50.0)
        assert new.period_slots == 20 and new.rate_hz == 50.0
        await until(lambda: len(gw.of(Reslot)) >= 2)
        moved = [a for a in assigned if a.eui != eui(22)]
        assert len(moved) == 1 and moved[0].eui in (eui(20), eui(21))
        assert {r.short_id for r in gw.of(Reslot)} == {32, m.assignment(moved[0].eui).short_id}
        slots = [set(range(a.slot, 1000, a.period_slots)) for a in (m.assignment(e) for e in m.status()["tags"])]
        assert sum(len(x) for x in slots) == len(set().union(*slots)) == 970
    finally:
        await m.stop()


def test_bad_tag_ids_and_rates_are_clear_errors_that_change_nothing():
    from xrloc_core.schedule import ScheduleError

    m = MacController(FakeGateway(), MacConfig(**FAST))
    for bad_eui, rate in [("not-an-eui", 10.0), ("70b3d5", 10.0), (eui(1), 0.0), (eui(1), 5000.0)]:
        with pytest.raises(ScheduleError):
            m.add_tag(bad_eui, rate)
    assert m.status()["tags"] == {} and m.status()["used_slots"] == 0
    m.restore([TagAssignment("zz", 1, 0, 10, 100.0, 0)])  # a corrupt record is skipped
    assert m.status()["tags"] == {}


# -- onboarding: join rounds from the addresses the receivers hear -----------------------------------

async def test_heard_addresses_are_polled_in_one_round_and_answered_in_one_accept(mac):
    gw = mac.gateway
    await until(lambda: gw.of(TimeSync))
    for k in range(3):  # unjoined tags blink with their factory addresses (the EUI's low byte)
        for a in (0x11, 0x22, 0x33):
            mac.observe_blink(a, k, 10.0 + k * 0.01)
    await until(lambda: gw.of(JoinSlots))
    round_ = gw.of(JoinSlots)[0]
    assert round_.polled == (0x11, 0x22, 0x33) and round_.open_slots == 2
    assert round_.flags == JOIN_SLOTS_FLAG_8BIT  # 8-bit ids (no extended reports seen)
    assert round_.slot_ms == 4  # a request (16 B x 0.1 ms on the fake radio) + 2 ms guard, whole ms
    tx = next(t for t in gw.sent if isinstance(t.msg, JoinSlots))
    assert round_.gateway_time_us == tx.at_us  # it carries the time, like a sync
    for a in (0x11, 0x22, 0x33):  # each answers in its slot
        gw.join(EUI0 + a, 100.0)
    await until(lambda: gw.of(JoinAccept))
    accept = gw.of(JoinAccept)[0]
    assert sorted(e.short_id for e in accept.entries) == [0x11, 0x22, 0x33]  # the factory addresses
    assert mac.status()["join_rounds"] == 1 and mac.status()["accepts"] == 1
    assert mac.status()["onboarding"]["polled"] == 3 and mac.status()["tags_waiting"] == 0
    # their own addresses are not polled again
    mac.observe_blink(0x22, 9, 11.0)
    await asyncio.sleep(0.1)
    assert len(gw.of(JoinSlots)) == 1


async def test_nothing_goes_on_air_while_a_round_listens():
    m = make_mac(poll_settle_s=0.01, sync_period_s=0.05)
    gw = m.gateway
    sent_at = []
    real = gw.transmit

    async def stamped(packet, *, at_us=None):
        res = await real(packet, at_us=at_us)
        sent_at.append((time.monotonic(), type(decode_mac(packet)).__name__))
        return res
    gw.transmit = stamped
    m.onboarding.slot_s = 0.05  # join slots of 50 ms: 5 polled + 2 open slots listen for 0.35 s
    await m.start()
    try:
        await until(lambda: gw.of(TimeSync))
        for a in range(1, 6):
            m.observe_blink(a, 0, 1.0)
        await until(lambda: gw.of(JoinSlots))
        listen_end = m.onboarding.listening_until()
        r = next(t for t, kind in sent_at if kind == "JoinSlots")
        assert listen_end - r == pytest.approx(0.35, abs=0.02)
        await asyncio.sleep(0.5)
        quiet = [kind for t, kind in sent_at if r < t < listen_end]
        assert quiet == [], quiet  # syncs fell due every 50 ms, yet none was sent inside the round
        assert sum(1 for t, kind in sent_at if t > listen_end and kind == "TimeSync") >= 2
    finally:
        await m.stop()


async def test_short_ids_are_16_bits_once_the_receivers_send_extended_reports():
    m = make_mac()
    seen = [(0, 0)]
    m.reports_seen = lambda: seen[0]
    await m.start()
    try:
        gw = m.gateway
        m._tick(time.monotonic())
        assert m.address_bits == 8
        seen[0] = (0, 500)  # extended (14-byte) reports only
        m._tick(time.monotonic())
        assert m.address_bits == 16 and m.status()["short_id_bits"] == 16
        m.observe_blink(0x1234, 0, 1.0)
        await until(lambda: gw.of(JoinSlots))
        assert gw.of(JoinSlots)[0].polled == (0x1234,) and gw.of(JoinSlots)[0].flags == 0
        gw.join(0x70B3D59000001234, 1.0)
        await until(lambda: gw.entries())
        assert gw.entries()[0].short_id == 0x1234  # the EUI's low 16 bits
        for i in range(300):  # beyond 254 tags
            m.add_tag(eui(0x1000 + i), 1.0)
        assert max(m.assignment(eui(0x1000 + i)).short_id for i in range(300)) > 254
        seen[0] = (10, 500)  # a receiver sends 13-byte reports again: new ids are 8 bits
        m._tick(time.monotonic())
        assert m.address_bits == 8
    finally:
        await m.stop()


def test_fixed_short_id_bits_ignore_the_reports():
    m = MacController(FakeGateway(), MacConfig(**{**FAST, "short_id_bits": 16}))
    m.reports_seen = lambda: (100, 0)
    m._tick(time.monotonic())
    assert m.address_bits == 16
    with pytest.raises(ConfigError) as err:
        MacConfig(short_id_bits=12)
    assert err.value.key == "mac.short_id_bits"


async def test_a_tag_waiting_for_its_accept_is_named_by_its_factory_address():
    m = make_mac()
    m.reports_seen = lambda: (0, 1)
    m._tick(time.monotonic())  # 16-bit ids
    taken = m.add_tag(eui(0x0042), 10.0)  # a registered tag holds id 0x42 ...
    await m.start()
    try:
        gw = m.gateway
        gw.join(0x5555000000000042, 10.0)  # ... so this tag, factory address 0x42 as well, gets another
        await until(lambda: gw.entries())
        other = m.assignment("5555000000000042")
        assert other.short_id != 0x42 and taken.short_id == 0x42
        assert m.eui_for(other.short_id) == "5555000000000042"
        assert m.eui_for(0x42) == eui(0x0042)  # the id's owner comes first
    finally:
        await m.stop()
