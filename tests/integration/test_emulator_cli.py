"""``xrloc emulate`` as a separate process: paths on stdout, devices that work, a clean SIGTERM."""

import asyncio
import json
import os
import re
import signal
import sys

import pytest
import serial_asyncio

from xrloc_core.wire.dw1000 import decode_report
from xrloc_core.wire.min import MinDecoder


async def test_emulate_prints_devices_serves_reports_and_stops_on_sigterm(tmp_path):
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "server.cli", "emulate", "--tags", "2", "--rate", "50", "--trajectory", "static",
        "--no-mac", "--dir", str(tmp_path), "--fault", "silence:1@0+30",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        lines = [(await asyncio.wait_for(proc.stdout.readline(), 20.0)).decode() for _ in range(11)]
        devices = [re.match(r"receiver (\d): (\S+)\s+->\s+(\S+)", ln) for ln in lines[:6]]
        assert all(devices) and [d[3] for d in devices] == [str(tmp_path / f"rx{i}") for i in range(6)]
        assert lines[7].split()[1] == str(tmp_path / "xrloc.toml")
        port = int(re.search(r"tcp://127.0.0.1:(\d+)", lines[8])[1])
        # The closing hint names the config the emulator wrote, once its devices are up.
        assert lines[9] == "\n" and lines[10] == f"xrloc serve --config {tmp_path / 'xrloc.toml'}\n"
        assert (tmp_path / "xrloc.toml").is_file()
        meta = json.loads((tmp_path / "emulator.json").read_text(encoding="utf-8"))
        assert meta["truth_port"] == port and meta["pid"] == proc.pid

        counts = []
        for i in (0, 1):  # receiver 1 is silenced by the fault
            r, w = await serial_asyncio.open_serial_connection(url=devices[i][2], baudrate=921600)
            dec = MinDecoder()
            frames = []
            loop = asyncio.get_running_loop()
            end = loop.time() + 0.8
            while loop.time() < end:
                try:
                    frames += dec.feed(await asyncio.wait_for(r.read(4096), 0.3))
                except asyncio.TimeoutError:
                    pass
            w.close()
            for f in frames:
                decode_report(f.payload)
            counts.append(len(frames))
        assert counts[0] > 20 and counts[1] == 0
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), 10.0)
    assert rc == 0, (await proc.stderr.read()).decode()
    assert not os.path.lexists(tmp_path / "rx0")


@pytest.mark.parametrize("spec,message", [
    ("melt:1@2", b"xrloc emulate: --fault melt:1@2: expected KIND[:RX]@START"),
    ("vanish:6@1", b"xrloc emulate: --fault vanish:6@1: receivers are numbered 0..5\n"),
    ("silence:1@2", b"xrloc emulate: --fault silence:1@2: silence needs +DURATION\n"),
])
async def test_emulate_refuses_a_bad_fault_with_a_clear_message(tmp_path, spec, message):
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "server.cli", "emulate", "--dir", str(tmp_path), "--fault", spec,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 20.0)
    assert proc.returncode == 2
    assert err.startswith(message) and b"<config>" not in err and b"Traceback" not in err
    assert out == b"" and not os.path.lexists(tmp_path / "rx0")


async def test_emulate_refuses_a_script_leaving_the_room_before_opening_devices(tmp_path):
    script = tmp_path / "walk.csv"
    script.write_text("cup,0,1.0,1.0\ncup,4,5.0,1.0\n", encoding="utf-8")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "server.cli", "emulate", "--dir", str(tmp_path / "run"), "--script", str(script),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 20.0)
    assert proc.returncode == 2 and out == b"" and b"Traceback" not in err
    text = err.decode()
    assert text.startswith(f"xrloc emulate: {script}: line 2: ")
    assert "tag cup at t=4 s" in text and "(5, 1) m" in text and "x 0..3 m, y 0..3 m" in text
    assert not os.path.lexists(tmp_path / "run" / "rx0")
