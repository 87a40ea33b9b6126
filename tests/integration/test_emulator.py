"""The emulator through real pseudo-terminals, read with pyserial-asyncio as the daemon reads them.

Reports are decoded with the wire codecs, assembled into measurements and localized with the
particle filter; the gateway is driven with the LoRa host protocol. Runs are a few seconds long.
"""

import asyncio
import json
import os

import numpy as np
import pytest
import serial_asyncio

from server.config import load_config
from server.emulator import Emulator, EmulatorOptions
from server.emulator.cli import parse_fault
from xrloc_core.constants import DW_STAMP_WRAP_S
from xrloc_core.filter import TagFilter
from xrloc_core.geometry import load_setup
from xrloc_core.sim.scenario import Scenario
from xrloc_core.wire import gateway as gw
from xrloc_core.wire import mac as wire_mac
from xrloc_core.wire.airtime import lora_airtime_s
from xrloc_core.wire.assembler import BlinkAssembler
from xrloc_core.wire.dw1000 import decode_report
from xrloc_core.wire.min import MinDecoder, encode_frame


class Receivers:
    """Reads the six receiver devices, decodes and assembles their reports."""

    def __init__(self, links, assembler):
        self.links = links
        self.asm = assembler
        self.decoders = [MinDecoder() for _ in links]
        self.measurements = []
        self.reports = [[] for _ in links]
        self.tasks = []
        self.writers = []

    async def start(self):
        for i, link in enumerate(self.links):
            r, w = await serial_asyncio.open_serial_connection(url=link, baudrate=921600)
            self.writers.append(w)
            self.tasks.append(asyncio.create_task(self._read(i, r), name=f"test-rx{i}"))

    async def _read(self, i, reader):
        loop = asyncio.get_running_loop()
        while True:
            data = await reader.read(4096)
            if not data:
                return
            for f in self.decoders[i].feed(data):
                rep = decode_report(f.payload)
                self.reports[i].append(rep)
                self.measurements += self.asm.add(i, rep, loop.time())

    async def stop(self):
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        for w in self.writers:
            w.close()
        self.measurements += self.asm.flush(asyncio.get_running_loop().time())


async def _localize(scenario, seconds, reports="compact"):
    async with Emulator(EmulatorOptions(scenario, truth_port=None, reports=reports)) as emu:
        setup = load_setup(emu.config_path)  # the generated daemon config carries the geometry
        truths = []
        emu.truth.add_callback(truths.append)
        # The readers share this loop with the emulator: on a loaded machine the six ports are read
        # milliseconds apart, so the assembly waits longer than the daemon's 5 ms.
        rx = Receivers(emu.receiver_links, BlinkAssembler(setup.array.n, timeout_s=0.1))
        await rx.start()
        await asyncio.sleep(seconds)
        await rx.stop()
        status = emu.status()
        bias = emu.room.bias
    return setup, rx, truths, status, bias


@pytest.mark.parametrize("start,biased,reports", [(0.0, False, "compact"), (DW_STAMP_WRAP_S - 1.0, True, "full")])
async def test_reports_decode_assemble_and_localize_to_a_few_cm(start, biased, reports):
    sc = Scenario(n_tags=1, rate_hz=100.0, trajectory="static", mac=False, bias=biased, seed=3,
                  rx_clock_start_s=start)
    setup, rx, truths, status, bias = await _localize(sc, 2.5, reports)
    assert status["emulator"]["reports_dropped"] == 0
    n_blinks = len(truths)
    assert n_blinks > 150
    # Every blink heard by all six receivers comes out as one complete measurement (but for the last
    # few, whose reports were still on their way when reading stopped).
    complete = [m for m in rx.measurements if m.n_toa == 6]
    assert len(complete) >= n_blinks - 3
    stamps = np.array([r.rx_stamp for r in rx.reports[0]])
    if start > 0:
        assert np.any(np.diff(stamps) < 0)  # the 40-bit counter wrapped during the run
    # The assembler's unwrapped times stay monotone, on the tag's 10 ms grid: the wrap changes nothing.
    gaps = np.diff([m.t for m in complete]) / 0.01
    assert np.all(np.round(gaps) >= 1), gaps.min()
    assert np.all(np.abs(gaps - np.round(gaps)) < 0.01), gaps
    if reports == "full":
        # Diagnostics decode to the simulated levels: line of sight, a plausible level at ~1.6 m.
        assert all(r.los() == "los" for r in rx.reports[0])
        assert all(-90 < r.rx_power_dbm() < -70 for r in rx.reports[0])
    # With biases on, the filter gets the true ones, as after a perfect calibration.
    f = TagFilter(setup, bias=bias, seed=1)
    fixes = [fx for fx in (f.update(m) for m in complete) if fx is not None]
    truth = truths[0].position[:2]
    err = np.array([np.hypot(fx.x - truth[0], fx.y - truth[1]) for fx in fixes[-100:]])
    assert np.median(err) < 0.03
    assert np.percentile(err, 90) < 0.06


async def test_gateway_drives_the_mac_over_the_host_protocol():
    sc = Scenario(n_tags=2, rate_hz=50.0, trajectory="static", mac=True, seed=5)
    async with Emulator(EmulatorOptions(sc, truth_port=None)) as emu:
        emu.sim.tags[0].join_interval_s = emu.sim.tags[1].join_interval_s = 0.3
        r, w = await serial_asyncio.open_serial_connection(url=emu.gateway_link, baudrate=115200)
        dec = MinDecoder()
        inbox: asyncio.Queue = asyncio.Queue()

        async def read():
            while True:
                for f in dec.feed(await r.read(1024)):
                    await inbox.put(gw.decode_frame(f))

        reader = asyncio.create_task(read(), name="test-gateway")
        truths = []
        emu.truth.add_callback(truths.append)
        try:
            async def expect(kind, timeout=3.0):
                while True:
                    msg = await asyncio.wait_for(inbox.get(), timeout)
                    if isinstance(msg, kind):
                        return msg

            w.write(gw.TimeQuery(1).frame())
            t0 = (await expect(gw.TimeReply)).t_us
            join = await expect(gw.RxPacket)
            req = wire_mac.decode_mac(join.packet)
            assert isinstance(req, wire_mac.JoinRequest) and req.rate_hz == 50.0
            assert join.t_us >= t0 and -60 < join.rssi_dbm < 0
            eui = req.eui
            assign = wire_mac.SlotAssignment(eui, 77, 3, 20, 0).encode()
            w.write(gw.TxNow(2, assign).frame())
            res = await expect(gw.TxResult)
            assert res.req == 2 and res.status == gw.TxStatus.SENT
            now = (await (w.write(gw.TimeQuery(3).frame()) or expect(gw.TimeReply))).t_us
            wanted = (now + 100_000, now + 400_000)
            for k, at in enumerate(wanted):
                sync = wire_mac.TimeSync(at, at // 1_000_000).encode()
                w.write(gw.TxAt(10 + k, at, sync).frame())
            # A transmission in the past is refused, not silently moved.
            w.write(gw.TxAt(20, max(0, now - 2_000_000), wire_mac.TimeSync(0, 0).encode()).frame())
            late = await expect(gw.TxResult)
            assert late.req == 20 and late.status == gw.TxStatus.TOO_LATE
            # Timed transmissions start when the gateway clock reads the asked time (us rounding) and
            # are answered in that order.
            for k, at in enumerate(wanted):
                res = await expect(gw.TxResult)
                assert res.req == 10 + k and res.status == gw.TxStatus.SENT
                assert abs(res.t_us - at) <= 1
            # Synchronised, the tag blinks in its slot: wait for 25 such blinks (half a second at 50 Hz).
            for _ in range(300):
                slotted = [b for b in truths if b.eui == eui and b.slot is not None]
                if len(slotted) >= 25:
                    break
                await asyncio.sleep(0.01)
            assert len(slotted) >= 25 and all(b.address == 77 for b in slotted)
            assert all((b.slot - 3) % 20 == 0 for b in slotted)
            mine = [b for b in truths if b.eui == eui]
            first_slotted = next(i for i, b in enumerate(mine) if b.slot is not None)
            assert all(b.slot is not None for b in mine[first_slotted:])  # never back to unscheduled
            # Join requests keep coming from the other tag only.
            assert any(b.slot is None for b in truths if b.eui != eui)
            # New modem settings change the air time of everything sent from then on.
            w.write(gw.SetRadio(40, gw.RadioSettings(sf=9)).frame())
            ack = await expect(gw.RadioAck)
            assert ack.req == 40 and ack.status == 0
            assert emu.sim.lora_airtime(20) == pytest.approx(lora_airtime_s(20, sf=9))
            # Bad host input is answered and counted, never fatal: an unknown message, a packet that
            # is no MAC message (it still goes on air).
            w.write(encode_frame(0x3E, b"junk"))
            err = await expect(gw.GatewayError)
            assert err.code == gw.ErrorCode.BAD_LENGTH
            w.write(gw.TxNow(41, b"not a mac packet").frame())
            assert (await expect(gw.TxResult)).status == gw.TxStatus.SENT
            assert emu.status()["emulator"]["host_bad_packets"] == 1
            # A muted gateway answers nothing.
            emu.mute_gateway(0.5)
            w.write(gw.TimeQuery(30).frame())
            with pytest.raises(asyncio.TimeoutError):
                await expect(gw.TimeReply, timeout=0.3)
        finally:
            reader.cancel()
            await asyncio.gather(reader, return_exceptions=True)
            w.close()


async def test_a_receiver_vanishes_and_returns_behind_its_link_and_bit_flips_are_skipped():
    sc = Scenario(n_tags=1, rate_hz=100.0, trajectory="static", mac=False, seed=2)
    async with Emulator(EmulatorOptions(sc, truth_port=None)) as emu:
        link = emu.receiver_links[2]
        r, w = await serial_asyncio.open_serial_connection(url=link, baudrate=921600)
        got = await asyncio.wait_for(r.read(64), 1.0)
        assert got
        emu.vanish(2, 0.3)
        assert not os.path.lexists(link)
        with pytest.raises(Exception):  # the device is gone: EOF/EIO on read, as with a USB unplug
            while True:
                if not await asyncio.wait_for(r.read(4096), 1.0):
                    raise EOFError
        w.close()
        await asyncio.sleep(0.5)
        assert os.path.realpath(link).startswith("/dev/pts/")  # a fresh terminal behind the same name
        emu.bit_flips(2, 0.01)
        r, w = await serial_asyncio.open_serial_connection(url=link, baudrate=921600)
        dec = MinDecoder()
        frames = []
        end = asyncio.get_running_loop().time() + 1.5
        while asyncio.get_running_loop().time() < end:
            try:
                frames += dec.feed(await asyncio.wait_for(r.read(4096), 0.5))
            except asyncio.TimeoutError:
                break
        w.close()
        assert len(frames) > 50
        assert dec.stats.crc_errors > 0  # corrupted frames are counted and skipped by the decoder
        for f in frames:
            decode_report(f.payload)
        assert emu.status()["ports"]["rx2"]["reopened"] == 1


async def test_line_noise_between_frames_is_skipped_by_the_decoder():
    sc = Scenario(n_tags=1, rate_hz=100.0, trajectory="static", mac=False, seed=6)
    async with Emulator(EmulatorOptions(sc, truth_port=None)) as emu:
        emu.line_noise(0, 5000.0)
        r, w = await serial_asyncio.open_serial_connection(url=emu.receiver_links[0], baudrate=921600)
        dec = MinDecoder()
        frames = []
        loop = asyncio.get_running_loop()
        end = loop.time() + 1.0
        while loop.time() < end:
            frames += dec.feed(await asyncio.wait_for(r.read(4096), 0.5))
        w.close()
    reports = [decode_report(f.payload) for f in frames if len(f.payload) == 13]
    assert len(reports) > 60
    assert dec.stats.bytes_skipped > 1000  # the noise was there, and dropped
    seqs = np.array([r.seq for r in reports])
    assert np.all((np.diff(seqs) % 256) <= 2)  # noise costs at most a frame it happened to hit


async def test_truth_is_served_as_json_lines_over_tcp(tmp_path):
    sc = Scenario(n_tags=2, rate_hz=20.0, trajectory="walk", mac=False, seed=4)
    async with Emulator(EmulatorOptions(sc, run_dir=str(tmp_path))) as emu:
        cfg = load_config(emu.config_path, env={})  # the daemon accepts the generated config
        assert [p.port for p in cfg.receivers] == emu.receiver_links and cfg.gateway is None
        meta = json.loads((tmp_path / "emulator.json").read_text(encoding="utf-8"))
        assert meta["truth_port"] == emu.truth_port and len(meta["receiver_links"]) == 6
        reader, writer = await asyncio.open_connection("127.0.0.1", emu.truth_port)
        lines = [json.loads(await asyncio.wait_for(reader.readline(), 2.0)) for _ in range(10)]
        writer.close()
        await writer.wait_closed()
    assert {doc["tag"] for doc in lines} == {"t1", "t2"}
    for doc in lines:
        assert 0.0 <= doc["x"] <= 3.0 and 0.0 <= doc["y"] <= 3.0
        assert len(doc["received"]) == 6 and doc["slot"] is None
    assert not os.path.lexists(tmp_path / "rx0")  # links go with the emulator


async def test_run_dir_files_are_never_replaced_by_links_and_the_config_follows_a_symlink(tmp_path):
    from xrloc_core.errors import XrlocError

    sc = Scenario(n_tags=1, rate_hz=20.0, trajectory="static", mac=False, seed=4)
    (tmp_path / "rx3").write_text("someone's notes\n", encoding="utf-8")
    with pytest.raises(XrlocError, match="rx3 exists and is not a symlink"):
        await Emulator(EmulatorOptions(sc, run_dir=str(tmp_path), truth_port=None)).start()
    assert (tmp_path / "rx3").read_text(encoding="utf-8") == "someone's notes\n"
    assert sorted(os.listdir(tmp_path)) == ["rx3"]  # the links it had made are gone again
    (tmp_path / "rx3").unlink()
    (tmp_path / "configs").mkdir()
    (tmp_path / "xrloc.toml").symlink_to(tmp_path / "configs" / "emulated.toml")
    async with Emulator(EmulatorOptions(sc, run_dir=str(tmp_path), truth_port=None)) as emu:
        assert (tmp_path / "xrloc.toml").is_symlink()
        cfg = load_config(emu.config_path, env={})
        assert [p.port for p in cfg.receivers] == emu.receiver_links


def test_fault_specs_parse_and_refuse_nonsense():
    f = parse_fault("vanish:2@5+3")
    assert (f.kind, f.rx, f.start_s, f.duration_s) == ("vanish", 2, 5.0, 3.0)
    assert parse_fault("noise:0@1=2000").value == 2000.0
    assert parse_fault("gateway@10+5").rx is None
    for bad in ("vanish@5", "gateway:1@2+1", "noise:0@1", "silence:1@2", "melt:1@2+1"):
        with pytest.raises(ValueError):
            parse_fault(bad)
