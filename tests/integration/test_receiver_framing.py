"""Receivers as real firmware speaks them, through real pseudo-terminals: reports on MIN id 0 and id 5,
plain and T-MIN transport, with 1 % of the bytes bit-flipped, 10 tags x 100 Hz (1000 reports/s per
receiver). The emulator plays the firmware in this process; the daemon runs as ``xrloc serve`` in
its own, as in production, and is read through /v1/status."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys

import httpx
import pytest

from server.emulator import Emulator, EmulatorOptions
from xrloc_core.sim.scenario import Scenario

# one firmware build per receiver: every combination of id and framing at once
MIN_IDS = (0, 5, 0, 5, 5, 0)
FRAMINGS = ("plain", "plain", "transport", "transport", "transport", "plain")
FLIPS = 0.01
"""Per byte: about a fifth of the 24-byte report frames is corrupted."""
MEASURE_S = 6.0
START_TIMEOUT_S = 60.0


async def _status(http: httpx.AsyncClient) -> dict:
    return (await http.get("/v1/status")).json()


@pytest.mark.slow
async def test_any_id_plain_or_transport_with_bit_flips(tmp_path):
    emu = Emulator(EmulatorOptions(
        scenario=Scenario(n_tags=10, rate_hz=100.0, trajectory="static", seed=3),
        run_dir=str(tmp_path / "run"), truth_port=None, server_port=0, state_dir=str(tmp_path / "state"),
        min_id=MIN_IDS, framing=FRAMINGS))
    await emu.start()
    log = open(tmp_path / "daemon.log", "w", encoding="utf-8")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--config", emu.config_path,
                             "--port", "0"], stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), START_TIMEOUT_S)
        assert "serving on" in line, open(tmp_path / "daemon.log", encoding="utf-8").read()[-3000:]
        url = line.split("serving on ")[1].split()[0]
        transport_rx = [i for i, f in enumerate(FRAMINGS) if f == "transport"]
        plain_rx = [i for i, f in enumerate(FRAMINGS) if f == "plain"]
        async with httpx.AsyncClient(base_url=url, timeout=5.0) as http:
            for i in range(6):
                emu.bit_flips(i, FLIPS)
            await asyncio.sleep(2.0)  # the daemon's RESETs are in, the tags have joined
            before = [dict(fw.counters.__dict__) for fw in emu.firmware]
            await asyncio.sleep(MEASURE_S)
            after = [dict(fw.counters.__dict__) for fw in emu.firmware]
            # freeze: no new reports, no more flips; the transport drains what it holds
            for i in range(6):
                emu.bit_flips(i, 0.0)
                emu.silence(i, 60.0)
            for _ in range(100):
                if all(emu.firmware[i].transport.unacked == 0 for i in transport_rx):
                    break
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            st = await _status(http)
        for i in transport_rx:
            fw = emu.firmware[i]
            rx = st["receivers"][i]
            assert fw.transport.unacked == 0 and fw.transport.queued == 0
            # no report lost to corruption: every report the firmware took reached the daemon once
            taken = fw.counters.reports - fw.counters.dropped_by_reset
            assert rx["transport"]["delivered"] == rx["reports"]["compact"] == taken, (i, rx, fw.status())
            assert rx["decoder"]["crc_errors"] > 0.1 * taken * (MEASURE_S / (MEASURE_S + 3))
            # and less than 1 % refused because the window was full, at 1000 reports/s. Reports the
            # emulator produced late (its loop had stalled: it catches up in a burst the window cannot
            # take, which the firmware it plays never has to) are left out; the on-time reports that
            # find the window still full after such a burst are counted against the host all the same.
            d = {k: after[i][k] - before[i][k] for k in after[i]}
            offered = d["reports"] + d["refused"] - d["late"]
            refused = d["refused"] - d["refused_late"]
            assert offered > 0.3 * 1000 * MEASURE_S, ("the emulator fell behind for most of the run", d)
            assert refused < 0.01 * offered, (i, d)
            # retransmissions show up as duplicates now and then: counted by reason, nothing else
            assert set(rx["ignored"]["by_reason"]) <= {"duplicate"}
        for i in plain_rx:
            fw = emu.firmware[i]
            rx = st["receivers"][i]
            # plain MIN: a corrupted frame is lost (and counted), every other one is used
            assert 0.7 * fw.counters.reports < rx["reports"]["compact"] < fw.counters.reports
            assert rx["decoder"]["crc_errors"] > 0 and rx["ignored"]["total"] == 0
            assert rx["transport"]["plain"] == rx["reports"]["compact"]
        # reports of every receiver, whatever its id and framing, made fixes
        assert st["pipeline"]["fixes_total"] > 5000
        assert st["pipeline"]["reports_total"][3] == st["receivers"][3]["reports"]["compact"]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
        await emu.stop()
