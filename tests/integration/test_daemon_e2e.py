"""The whole system through pseudo-terminals: the emulator's six receivers and LoRa gateway, the
daemon with its MAC, filters, REST API and stream, compared against the emulator's ground truth."""

import asyncio
import dataclasses
import json
import os
import sys

import httpx
import numpy as np
import pytest
import websockets

from server.config import load_config
from server.daemon import Daemon
from server.emulator import Emulator, EmulatorOptions
from server.store import Store
from xrloc_core.sim.scenario import Scenario

MEASURE_S = 10.0
TRACK_TIMEOUT_S = 90.0
"""Joining and converging take a few seconds; on a host so loaded that the emulator's gateway misses
its 1 s answer deadline, the session is reopened and tags that were not answered back off (up to
32 s between requests), so the wait allows two back-off rounds."""


async def start_emulator(tmp_path, **scenario) -> Emulator:
    emu = Emulator(EmulatorOptions(scenario=Scenario(**scenario), run_dir=str(tmp_path / "run"),
                                   truth_port=None, server_port=0, state_dir=str(tmp_path / "state")))
    await emu.start()
    return emu


async def wait_for(pred, timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.1)


def tracking(d: Daemon, n: int) -> bool:
    """``n`` tags confirmed in their slots by the MAC, each filter tracking."""
    if d.mac is not None:
        mac_tags = d.mac.status()["tags"]
        if sum(1 for t in mac_tags.values() if t["state"] == "active") != n:
            return False
    tags = d.pipeline.tags
    return sum(1 for t in tags.values() if t.last_fix is not None and t.last_fix.state == "tracking") == n


class EmulatorProcess:
    """``xrloc emulate`` in its own process (so that emulating 1000 blinks/s does not share a core
    with the daemon under test), its ground truth read from the JSONL-over-TCP port."""

    def __init__(self, run_dir, *args: str) -> None:
        self.run_dir = str(run_dir)
        self.args = args
        self.proc = None
        self.truth: dict[tuple[str, int], tuple[float, float]] = {}
        self._reader = None

    async def start(self) -> None:
        os.makedirs(self.run_dir, exist_ok=True)
        self.log = os.path.join(self.run_dir, "emulator.log")
        with open(self.log, "wb") as err:  # a file, not a pipe nobody reads: it cannot fill up
            self.proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "server.cli", "emulate", "--dir", self.run_dir, "--server-port", "0",
                "--truth-port", "0", *self.args, stdout=asyncio.subprocess.DEVNULL, stderr=err)
        info = os.path.join(self.run_dir, "emulator.json")
        await wait_for(lambda: os.path.exists(info) or self.proc.returncode is not None, 30.0, "the emulator")
        if self.proc.returncode is not None:
            with open(self.log, encoding="utf-8", errors="replace") as fh:
                raise AssertionError(f"the emulator exited: {fh.read()[-2000:]}")
        with open(info, encoding="utf-8") as fh:
            self.info = json.load(fh)
        reader, self._writer = await asyncio.open_connection("127.0.0.1", self.info["truth_port"])
        self._reader = asyncio.create_task(self._read(reader), name="test:truth-reader")

    async def _read(self, reader) -> None:
        while line := await reader.readline():
            t = json.loads(line)
            self.truth[(t["eui"], t["seq"] & 0xFF)] = (t["x"], t["y"])

    def position(self, eui: str, seq: int):
        return self.truth.get((eui, seq & 0xFF))

    async def stop(self) -> None:
        if self._reader is not None:
            self._reader.cancel()
            await asyncio.gather(self._reader, return_exceptions=True)
            self._writer.close()
        if self.proc is not None and self.proc.returncode is None:
            self.proc.terminate()
            await self.proc.wait()


@pytest.mark.slow
async def test_ten_tags_at_100_hz_through_ptys(tmp_path):
    emu = EmulatorProcess(tmp_path / "run", "--tags", "10", "--rate", "100", "--trajectory", "walk",
                          "--no-bias", "--seed", "5")
    d = None
    try:
        await emu.start()
        d = Daemon(load_config(emu.info["config"], env={}), seed=5)
        await d.start()
        await wait_for(lambda: tracking(d, 10), TRACK_TIMEOUT_S, "10 tags joined and tracking")
        # fixes are counted where they are made; the stream (below) may by design skip
        # intermediate fixes for a client that reads too slowly
        before = {e: live.fixes for e, live in d.pipeline.tags.items()}
        errors: list[float] = []
        streamed = 0
        async with websockets.connect(d.url.replace("http", "ws") + "v1/stream", max_size=None) as ws:
            assert json.loads(await ws.recv())["type"] == "hello"
            loop = asyncio.get_running_loop()
            end = loop.time() + MEASURE_S
            while loop.time() < end:
                doc = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
                for m in doc if isinstance(doc, list) else [doc]:
                    if m["type"] != "location":
                        continue
                    assert 0.0 <= m["p_static"] <= 1.0
                    streamed += 1
                    p = emu.position(m["tag"], m["seq"])
                    if p is not None:
                        errors.append(float(np.hypot(m["pos"][0] - p[0], m["pos"][1] - p[1])))
        counts = {e: live.fixes - before.get(e, 0) for e, live in d.pipeline.tags.items()}
        async with httpx.AsyncClient(base_url=d.url) as c:
            tags = (await c.get("/v1/tags")).json()
            # every tag's filter reports its noise estimate: the emulator's noise is the declared one
            per_tag = (await c.get("/v1/status")).json()["pipeline"]["tags"]
            assert len(per_tag) == 10
            for view in per_tag.values():
                assert 0.8 < view["noise_scale"]["tdoa"] < 1.4 and 0.8 < view["noise_scale"]["pdoa"] < 1.4, view
                # a filter may be re-converging after a stall of a loaded host; never lost
                assert view["state"] in ("tracking", "converging") and 0.0 <= view["p_static"] <= 1.0
            assert all("noise_scale" in t["live"] for t in tags)
            # the superframe is full (10 x 100 Hz = 1000 slots/s): one more tag is refused
            r = await c.post("/v1/tags", json={"id": "70b3d5ffffff0001", "rate_hz": 1.0})
            assert r.status_code == 409 and r.json()["error"] == "capacity", r.text
            assert (await c.get("/v1/tags/70b3d5ffffff0001")).status_code == 404
    finally:
        if d is not None:
            await d.stop()
        await emu.stop()
    expected = MEASURE_S * 100.0
    assert len(counts) == 10
    # the window is timed on this process's clock: allow the one blink per tag its edges can cut
    assert sum(counts.values()) >= 0.99 * 10 * (expected - 1) and min(counts.values()) >= 0.97 * expected, counts
    # a client slower than the fix rate skips intermediate fixes by design; this one, sharing a
    # process with the daemon, still sees most of them, every one with its blink's truth
    assert streamed >= 0.5 * sum(counts.values()) and len(errors) >= 0.98 * streamed
    assert np.median(errors) <= 0.03, f"median error {np.median(errors) * 100:.1f} cm"
    slots = [(t["slot"]["slot"], t["slot"]["period_slots"]) for t in tags]
    assert all(p == 10 for _, p in slots) and len({s for s, _ in slots}) == 10
    assert len({t["slot"]["short_id"] for t in tags}) == 10


async def test_restart_keeps_tags_and_slots(tmp_path):
    emu = await start_emulator(tmp_path, n_tags=3, rate_hz=50.0, trajectory="static", seed=8)
    cfg = load_config(emu.config_path, env={})
    try:
        d = Daemon(cfg, seed=1)
        await d.start()
        try:
            await wait_for(lambda: tracking(d, 3), TRACK_TIMEOUT_S, "3 tags joined and tracking")
            async with httpx.AsyncClient(base_url=d.url) as c:
                r = await c.post("/v1/tags", json={"id": "70b3d5ffffff0002", "name": "spare", "rate_hz": 10})
                assert r.status_code == 201 and r.json()["slot"] is not None
                before = {t["id"]: (t["slot"], t["registered"]) for t in (await c.get("/v1/tags")).json()}
        finally:
            await d.stop()
        assert len(before) == 4
        d = Daemon(cfg, seed=1)  # same state dir; the tags never stopped blinking in their slots
        await d.start()
        try:
            async with httpx.AsyncClient(base_url=d.url) as c:
                after = {t["id"]: (t["slot"], t["registered"]) for t in (await c.get("/v1/tags")).json()}
            assert after == before
            joined = [e for e, (_, reg) in before.items() if not reg]
            await wait_for(lambda: all(e in d.pipeline.tags and d.pipeline.tags[e].fixes > 20 for e in joined),
                           10.0, "fixes from the restored tags")
            async with httpx.AsyncClient(base_url=d.url) as c:
                again = {t["id"]: t["slot"] for t in (await c.get("/v1/tags")).json()}
            assert again == {e: s for e, (s, _) in before.items()}, "tags were re-slotted after the restart"
            mac = d.status.report()["mac"]["counters"]
            assert mac["joins_accepted"] == 0 and mac["moves"] == 0, mac  # nobody had to join again
        finally:
            await d.stop()
    finally:
        await emu.stop()


async def test_registered_join_policy(tmp_path):
    emu = await start_emulator(tmp_path, n_tags=2, rate_hz=50.0, trajectory="static", seed=9)
    cfg = load_config(emu.config_path, env={})
    cfg = dataclasses.replace(cfg, mac=dataclasses.replace(cfg.mac, join="registered"))
    allowed, other = (f"{t.eui:016x}" for t in emu.room.tags)
    store = Store.open(cfg.server.state_dir)  # registered before the daemon starts
    store.add_tag(allowed, name="allowed", rate_hz=50.0)
    store.close()
    d = Daemon(cfg, seed=2)
    try:
        await d.start()
        await wait_for(lambda: allowed in d.pipeline.tags and d.pipeline.tags[allowed].fixes > 20, TRACK_TIMEOUT_S,
                       "the registered tag localized")
        await asyncio.sleep(2.5)  # at least one more join request of the other tag
        assert other not in d.pipeline.tags and other not in d.tags
        mac = d.status.report()["mac"]["counters"]
        assert mac["joins_rejected"] >= 1, mac
        assert d.status.report()["pipeline"]["unknown_tag_blinks"] > 0  # it blinks, unscheduled and unnamed
    finally:
        await d.stop()
        await emu.stop()


async def test_rate_change_reslots_and_delete_frees_the_slot(tmp_path):
    emu = await start_emulator(tmp_path, n_tags=2, rate_hz=50.0, trajectory="static", seed=10)
    d = Daemon(load_config(emu.config_path, env={}), seed=3)
    a, b = (f"{t.eui:016x}" for t in emu.room.tags)
    try:
        await d.start()
        await wait_for(lambda: tracking(d, 2), TRACK_TIMEOUT_S, "2 tags joined and tracking")
        async with httpx.AsyncClient(base_url=d.url) as c:
            r = await c.patch(f"/v1/tags/{a}", json={"rate_hz": 25})
            assert r.status_code == 200, r.text
            assert r.json()["slot"]["period_slots"] == 40 and r.json()["rate_hz"] == 25
            # the tag follows its new slot over the air: its fix rate halves
            await asyncio.sleep(2.0)
            n0 = d.pipeline.tags[a].fixes
            await asyncio.sleep(2.0)
            rate = (d.pipeline.tags[a].fixes - n0) / 2.0
            assert 20 <= rate <= 30, rate
            leaves = d.mac.status()["counters"]["leaves_sent"]
            assert (await c.delete(f"/v1/tags/{b}")).status_code == 204
            assert b not in d.mac.status()["tags"]  # its slots and short id are free at once
            assert d.mac.status()["counters"]["leaves_sent"] == leaves + 1  # and it was told to leave
            assert (await c.get(f"/v1/tags/{b}")).status_code == 404
    finally:
        await d.stop()
        await emu.stop()
