"""Naming blinks: a tag the MAC cannot name yet is localized under its report address, and when it
joins its filter goes on under its EUI-64 (one track, announced on the stream); provisional tags
that fall silent are dropped."""

from __future__ import annotations

import time

import numpy as np

from server.mac import MacConfig, MacController
from server.metrics import Metrics
from server.pipeline import Pipeline
from server.stream import Client, StreamHub, Subscription
from xrloc_core.frames import frame_maps
from server.tags import TagService
from xrloc_core.geometry import paper_setup
from xrloc_core.measurement import Fix, Measurement

EUI = 0x70B3D59000000000


class StepFilter:
    """Fixes one step along x per update: a continuing track, not a fresh start."""

    def __init__(self, tag: str) -> None:
        self.tag = tag
        self.n = 0

    def update(self, m: Measurement) -> Fix:
        self.n += 1
        return Fix(self.tag, m.seq, 0.0, 0.01 * self.n, 1.0, 0.0, 0.0, 0.0, ((1e-4, 0.0), (0.0, 1e-4)), "tracking")


class FakeConn:
    peer = "test"

    async def send(self, data) -> None:
        pass

    def buffered(self) -> int:
        return 0

    def abort(self) -> None:
        pass


class FakeGateway:
    on_packet = None
    ready = False

    def gateway_time_us(self, host_s=None):
        return None

    def status(self):
        return {}


def rig(join: str = "open"):
    hub = StreamHub()
    conn = FakeConn()
    client = Client(1, conn, encoding="json", sub=Subscription(), fmap=frame_maps()["array"], hub=hub)
    hub.add(client)
    tags = TagService(join=join)
    mac = MacController(FakeGateway(), MacConfig(join=join))
    pipe = Pipeline(paper_setup(), assembler=None, filter_factory=StepFilter, hub=hub, metrics=Metrics(),
                    tag_name=tags.name_of)
    tags.bind(pipe, mac)
    mac.on_assignment = tags.assignment_changed
    return pipe, tags, mac, client


def blink(addr: int, seq: int) -> Measurement:
    return Measurement(str(addr), seq, 0.01 * seq, np.zeros(6), np.zeros(6))


def test_a_waiting_tag_is_localized_and_goes_on_under_its_eui_when_it_joins():
    pipe, tags, mac, client = rig()
    for k in range(3):
        pipe.measurement_received(blink(0x21, k), time.perf_counter_ns())
    assert list(pipe.tags) == ["addr-33"] and pipe.tags["addr-33"].fixes == 3
    mac._join(f"{EUI + 0x21:016x}", 100.0)  # its join request: short id 0x21, its factory address
    eui = f"{EUI + 0x21:016x}"
    assert list(pipe.tags) == [eui]
    live = pipe.tags[eui]
    assert live.fixes == 3 and live.filter.tag == eui and live.filter.n == 3  # the same filter
    pipe.measurement_received(blink(0x21, 3), time.perf_counter_ns())
    assert live.last_fix.tag == eui and live.last_fix.x == 0.04  # one step on, no restart
    events = [m.doc(client.fmap) for m in client._events if m.doc(client.fmap)["event"] == "identified"]
    assert [(e["tag"], e["was"]) for e in events] == [(eui, "addr-33")]
    # events go out before the slots' fixes, so the rename is announced before the first fix under it
    items = [(m.kind, m.tag, m.doc(client.fmap).get("event")) for m in client._take()]
    assert items.index(("tag", eui, "identified")) < items.index(("location", eui, None))
    assert pipe.c_renamed.value == 1 and tags.provisional("addr-33") and not tags.provisional(eui)


def test_registered_only_leaves_unknown_addresses_unlocalized():
    pipe, tags, mac, _ = rig(join="registered")
    pipe.measurement_received(blink(0x21, 0), time.perf_counter_ns())
    assert pipe.tags == {} and pipe.c_unknown.value == 1


def test_silent_provisional_tags_are_dropped_and_named_ones_kept():
    pipe, tags, mac, _ = rig()
    pipe.measurement_received(blink(0x05, 0), time.perf_counter_ns())
    pipe.measurement_received(blink(0x06, 0), time.perf_counter_ns())
    mac._join(f"{EUI + 0x06:016x}", 10.0)
    for live in pipe.tags.values():
        live.last_seen_s -= 20.0
    assert pipe.forget_silent(tags.provisional, 10.0) == 1
    assert list(pipe.tags) == [f"{EUI + 0x06:016x}"]


def test_rename_never_merges_two_tracks():
    pipe, tags, mac, _ = rig()
    pipe.measurement_received(blink(0x07, 0), time.perf_counter_ns())
    eui = f"{EUI + 0x07:016x}"
    pipe.measurement_received(blink(0x07, 0), time.perf_counter_ns())
    pipe.tags[eui] = pipe.tags["addr-7"]
    assert not pipe.rename("addr-7", eui) and not pipe.rename("addr-99", "x")
