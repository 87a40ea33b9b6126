"""The daemon as a systemd service: the notify protocol on a real datagram socket, the watchdog, the
exit statuses, SIGTERM during start-up, and the unit file as systemd-analyze reads it."""

import asyncio
import contextlib
import os
import pathlib
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import httpx
import pytest

from server.daemon import Daemon
from server.notify import Notifier, notify_address, watchdog_interval_s
from server.serve import run_until_signalled
from tests.conftest import daemon_config
from tests.integration.notify_listener import NotifyListener
from xrloc_core.geometry import paper_setup, setup_to_toml

ROOT = pathlib.Path(__file__).resolve().parents[2]
SUMMARY = re.compile(r"^[0-6]/6 receivers, \d+ tags, \d+ fixes/s$")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_config(tmp_path, receivers, port: int) -> pathlib.Path:
    cfg = tmp_path / "xrloc.toml"
    cfg.write_text(setup_to_toml(paper_setup()) + "".join(f'[[receivers]]\nport = "{p}"\n' for p in receivers)
                   + f'[server]\nport = {port}\nstate_dir = "{tmp_path / "state"}"\n', encoding="utf-8")
    return cfg


def test_notify_socket_and_watchdog_settings_from_the_environment():
    assert notify_address("/run/systemd/notify") == "/run/systemd/notify"
    assert notify_address("@xrloc/notify") == b"\0xrloc/notify"
    assert notify_address("vsock:2:1234") is None and notify_address("") is None and notify_address(None) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000"}, pid=42) == 10.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "42"}, pid=42) == 10.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "7"}, pid=42) is None  # not ours
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}, pid=42) is None
    assert watchdog_interval_s({}, pid=42) is None
    assert not Notifier(None).send(READY=1)  # no service manager: nothing happens


async def test_serve_is_ready_once_it_listens_pings_and_stops_on_sigterm(pty_receivers, tmp_path):
    name = f"@xrloc-test-{os.getpid()}-{secrets.token_hex(4)}"  # the abstract namespace, as systemd uses
    port = free_port()
    cfg = serve_config(tmp_path, pty_receivers.paths, port)
    with NotifyListener(name) as n:
        env = {**os.environ, "NOTIFY_SOCKET": name, "WATCHDOG_USEC": "400000"}
        proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "server.cli", "serve", "--config",
                                                    str(cfg), env=env, stdout=asyncio.subprocess.DEVNULL,
                                                    stderr=asyncio.subprocess.PIPE)
        try:
            await n.wait(lambda: n.times("READY", "1"), 60)
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                pass  # READY=1 means the API already listens
            async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5.0) as c:
                assert (await c.get("/v1/status")).status_code == 200
            ready = n.times("READY", "1")[0]
            assert n.times("STATUS")[0] < ready and n.values("STATUS")[0].startswith("starting")
            await n.wait(lambda: len([t for t in n.times("WATCHDOG", "1") if t > ready]) >= 4, 5)
            gaps = [b - a for a, b in zip(n.times("WATCHDOG"), n.times("WATCHDOG")[1:])]
            assert max(gaps) < 0.4, gaps  # every half of WATCHDOG_USEC
            assert all(SUMMARY.match(v) for v in n.values("STATUS")[1:]), n.values("STATUS")
            proc.send_signal(signal.SIGTERM)
            rc = await asyncio.wait_for(proc.wait(), 15)
            err = (await proc.stderr.read()).decode()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert rc == 0, err
    stopping = n.times("STOPPING", "1")
    assert len(stopping) == 1 and stopping[0] > ready
    assert not [t for t in n.times("WATCHDOG") if t > stopping[0]]


@contextlib.asynccontextmanager
async def served(pty_receivers, tmp_path, *, watchdog_s: float, lag_limit_s: float = 0.25, pings: int = 3):
    """A daemon on ptys in this process's main loop, notifying a listener bound here; yields
    ``(daemon, listener, time of READY)`` once it has pinged ``pings`` times, and stops it after."""
    path = str(tmp_path / "notify")
    with NotifyListener(path) as n:
        d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"))
        stop = asyncio.Event()
        main = asyncio.create_task(run_until_signalled(d, stop=stop, notifier=Notifier(path), watchdog_s=watchdog_s,
                                                       lag_limit_s=lag_limit_s))
        try:
            await n.wait(lambda: n.times("READY", "1") or main.done(), 30)
            if main.done():
                main.result()
            ready = n.times("READY", "1")[0]
            await n.wait(lambda: len([t for t in n.times("WATCHDOG") if t > ready]) >= pings, 5)
            yield d, n, ready
        finally:
            stop.set()
            assert await asyncio.wait_for(main, 15) == 0


async def test_watchdog_pings_stop_while_the_loop_is_blocked_and_come_back(pty_receivers, tmp_path):
    async with served(pty_receivers, tmp_path, watchdog_s=0.4) as (d, n, ready):
        t0 = time.monotonic()
        time.sleep(1.2)  # the event loop is stuck (a blocking call in a handler, say)
        t1 = time.monotonic()
        await n.wait(lambda: [t for t in n.times("WATCHDOG") if t > t1], 5)  # and healthy again
        pings = n.times("WATCHDOG")
        assert not [t for t in pings if t0 + 0.05 < t <= t1], "pinged while the loop was stuck"
        after = [f.get("STATUS", "") for t, f in n.messages if t > t1]
        assert any(s.startswith("unhealthy: event loop") for s in after), after


async def test_a_short_stall_withholds_a_ping_but_the_next_comes_within_the_watchdog_timeout(pty_receivers, tmp_path):
    async with served(pty_receivers, tmp_path, watchdog_s=3.0, lag_limit_s=0.4, pings=1) as (d, n, ready):
        await asyncio.sleep(0.3)
        time.sleep(0.8)  # a stall twice the lag limit (swapping, say), then all is well
        await asyncio.sleep(2.2)
        pings = [t for t in n.times("WATCHDOG") if t > ready]
        assert any(s.startswith("unhealthy: event loop") for s in n.values("STATUS"))  # it was seen
        gaps = [b - a for a, b in zip(pings, pings[1:])]
        assert len(pings) >= 2 and max(gaps) < 3.0, gaps  # and cost no restart


async def test_watchdog_pings_stop_when_the_pipeline_stops_ticking(pty_receivers, tmp_path):
    async with served(pty_receivers, tmp_path, watchdog_s=0.4) as (d, n, ready):
        # a wedged assembly timer: it sleeps for a minute instead of every 20 ms
        d.pipeline.next_deadline_ns = lambda: time.perf_counter_ns() + 60 * 10**9
        await n.wait(lambda: any("assembly timer has not run" in s for s in n.values("STATUS")), 5)
        t = time.monotonic()
        await asyncio.sleep(0.8)  # four ping periods
        assert not [p for p in n.times("WATCHDOG") if p > t]
        assert d.status.report()["receivers_open"] == 6  # all else is up: only the watchdog saw it


async def test_a_web_server_that_ends_by_itself_is_an_exit_with_failure(pty_receivers, tmp_path):
    path = str(tmp_path / "notify")
    with NotifyListener(path) as n:
        d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"))
        main = asyncio.create_task(run_until_signalled(d, notifier=Notifier(path), watchdog_s=0.4))
        try:
            await n.wait(lambda: n.times("WATCHDOG", "1"), 30)
            d.web._server.should_exit = True  # what uvicorn does on a fatal error of its own
            assert await asyncio.wait_for(main, 15) == 1
        finally:
            if not main.done():
                main.cancel()
    assert n.times("STOPPING", "1")
    assert "failed: task xrloc:web returned" in n.values("STATUS")
    assert d.store is None and len(d.tasks) == 0  # stopped cleanly all the same


async def test_sigterm_during_start_up_stops_at_once_with_status_0(pty_receivers, tmp_path):
    """The filter kernels take a minute to compile on a first start: SIGTERM then must not wait."""
    path = str(tmp_path / "notify")
    release = threading.Event()
    entered = threading.Event()

    class Compiling:
        def update(self, m):
            entered.set()
            release.wait(30)  # the warm-up, still compiling

    with NotifyListener(path) as n:
        d = Daemon(daemon_config(pty_receivers.paths, tmp_path / "state"), filter_factory=lambda tag: Compiling())
        main = asyncio.create_task(run_until_signalled(d, notifier=Notifier(path), watchdog_s=0.4))
        try:
            assert await asyncio.to_thread(entered.wait, 10)
            t0 = time.monotonic()
            os.kill(os.getpid(), signal.SIGTERM)  # handled by the main loop's own signal handler
            assert await asyncio.wait_for(main, 5) == 0
            took = time.monotonic() - t0
        finally:
            release.set()
    assert took < 2.0, took
    assert n.values("STOPPING") == ["1"] and not n.times("READY")
    assert d.store is None and len(d.tasks) == 0 and not d.web.url  # nothing left running, never served


def test_sigterm_while_serve_loads_is_a_clean_exit(pty_receivers, tmp_path):
    cfg = serve_config(tmp_path, pty_receivers.paths, free_port())
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--config", str(cfg)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(0.3)  # importing numpy, numba and the web stack
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err.decode()


# -- the unit file ---------------------------------------------------------------------------------

def unit_text() -> str:
    return (ROOT / "deploy" / "xrloc.service").read_text(encoding="utf-8")


def unit_settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if "=" in line and not line.lstrip().startswith(("#", "[")):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_is_a_watched_notify_service_in_a_sandbox():
    u = unit_settings(unit_text())
    one = {k: v[-1] for k, v in u.items()}
    assert one["Type"] == "notify" and one["Restart"] == "on-failure" and one["WatchdogSec"] == "10s"
    assert one["CacheDirectory"] == "xrloc" and "NUMBA_CACHE_DIR=/var/cache/xrloc/numba" in u["Environment"]
    assert one["LoadCredential"] == "api-token:/etc/xrloc/api-token"
    for key, value in (("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("NoNewPrivileges", "yes"), ("CapabilityBoundingSet", ""),
                       ("SystemCallFilter", "@system-service"), ("DevicePolicy", "closed"),
                       ("RestrictAddressFamilies", "AF_INET AF_INET6 AF_UNIX")):
        assert one.get(key) == value, key
    assert {"char-ttyACM rw", "char-ttyUSB rw"} <= set(u["DeviceAllow"])
    assert "MemoryDenyWriteExecute" not in u  # numba writes the kernels it compiles into executable memory


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (Debian: systemd)")
def test_systemd_analyze_verifies_the_unit(tmp_path):
    # verify checks that ExecStart exists: point it at this checkout's xrloc, as install.sh points it at /opt
    xrloc = shutil.which("xrloc", path=os.path.dirname(sys.executable)) or sys.executable
    unit = tmp_path / "xrloc.service"
    unit.write_text(unit_text().replace("/opt/xrloc/venv/bin/xrloc", xrloc), encoding="utf-8")
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and not r.stdout.strip() and not r.stderr.strip(), r.stdout + r.stderr
