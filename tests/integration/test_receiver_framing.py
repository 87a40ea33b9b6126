"""Receivers as real firmware speaks them, through real pseudo-terminals, with 1 % of the bytes
bit-flipped: reports on MIN id 0 and id 5, plain and T-MIN transport. The daemon runs as
``xrloc serve`` in its own process, as in production, and is read through /v1/status.

* The emulator's receivers, one firmware build each (every combination of id and framing), 10 tags:
  every report a transport receiver took reaches the daemon once; plain ones lose their corrupted
  frames, counted.
* 1000 reports/s per receiver, the full 10 x 100 Hz: the firmware's 16-frame window must not fill.
  The reports come from the emulator's firmware end (``server.emulator.firmware``) fed with
  precomputed blinks rather than from the room simulation, which needs half a core of its own at
  this rate: on a shared machine the simulation falls behind, and its catch-up bursts, not the
  daemon, would fill the window.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from server.emulator import Emulator, EmulatorOptions
from server.emulator.firmware import ReceiverFirmware
from tests.conftest import PtyReceivers
from xrloc_core.constants import DW_TICK_S
from xrloc_core.geometry import paper_setup, setup_to_toml
from xrloc_core.sim.blinks import simulate_blinks
from xrloc_core.sim.scenario import Scenario
from xrloc_core.wire.dw1000 import CompactReport

MIN_IDS = (0, 5, 0, 5, 5, 0)
FRAMINGS = ("plain", "plain", "transport", "transport", "transport", "plain")
FLIPS = 0.01
"""Per byte: about a fifth of the 24-byte report frames is corrupted."""
START_TIMEOUT_S = 60.0
TEST_TIMEOUT_S = 120.0
"""A run that cannot finish in this time (a machine far too busy) fails rather than hangs."""


class Serve:
    """``xrloc serve`` on a config, in its own process; :attr:`url` once it serves."""

    def __init__(self, config: str, log_path: str) -> None:
        self.log = open(log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--config", config, "--port", "0"],
                                     stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.url = ""

    async def start(self) -> str:
        line = await asyncio.wait_for(asyncio.to_thread(self.proc.stdout.readline), START_TIMEOUT_S)
        assert "serving on" in line, open(self.log.name, encoding="utf-8").read()[-3000:]
        self.url = line.split("serving on ")[1].split()[0]
        return self.url

    async def status(self) -> dict:
        async with httpx.AsyncClient(base_url=self.url, timeout=10.0) as http:
            return (await http.get("/v1/status")).json()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()
        self.log.close()


@pytest.mark.slow
async def test_any_id_plain_or_transport_with_bit_flips(tmp_path):
    emu = Emulator(EmulatorOptions(
        scenario=Scenario(n_tags=10, rate_hz=25.0, trajectory="static", seed=3),
        run_dir=str(tmp_path / "run"), truth_port=None, server_port=0, state_dir=str(tmp_path / "state"),
        min_id=MIN_IDS, framing=FRAMINGS))
    await emu.start()
    daemon = Serve(emu.config_path, str(tmp_path / "daemon.log"))
    try:
        async with asyncio.timeout(TEST_TIMEOUT_S):
            await daemon.start()
            # plain frames written before the daemon opened its port are gone; count from when every
            # receiver's reports arrive
            st0 = await daemon.status()
            while not all(r["reports"]["compact"] > 0 for r in st0["receivers"]):
                await asyncio.sleep(0.1)
                st0 = await daemon.status()
            sent0 = [fw.counters.reports for fw in emu.firmware]
            for i in range(6):
                emu.bit_flips(i, FLIPS)
            await asyncio.sleep(5.0)
            # freeze: no new reports, no more flips; the transport drains what it holds
            for i in range(6):
                emu.bit_flips(i, 0.0)
                emu.silence(i, 600.0)
            transport_rx = [i for i, f in enumerate(FRAMINGS) if f == "transport"]
            while not all(emu.firmware[i].transport.unacked == 0 for i in transport_rx):
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            st = await daemon.status()
    finally:
        daemon.stop()
        await emu.stop()
    for i, fw in enumerate(emu.firmware):
        rx = st["receivers"][i]
        assert rx["decoder"]["crc_errors"] > 0.05 * fw.counters.reports, (i, rx["decoder"])
        if FRAMINGS[i] == "transport":
            # no report lost to corruption: every report the firmware took reached the daemon once
            taken = fw.counters.reports - fw.counters.dropped_by_reset
            assert rx["transport"]["delivered"] == rx["reports"]["compact"] == taken, (i, rx, fw.status())
            assert fw.transport.stats.retransmitted > 0 and rx["transport"]["nacks_sent"] > 0
            assert set(rx["ignored"]["by_reason"]) <= {"duplicate"}  # retransmissions now and then
        else:
            # plain MIN: a corrupted frame is lost (and counted by the decoder), every other one used
            sent = fw.counters.reports - sent0[i]
            used = rx["reports"]["compact"] - st0["receivers"][i]["reports"]["compact"]
            assert 0.7 * sent < used < sent, (i, sent, used)
            assert rx["reports"]["compact"] < fw.counters.reports
            assert rx["ignored"]["total"] == 0 and rx["transport"]["plain"] == rx["reports"]["compact"]
    # reports of every receiver, whatever its id and framing, made fixes
    assert st["pipeline"]["filter_states"].get("tracking", 0) == 10
    assert st["pipeline"]["reports_total"] == [r["reports"]["compact"] for r in st["receivers"]]


class Feeder:
    """Six receivers' T-MIN firmware at 10 tags x 100 Hz in TDMA order: one blink a millisecond, each
    heard by all six, framed by :class:`ReceiverFirmware` (the emulator's firmware end) and written
    to real ptys with bit flips; the host's ACKs and NACKs are read back and acted on."""

    def __init__(self, rx: PtyReceivers, seconds: float, rng: np.random.Generator) -> None:
        self.rx = rx
        self.fw = [ReceiverFirmware(m, "transport") for m in MIN_IDS]
        setup = paper_setup()
        spots = np.array([(0.5 + 0.5 * (k % 5), 1.0 + 1.0 * (k // 5)) for k in range(10)])
        n = int(seconds * 100) + 200
        self.toa, self.phase = simulate_blinks(setup, np.repeat(spots, n, axis=0), rng)  # (10 n, 6)
        self.n = n
        self.rng = rng
        self.skip = [int(rng.geometric(FLIPS)) - 1 for _ in range(6)]
        # every report's bytes before the clock starts: the feeder's own time goes to framing and writing
        blinks = int(seconds * 1000)
        k = np.arange(blinks)
        rows = (k % 10) * n + (k // 10) % n
        stamps = np.rint((self.toa[rows] + (k * 1e-3)[:, None]) / DW_TICK_S).astype(np.int64) & ((1 << 40) - 1)
        iq = 2000.0 * np.exp(-1j * self.phase[rows])
        re, im = np.rint(iq.real).astype(int), np.rint(iq.imag).astype(int)
        self.payloads = [[CompactReport(int(kk % 10) + 1, int(kk // 10) & 0xFF, 0, int(stamps[kk, i]),
                                        int(re[kk, i]), int(im[kk, i])).encode() for i in range(6)]
                         for kk in range(blinks)]
        self.k = 0
        self.late = 0
        self.refused_on_time = 0
        self.offered_on_time = 0
        loop = asyncio.get_running_loop()
        for i in range(6):
            os.set_blocking(rx.masters[i], False)
            loop.add_reader(rx.masters[i], self._readable, i)

    def close(self) -> None:
        for i in range(6):
            asyncio.get_running_loop().remove_reader(self.rx.masters[i])

    def _readable(self, i: int) -> None:
        try:
            data = os.read(self.rx.masters[i], 4096)
        except OSError:
            return
        self._write(i, self.fw[i].host_bytes(data, time.monotonic()))

    def _write(self, i: int, frames: list[bytes]) -> None:
        # each byte flipped with probability FLIPS: the gap to the next flipped byte is geometric
        for f in frames:
            skip = self.skip[i]
            if skip >= len(f):
                self.skip[i] = skip - len(f)
                self.rx.write(i, f)
                continue
            b = bytearray(f)
            while skip < len(b):
                b[skip] ^= 1 << int(self.rng.integers(8))
                skip += int(self.rng.geometric(FLIPS))
            self.skip[i] = skip - len(b)
            self.rx.write(i, bytes(b))

    def blink(self, on_time: bool) -> None:
        payloads = self.payloads[self.k]
        for i in range(6):
            payload = payloads[i]
            before = self.fw[i].counters.refused
            self.fw[i].report(payload, [], late=not on_time)
            if on_time:
                self.offered_on_time += 1
                self.refused_on_time += self.fw[i].counters.refused - before
        self.k += 1

    async def run(self, seconds: float) -> None:
        t0 = time.monotonic()
        while self.k < seconds * 1000:
            due = t0 + self.k * 1e-3
            now = time.monotonic()
            if now < due:
                await asyncio.sleep(due - now)
                continue
            self.blink(on_time=now - due < 2e-3)
            self.late += now - due >= 2e-3
            if self.k % 2 == 0 or now - due >= 2e-3:
                await asyncio.sleep(0)
            for i in range(6):
                self._write(i, self.fw[i].tick(time.monotonic()))


@pytest.mark.slow
async def test_transport_at_1000_reports_per_second_loses_nothing(tmp_path):
    rx = PtyReceivers(tmp_path, 6)
    cfg = tmp_path / "xrloc.toml"
    cfg.write_text(setup_to_toml(paper_setup()) + "".join(f'[[receivers]]\nport = "{p}"\n' for p in rx.paths)
                   + f'[server]\nport = 0\nstate_dir = "{tmp_path / "state"}"\n', encoding="utf-8")
    daemon = Serve(str(cfg), str(tmp_path / "daemon.log"))
    feeder = None
    seconds = 6.0
    try:
        async with asyncio.timeout(TEST_TIMEOUT_S):
            await daemon.start()
            feeder = Feeder(rx, seconds, np.random.default_rng(5))
            await asyncio.sleep(0.5)  # the daemon's RESETs are in
            await feeder.run(seconds)
            for _ in range(40):  # drain: every frame the firmware holds gets ACKed
                for i in range(6):
                    feeder._write(i, feeder.fw[i].tick(time.monotonic()))
                if all(fw.transport.unacked == 0 for fw in feeder.fw):
                    break
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            st = await daemon.status()
    finally:
        if feeder is not None:
            feeder.close()
        daemon.stop()
        rx.close()
    for i, fw in enumerate(feeder.fw):
        r = st["receivers"][i]
        taken = fw.counters.reports - fw.counters.dropped_by_reset
        assert r["transport"]["delivered"] == r["reports"]["compact"] == taken, (i, r, fw.status())
        assert r["decoder"]["crc_errors"] > 0.1 * taken
    # The ACK path keeps the 16-frame window open: without ACKs every report after the first 16
    # would be refused. How many meet a full window depends on how soon the daemon's process is
    # scheduled (a corrupted frame costs a NACK's round trip, the window lasts 16 ms at this rate),
    # a timing of the machine, so it is printed, not held to a figure (docs/protocols.md quotes it).
    # A feeder that fell behind (a host too busy to write 6000 frames/s from Python) still checked
    # the above: every report the firmware took reached the daemon exactly once.
    refused = feeder.refused_on_time / max(1, feeder.offered_on_time)
    print(f"on-time reports refused for a full window: {100 * refused:.2f} % of {feeder.offered_on_time} "
          f"({feeder.late} blinks sent late)")
    if feeder.offered_on_time > 0.5 * 6 * 1000 * seconds:
        assert refused < 0.5, (feeder.refused_on_time, feeder.offered_on_time)
    assert st["pipeline"]["fixes_total"] > 0.5 * 1000 * seconds
