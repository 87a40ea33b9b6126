"""The emulator in its own process, as ``xrloc demo`` runs it: ready, truth and requests over its
pipes, a clean stop, and either side's end noticed by the other."""

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys

import pytest

from server.emulator.process import EmulatorExited, EmulatorProcess, ProcessSpec


def _spec(tmp_path, **kw):
    return ProcessSpec(scenario={"n_tags": 2, "rate_hz": 50.0, "seed": 3}, run_dir=str(tmp_path / "run"),
                       server_port=0, state_dir=str(tmp_path / "state"), **kw)


async def test_the_child_is_ready_streams_truth_answers_and_stops_cleanly(tmp_path):
    lines: list[str] = []
    emu = EmulatorProcess(_spec(tmp_path), stderr=lines.append)
    await emu.start()
    try:
        points = []
        emu.add_truth_callback(points.append)
        assert os.path.isfile(emu.config_path) and emu.info["pid"] == emu.pid != os.getpid()
        devices = emu.info["receivers"]
        assert len(devices) == 6 and all(os.path.exists(d) for d in devices)
        assert len(emu.tags) == 2 and emu.room.max == (3.0, 3.0)
        await asyncio.sleep(0.5)
        assert 0.4 < emu.now() < 30.0  # the shared monotonic clock: no round trip needed
        assert {p.eui for p in points} == set(emu.tags)  # every blink's truth, in 50 Hz batches
        p = points[-1]
        assert 0.0 <= p.x <= 3.0 and 0.0 <= p.y <= 3.0 and p.t <= emu.now()
        status = await emu.status()
        assert status["sim"]["blinks"] > 20
        with pytest.raises(EmulatorExited, match="not the realistic one"):
            await emu.hold((1.0, 1.0))
    finally:
        await emu.stop()
    assert emu.proc.returncode == 0 and emu.failure is None
    assert not any(os.path.exists(d) for d in devices)  # its ptys closed with it
    assert not lines, lines  # nothing on its error output


async def test_the_walkthrough_carries_the_tag_in_the_child(tmp_path):
    emu = EmulatorProcess(_spec(tmp_path, realistic=True), stderr=lambda line: None)
    await emu.start()
    try:
        points = []
        emu.add_truth_callback(points.append)
        arrive = await emu.hold((2.0, 1.5))
        assert emu.holding and arrive > emu.now()
        await asyncio.sleep(max(0.0, arrive - emu.now()) + 0.2)
        first = [p for p in points if p.eui == emu.tags[0] and p.t > arrive]
        assert first and all(abs(p.x - 2.0) < 1e-9 and abs(p.y - 1.5) < 1e-9 for p in first)
        back = await emu.release()
        assert not emu.holding and back > emu.now()
    finally:
        await emu.stop()


async def test_an_emulator_that_dies_is_reported_with_how(tmp_path):
    lines: list[str] = []
    emu = EmulatorProcess(_spec(tmp_path), stderr=lines.append)
    await emu.start()
    try:
        os.kill(emu.pid, signal.SIGKILL)
        code = await asyncio.wait_for(emu.exited, 10)
        assert code == -signal.SIGKILL
        assert "ended unexpectedly (signal SIGKILL)" in emu.failure and str(emu.pid) in emu.failure
        with pytest.raises(EmulatorExited, match="unexpectedly"):
            await emu.status()
    finally:
        await emu.stop()


def test_a_child_whose_parent_is_gone_says_so_and_stops(tmp_path):
    spec = _spec(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "server.emulator.process", spec.to_json()],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        ready = json.loads(proc.stdout.readline())["ready"]
        assert all(os.path.exists(d) for d in ready["receivers"])
        proc.stdin.close()  # what the kernel does when the parent dies, however it dies
        proc.wait(10)
        err = proc.stderr.read().decode()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == 1 and "is gone; stopping" in err, err
    assert not any(os.path.exists(d) for d in ready["receivers"])


async def test_the_demo_stops_with_the_emulator_and_reports_it(tmp_path):
    from server import demo

    args = argparse.Namespace(tags=1, rate=20.0, host="127.0.0.1", port=0, seed=1, trajectory="static",
                              state_dir=str(tmp_path / "state"), dispatch=None, realistic=False)
    ready: asyncio.Future = asyncio.get_running_loop().create_future()
    run = asyncio.create_task(demo.demo(args, on_ready=lambda d, emu: ready.set_result(emu)))
    try:
        emu = await asyncio.wait_for(asyncio.shield(ready), 60)
        os.kill(emu.pid, signal.SIGKILL)
        with pytest.raises(EmulatorExited, match="ended unexpectedly"):
            await asyncio.wait_for(run, 30)
    finally:
        if not run.done():
            run.cancel()
            await asyncio.gather(run, return_exceptions=True)
