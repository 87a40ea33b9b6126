"""Shared fixtures. Every async test fails if it leaves asyncio tasks running."""

from __future__ import annotations

import asyncio
import inspect

import pytest

LEAK_GRACE_ROUNDS = 20
"""Loop iterations granted to tasks that are already cancelled or finishing before we call it a leak."""


@pytest.fixture
async def no_leaked_tasks():
    """Fail the test if it started a task that is still pending after its fixtures were torn down."""
    before = set(asyncio.all_tasks())
    yield
    me = asyncio.current_task()
    for _ in range(LEAK_GRACE_ROUNDS):
        leaked = [t for t in asyncio.all_tasks() if t not in before and t is not me and not t.done()]
        if not leaked:
            return
        await asyncio.sleep(0)
    names = sorted(t.get_name() for t in leaked)
    for t in leaked:
        t.cancel()
    await asyncio.gather(*leaked, return_exceptions=True)
    pytest.fail(f"test leaked {len(leaked)} asyncio task(s): {', '.join(names)}")


def pytest_collection_modifyitems(items):
    # first in the list: set up before and torn down after every other fixture of the test
    for item in items:
        fn = getattr(item, "obj", None)
        if fn is not None and inspect.iscoroutinefunction(fn) and "no_leaked_tasks" not in item.fixturenames:
            item.fixturenames.insert(0, "no_leaked_tasks")
    # the tests of the live `xrloc demo` run last, so that its process loads no other test's machine
    items.sort(key=lambda item: "live_demo" in getattr(item, "fixturenames", ()))


# -- pseudo-terminal receivers ---------------------------------------------------------------------

import math  # noqa: E402
import os  # noqa: E402
import tty  # noqa: E402

import numpy as np  # noqa: E402


class PtyReceivers:
    """``n`` receivers on real pseudo-terminals behind stable symlinks (like /dev/serial/by-id).

    :meth:`write_blink` frames compact reports exactly as the receiver firmware does; :meth:`unplug`
    closes the device side (the daemon's read fails with EIO) and :meth:`replug` makes a fresh pty
    behind the same symlink, as a USB re-enumeration does.
    """

    def __init__(self, folder, n: int) -> None:
        self.folder = str(folder)
        self.n = n
        self.paths = [os.path.join(self.folder, f"rx{i}") for i in range(n)]
        self.masters: list[int | None] = [None] * n
        self._slaves: list[int | None] = [None] * n
        for i in range(n):
            self.replug(i)

    def replug(self, i: int) -> None:
        m, s = os.openpty()
        tty.setraw(m)
        tty.setraw(s)
        self.masters[i], self._slaves[i] = m, s
        tmp = self.paths[i] + ".new"
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.paths[i])

    def unplug(self, i: int) -> None:
        for fds in (self.masters, self._slaves):
            if fds[i] is not None:
                os.close(fds[i])
                fds[i] = None
        os.unlink(self.paths[i])

    def write(self, i: int, data: bytes) -> None:
        if self.masters[i] is not None:
            os.write(self.masters[i], data)

    def write_blink(self, addr: int, seq: int, t_s: float, toa: np.ndarray, phase: np.ndarray,
                    skip: tuple[int, ...] = ()) -> None:
        """One blink of tag ``addr``: receiver i reports ``toa[i] + t_s`` (s) and ``phase[i]`` (rad)."""
        from xrloc_core.constants import DW_TICK_S
        from xrloc_core.wire.dw1000 import CompactReport
        from xrloc_core.wire.min import encode_frame

        for i in range(self.n):
            if i in skip or self.masters[i] is None or not math.isfinite(toa[i]):
                continue
            stamp = int(round((toa[i] + t_s) / DW_TICK_S)) & ((1 << 40) - 1)
            iq = 2000.0 * np.exp(-1j * phase[i])  # carrier_phase = arg(conj(IQ)) at RCPHASE 0
            rep = CompactReport(addr, seq & 0xFF, 0, stamp, int(round(iq.real)), int(round(iq.imag)))
            self.write(i, encode_frame(0, rep.encode()))

    def close(self) -> None:
        for i in range(self.n):
            if self.masters[i] is not None:
                self.unplug(i)


@pytest.fixture
def pty_receivers(tmp_path):
    rx = PtyReceivers(tmp_path, 6)
    yield rx
    rx.close()


def daemon_config(receiver_paths, state_dir, *, token: str = "", extra: dict | None = None):
    """A daemon config for the paper's module on the given receiver devices (web port: any free)."""
    from server.config import config_from_mapping
    from xrloc_core.geometry import paper_setup

    setup = paper_setup()
    doc = {"array": {"antennas": setup.array.antennas.tolist()},
           "room": {"min": [0.0, 0.0], "max": [3.0, 3.0], "tag_z": 0.0},
           "receivers": [{"port": p} for p in receiver_paths],
           "server": {"port": 0, "state_dir": str(state_dir), "api_token": token}}
    for k, v in (extra or {}).items():
        doc[k] = v
    return config_from_mapping(doc, None, env={})


# -- a live `xrloc demo` for the client tests -------------------------------------------------------

import json as _json  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import urllib.request  # noqa: E402

DEMO_TAGS = 3
DEMO_START_TIMEOUT_S = 120.0
"""A cold numba cache compiles the filter kernels first; then the tags join over the emulated LoRa."""


class LiveDemo:
    """``xrloc demo`` in its own process on a free port: ``url`` (http), ``stream`` (ws), ``tags``."""

    def __init__(self, folder) -> None:
        self.folder = str(folder)
        self.log_path = os.path.join(self.folder, "demo.log")
        self._log = open(self.log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "demo", "--port", "0", "--tags", str(DEMO_TAGS), "--rate", "50",
             "--seed", "11", "--state-dir", os.path.join(self.folder, "state")],
            stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)
        self.url = ""
        self.tags: list[str] = []

    def log(self) -> str:
        with open(self.log_path, encoding="utf-8", errors="replace") as fh:
            return fh.read()

    def wait_ready(self) -> None:
        t0 = time.monotonic()
        while not self.url:
            if self.proc.poll() is not None or time.monotonic() - t0 > DEMO_START_TIMEOUT_S:
                raise RuntimeError(f"xrloc demo did not start:\n{self.log()[-3000:]}")
            for line in self.log().splitlines():
                if line.strip().startswith("viewer "):
                    self.url = line.split()[-1]
            time.sleep(0.1)
        while True:
            if self.proc.poll() is not None or time.monotonic() - t0 > DEMO_START_TIMEOUT_S:
                raise RuntimeError(f"xrloc demo tags never tracked:\n{self.log()[-3000:]}")
            with urllib.request.urlopen(self.url + "v1/tags", timeout=5) as r:
                tags = _json.loads(r.read())
            # joined tags (by EUI-64); one still waiting is localized under its address until then
            tracking = [t["id"] for t in tags if t["live"] and t["live"]["state"] == "tracking"
                        and not t["id"].startswith("addr-")]
            if len(tracking) == DEMO_TAGS:
                self.tags = sorted(tracking)
                return
            time.sleep(0.2)

    @property
    def stream(self) -> str:
        return self.url.replace("http", "ws", 1) + "v1/stream"

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


@pytest.fixture(scope="session")
def live_demo(tmp_path_factory):
    """One ``xrloc demo`` process for the whole session (the client tests share it)."""
    demo = LiveDemo(tmp_path_factory.mktemp("live-demo"))
    try:
        demo.wait_ready()
        yield demo
    finally:
        demo.stop()
