"""The daemon's receive path through real pseudo-terminals: reports on every MIN id 0..63, plain and
T-MIN transport (in order, reordered, duplicated, stale), mixed with frames that are no report. Every
report must be used exactly once, and every other frame counted by reason."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from server.daemon import Daemon
from tests.conftest import daemon_config
from tests.integration.test_ports import Device
from xrloc_core.constants import DW_TICK_S
from xrloc_core.geometry import paper_setup
from xrloc_core.sim.blinks import simulate_blinks
from xrloc_core.wire.dw1000 import CompactReport
from xrloc_core.wire.min import TRANSPORT_BIT, encode_frame

SETUP = paper_setup()
BLINKS = 128
"""Two laps of the 64 MIN ids, and of half the 8-bit transport sequence."""


def payloads(rng: np.random.Generator) -> list[list[bytes]]:
    """Compact reports of tag 7 (static), per blink and receiver."""
    toa, ph = simulate_blinks(SETUP, np.array([[1.3, 1.7]] * BLINKS), rng)
    out = []
    for k in range(BLINKS):
        row = []
        for i in range(6):
            stamp = int(round((toa[k, i] + 0.01 * k) / DW_TICK_S)) & ((1 << 40) - 1)
            iq = 2000.0 * np.exp(-1j * ph[k, i])
            row.append(CompactReport(7, k & 0xFF, 0, stamp, int(round(iq.real)), int(round(iq.imag))).encode())
        out.append(row)
    return out


def transport(app_id: int, seq: int, payload: bytes) -> bytes:
    return encode_frame(TRANSPORT_BIT | app_id, payload, seq=seq & 0xFF)


@pytest.fixture
async def daemon(pty_receivers, tmp_path):
    d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), seed=1)
    await d.start()
    yield d
    await d.stop()


async def test_every_report_of_any_id_and_framing_is_used_and_every_other_frame_counted(daemon, pty_receivers):
    devices = [Device(pty_receivers, i) for i in range(6)]
    try:
        for dev in devices:
            await _until(lambda dev=dev: dev.frames)  # each port's session has opened with its RESET
        assert all(dev.frames[0].is_reset for dev in devices)
        rep = payloads(np.random.default_rng(3))
        log = [[] for _ in range(6)]  # what each port was sent, as written
        for k in range(BLINKS):
            p = [rep[k][i] for i in range(6)]
            log[0].append(encode_frame(k % 64, p[0]))                        # plain, ids 0..63
            log[1].append(transport(63 - k % 64, k, p[1]))                   # transport, ids 63..0
            if k % 2 == 0:                                                    # transport, pairs swapped
                log[2].append(b"")                                            # (both go out with the odd one)
            else:
                pair = transport(5, k, p[2]) + transport(5, k - 1, rep[k - 1][2])
                if k % 8 == 1:
                    pair += transport(5, k, p[2])                             # and now and then resent
                log[2].append(pair)
            junk = b""
            if k % 3 == 0:
                junk += encode_frame(k % 64, bytes([0x07]) + b"log line")       # a command reply
            if k % 5 == 0:
                junk += encode_frame((k + 1) % 64, b"")                         # empty
            if k % 7 == 0:
                junk += encode_frame(k % 64, bytes(5))                          # type 0, 5 B
            log[3].append(junk + encode_frame(k % 64, p[3]))
            log[4].append(transport(42, k, p[4]))                             # ID/control 0xAA
            log[5].append(transport(k % 64, k // 2, p[5]) if k % 2 else encode_frame(k % 64, p[5]))  # both
        stale = [transport(42, 200 + j, rep[0][4]) for j in range(3)]        # far outside the window
        for k in range(BLINKS):
            for i in range(6):
                if log[i][k]:
                    pty_receivers.write(i, log[i][k])
            if k == 50:
                pty_receivers.write(4, b"".join(stale))
            await asyncio.sleep(0.005)
        pipe = daemon.pipeline
        await _until(lambda: pipe.assembler.stats.emitted >= BLINKS, timeout_s=10.0)
        await asyncio.sleep(0.1)
        st = daemon.status.report()
        # every report used once: each receiver's count, and every blink assembled complete
        assert [r["reports"]["compact"] for r in st["receivers"]] == [BLINKS] * 6
        assert st["pipeline"]["reports_total"] == [BLINKS] * 6
        asm = pipe.assembler.stats
        assert asm.complete == BLINKS and asm.duplicates == 0 and asm.late == 0
        # every other frame counted by reason, on its port
        ign = [r["ignored"]["by_reason"] for r in st["receivers"]]
        resent = sum(1 for k in range(BLINKS) if k % 8 == 1)
        assert ign == [{}, {}, {"duplicate": resent},
                       {"not_report": math.ceil(BLINKS / 3), "empty": math.ceil(BLINKS / 5),
                        "bad_length": math.ceil(BLINKS / 7)},
                       {"out_of_window": 3}, {}]
        assert st["ignored_frames"]["total"] == sum(sum(d.values()) for d in ign)
        assert st["receivers"][2]["transport"]["stashed"] == BLINKS // 2
        assert st["receivers"][2]["transport"]["nacks_sent"] >= BLINKS // 2
        by_id = st["receivers"][3]["ignored"]["by_id"]
        assert by_id["not_report:0"] == sum(1 for k in range(0, BLINKS, 3) if k % 64 == 0)
        assert all(r["decoder"]["crc_errors"] == 0 for r in st["receivers"])
        # the transport ports were ACKed up to the last frame (the delayed ACK comes within 3 ms)
        for i in (1, 2, 4):
            await _until(lambda i=i: devices[i].frames[-1].is_ack and devices[i].frames[-1].seq == BLINKS)
        # the plain-only ports got their RESET and nothing that acknowledges a frame: at most the
        # keep-alive ACK of "nothing received" (seq 0) that a silent peer gets every 0.5 s until it
        # shows it speaks plain MIN (a slow host may take that long between the RESET and our first
        # frame), and none once the plain frames came
        for i in (0, 3):
            rest = devices[i].frames[1:]
            assert all(f.is_ack and f.seq == 0 for f in rest) and len(rest) <= 4, (i, rest)
        text = daemon.status.metrics().decode()
        assert 'xrloc_port_ignored_frames_total{port="rx3",reason="empty"} %d.0' % math.ceil(BLINKS / 5) in text
        assert 'xrloc_port_reports_total{kind="compact",port="rx4"} %d.0' % BLINKS in text
    finally:
        for dev in devices:
            dev.close()


async def _until(pred, timeout_s: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not pred():
        if loop.time() > end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)
