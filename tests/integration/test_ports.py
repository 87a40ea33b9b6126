"""Serial ports on real pseudo-terminals: the T-MIN write path (a RESET per session, ACKs and NACKs,
the channel's timer), opens off the event loop (a hung device stalls nothing) and exclusive opens
(a second program cannot take a port)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time

import pytest

from server.ports import PortSupervisor, serial_opener
from xrloc_core.wire.dw1000 import CompactReport
from xrloc_core.wire.min import MinDecoder, encode_frame
from xrloc_core.wire.receive import ReceiverChannel
from xrloc_core.wire.transport import Transport


async def wait_for(pred, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


class Device:
    """The device end of receiver ``i`` of :class:`tests.conftest.PtyReceivers`: reads what the host
    writes (MIN frames) into :attr:`frames`."""

    def __init__(self, rx, i: int) -> None:
        self.rx, self.i = rx, i
        self.dec = MinDecoder()
        self.frames = []
        self.fd = rx.masters[i]
        os.set_blocking(self.fd, False)
        asyncio.get_running_loop().add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            self.frames += self.dec.feed(os.read(self.fd, 4096))
        except OSError:
            pass

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.fd)


def report(seq: int) -> bytes:
    return CompactReport(7, seq & 0xFF, 0, 1000 + seq, 100, 100).encode()


async def test_transport_frames_are_acked_gaps_nacked_and_each_session_starts_with_a_reset(pty_receivers):
    got = []
    sup = PortSupervisor("rx0", pty_receivers.paths[0], 921600, ReceiverChannel("rx0"),
                         lambda rep, read_ns: got.append(rep.seq), seed=0)
    task = asyncio.create_task(sup.run())
    dev = Device(pty_receivers, 0)
    try:
        await wait_for(lambda: dev.frames)
        assert dev.frames[0].is_reset  # the host's opening RESET: the MCU restarts at sequence 0
        mcu = Transport(stash=False)  # the firmware's end
        mcu.received(dev.frames[0], 0.0)
        for s in range(6):
            assert mcu.send(0, report(s))
        frames = mcu.tick(0.0)
        pty_receivers.write(0, frames[0] + frames[1] + frames[3])  # frame 2 lost on the way
        await wait_for(lambda: any(f.is_ack and f.payload != bytes([f.seq]) for f in dev.frames))
        nack = next(f for f in dev.frames if f.is_ack and f.payload != bytes([f.seq]))
        assert (nack.seq, nack.payload) == (2, b"\x03")  # "have everything before 2, and 3"
        resent = mcu.received(nack, 0.01)[1]
        pty_receivers.write(0, b"".join(resent) + frames[4] + frames[5])
        await wait_for(lambda: got == [0, 1, 2, 3, 4, 5])
        # the delayed ACK (every 4 frames or 3 ms) releases the whole window
        await wait_for(lambda: dev.frames[-1].is_ack and dev.frames[-1].seq == 6)
        for f in dev.frames[1:]:
            mcu.received(f, 0.02)
        assert mcu.unacked == 0
        st = sup.status()
        assert st["transport"]["delivered"] == 6 and st["transport"]["stashed"] == 1
        assert st["reports"]["compact"] == 6 and st["frames_sent"] >= 3 and st["write_dropped"] == 0
        # a new session (the device re-enumerates): RESET again, and the receive state starts over
        dev.close()
        pty_receivers.unplug(0)
        pty_receivers.replug(0)
        dev = Device(pty_receivers, 0)
        await wait_for(lambda: sup.stats.opens == 2 and dev.frames)
        assert dev.frames[0].is_reset and sup.channel.transport.rn == 0
        mcu = Transport(stash=False)
        mcu.send(0, report(9))
        pty_receivers.write(0, b"".join(mcu.tick(1.0)))
        await wait_for(lambda: got[-1] == 9)
        assert sup.status()["transport"]["resets_sent"] == 2
    finally:
        dev.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_plain_frames_of_any_id_are_used_and_get_no_acks(pty_receivers):
    got = []
    sup = PortSupervisor("rx0", pty_receivers.paths[0], 921600, ReceiverChannel("rx0"),
                         lambda rep, read_ns: got.append(rep.seq), seed=0)
    task = asyncio.create_task(sup.run())
    dev = Device(pty_receivers, 0)
    try:
        await wait_for(lambda: sup.stats.state == "open" and dev.frames)
        for s, mid in enumerate((0, 1, 5, 63)):
            pty_receivers.write(0, encode_frame(mid, report(s)))
        await wait_for(lambda: len(got) == 4)
        await asyncio.sleep(0.6)  # beyond a keepalive period: a plain-MIN peer is left alone
        assert [f.is_reset for f in dev.frames] == [True]
    finally:
        dev.close()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_a_hung_open_stalls_neither_the_loop_nor_the_other_ports(pty_receivers):
    release = threading.Event()
    calls = []

    def hung_then_real(device, baudrate):
        calls.append(device)
        if len(calls) == 1:
            release.wait(10)  # a USB device that does not answer its open
        return serial_opener(device, baudrate)

    hung = PortSupervisor("rx0", pty_receivers.paths[0], 921600, ReceiverChannel("rx0"), lambda r, t: None,
                          seed=0, opener=hung_then_real, open_timeout_s=0.3)
    got = []
    fine = PortSupervisor("rx1", pty_receivers.paths[1], 921600, ReceiverChannel("rx1"),
                          lambda r, t: got.append(r.seq), seed=0)
    tasks = [asyncio.create_task(s.run()) for s in (hung, fine)]
    worst = 0.0
    errors = []
    try:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # the loop keeps its 10 ms beat while the open hangs
            t0 = time.monotonic()
            await asyncio.sleep(0.01)
            worst = max(worst, time.monotonic() - t0)
            if fine.stats.state == "open" and len(got) < 3:
                pty_receivers.write(1, encode_frame(0, report(len(got))))
            if hung.stats.last_error and hung.stats.last_error not in errors:
                errors.append(hung.stats.last_error)
        assert worst < 0.25, worst
        assert got[:3] == [0, 1, 2]
        assert hung.stats.state != "open" and len(calls) == 1
        assert errors[0] == "open failed: no answer in 0.3 s (a hung USB device?)"
        # retried after the back-off, but no second thread while the first one hangs
        await wait_for(lambda: "still hung" in hung.stats.last_error)
        assert len(calls) == 1 and hung.status()["open_hung"] == 1
        release.set()  # the stuck open returns after all: that port is closed, the next open works
        await wait_for(lambda: hung.stats.state == "open", timeout_s=8.0)
        assert hung._serial_open.closed_late == 1 and len(calls) == 2
    finally:
        release.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


HOLD = """
import serial, sys, time
try:
    serial.Serial(sys.argv[1], exclusive=True)
except serial.SerialException as exc:
    print("refused:", exc)
else:
    print("opened")
"""


async def test_an_open_port_cannot_be_taken_by_a_second_program(pty_receivers):
    sup = PortSupervisor("rx0", pty_receivers.paths[0], 921600, ReceiverChannel("rx0"), lambda r, t: None, seed=0)
    task = asyncio.create_task(sup.run())
    second = PortSupervisor("rx0-again", pty_receivers.paths[0], 921600, ReceiverChannel("rx0-again"),
                            lambda r, t: None, seed=0)
    task2 = None
    try:
        await wait_for(lambda: sup.stats.state == "open")
        r = await asyncio.to_thread(subprocess.run, [sys.executable, "-c", HOLD, pty_receivers.paths[0]],
                                    capture_output=True, text=True, timeout=30)
        assert r.stdout.startswith("refused:") and "Could not exclusively lock port" in r.stdout, r.stdout + r.stderr
        task2 = asyncio.create_task(second.run())  # a second xrloc on the same device
        await wait_for(lambda: second.stats.last_error != "")
        assert second.stats.last_error == \
            "open failed: in use by another program (it holds the port's exclusive lock)"
        assert sup.stats.state == "open"
    finally:
        for t in (task, task2):
            if t is not None:
                t.cancel()
        await asyncio.gather(*[t for t in (task, task2) if t is not None], return_exceptions=True)
    # once the first one lets go, the port is free again
    r = await asyncio.to_thread(subprocess.run, [sys.executable, "-c", HOLD, pty_receivers.paths[0]],
                                capture_output=True, text=True, timeout=30)
    assert r.stdout.strip() == "opened"


@pytest.mark.parametrize("chunk", [1, 7, 4096])
async def test_reports_in_any_chunking_with_junk_between(pty_receivers, chunk):
    got = []
    sup = PortSupervisor("rx0", pty_receivers.paths[0], 921600, ReceiverChannel("rx0"),
                         lambda rep, read_ns: got.append(rep.seq), seed=0)
    task = asyncio.create_task(sup.run())
    try:
        await wait_for(lambda: sup.stats.state == "open")
        data = b"".join(b"\xaa\x13junk" + encode_frame(3, report(s)) for s in range(20))
        for k in range(0, len(data), chunk):
            pty_receivers.write(0, data[k:k + chunk])
            if chunk < 10 and k % 50 == 0:
                await asyncio.sleep(0)
        await wait_for(lambda: len(got) == 20)
        assert got == list(range(20))
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
