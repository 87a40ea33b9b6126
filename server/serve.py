"""``xrloc serve``: run the localization daemon until SIGINT or SIGTERM.

The command line and the main loop: load and check the configuration (``--host``, ``--port``,
``--state-dir`` and ``--dispatch`` override it), start the :class:`~server.daemon.Daemon`, print where
it serves, wait for a signal (handled here, not by uvicorn) or for an essential task to end (the web
server, a port supervisor, the assembly timer), and stop the daemon.

Under systemd (``Type=notify``, :mod:`server.notify`) the main loop tells the service manager
``READY=1`` once the daemon serves, keeps a one-line ``STATUS=``, pings ``WATCHDOG=1`` while the
daemon is healthy and says ``STOPPING=1`` before it stops. The exit status is 0 after a signal (also
one received during start-up) and 1 when an essential task ended on its own, so that
``Restart=on-failure`` restarts it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import os
import signal
from typing import Callable

from xrloc_core import __version__

from .config import DEFAULT_CONFIG_PATH, DaemonConfig, load_config
from .daemon import Daemon
from .notify import WATCHDOG_LAG_LIMIT_S, Notifier, Watchdog, watchdog_interval_s

log = logging.getLogger(__name__)

SIGNALS = (signal.SIGINT, signal.SIGTERM)
START_EXTEND_PERIOD_S = 10.0
"""While the daemon starts, the service manager's start timeout is pushed on this often
(``EXTEND_TIMEOUT_USEC``): a first start compiles the filter kernels, a minute or more on a TV SoC."""
START_EXTEND_S = 30.0
"""Each push: three periods, so one late wake-up of a busy loop does not let the timeout strike."""
START_LIMIT_S = 900.0
"""A start still not done after 15 minutes is stuck, not slow: the timeout is no longer pushed."""
EXIT_FAILURE = 1
"""Exit status when an essential task ended on its own (``Restart=on-failure`` restarts)."""


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=DEFAULT_CONFIG_PATH, metavar="FILE",
                        help=f"daemon configuration (default {DEFAULT_CONFIG_PATH})")
    parser.add_argument("--host", help="override server.host")
    parser.add_argument("--port", type=int, help="override server.port")
    parser.add_argument("--state-dir", help="override server.state_dir")
    parser.add_argument("--dispatch", choices=("inline", "pool"), help="override server.dispatch")


def serving_line(d: Daemon) -> str:
    """``xrloc 0.1.0 serving on http://127.0.0.1:8000/ (6 of 6 receivers open, MAC on)``."""
    return (f"xrloc {__version__} serving on {d.url} ({d.status.receivers_open} of {len(d.ports)} receivers "
            f"open, MAC {'on' if d.mac is not None else 'off'})")


async def run_until_signalled(daemon: Daemon, on_ready: Callable[[Daemon], None] | None = None,
                              stop: asyncio.Event | None = None, notifier: Notifier | None = None, *,
                              watchdog_s: float | None = None, lag_limit_s: float = WATCHDOG_LAG_LIMIT_S) -> int:
    """Start ``daemon``, serve until SIGINT/SIGTERM or ``stop`` (exit status 0) or until an essential
    task ends (:data:`EXIT_FAILURE`), then stop it. ``notifier`` (default: from ``NOTIFY_SOCKET``)
    hears READY, STATUS, WATCHDOG and STOPPING; ``watchdog_s`` is the watchdog timeout (default:
    ``WATCHDOG_USEC`` when it is meant for this process, else none). Errors of the start itself are
    raised."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event() if stop is None else stop
    notifier = Notifier.from_env() if notifier is None else notifier
    if watchdog_s is None:
        watchdog_s = watchdog_interval_s()
    for sig in SIGNALS:
        loop.add_signal_handler(sig, stop.set)
    watchdog_task: asyncio.Task | None = None
    try:
        notifier.send(STATUS="starting: opening the store, loading the filter kernels")
        if not await _start(daemon, stop, notifier):
            return 0
        if on_ready is not None:
            on_ready(daemon)
        watchdog = Watchdog(notifier, watchdog_s, lambda: daemon.health(lag_limit_s), daemon.status.summary,
                            lag_limit_s=lag_limit_s)
        notifier.send(READY=1, STATUS=daemon.status.summary())
        watchdog_task = loop.create_task(watchdog.run(), name="xrloc:watchdog")
        await _first(stop.wait(), daemon.failed.wait())
        if daemon.failure is not None:
            notifier.send(STOPPING=1, STATUS=f"failed: {daemon.failure}")
            return EXIT_FAILURE
        notifier.send(STOPPING=1, STATUS="stopping")
        return 0
    finally:
        if watchdog_task is not None:
            watchdog_task.cancel()
            await asyncio.gather(watchdog_task, return_exceptions=True)
        try:
            await daemon.stop()
        finally:
            # only now: a second SIGTERM during the stop must not kill the process halfway
            for sig in SIGNALS:
                loop.remove_signal_handler(sig)
            notifier.close()


async def _start(daemon: Daemon, stop: asyncio.Event, notifier: Notifier) -> bool:
    """``daemon.start()``, abandoned (cleanly: the daemon undoes what it started) when ``stop`` is set
    first; ``True`` once it serves. Meanwhile the start timeout is pushed on while the loop runs."""
    loop = asyncio.get_running_loop()
    starting = loop.create_task(daemon.start(), name="xrloc:start")
    stopping = loop.create_task(stop.wait(), name="xrloc:stop-wait")
    t0 = loop.time()
    try:
        while True:
            done, _ = await asyncio.wait({starting, stopping}, timeout=START_EXTEND_PERIOD_S,
                                         return_when=asyncio.FIRST_COMPLETED)
            if starting in done:
                starting.result()  # the start's own error, if any
                return True
            if stopping in done:
                notifier.send(STOPPING=1, STATUS="stopping during start-up")
                log.warning("stop requested during start-up: stopping")
                starting.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await starting
                return False
            if loop.time() - t0 < START_LIMIT_S:
                notifier.send(EXTEND_TIMEOUT_USEC=int(START_EXTEND_S * 1e6))
    finally:
        for t in (starting, stopping):
            if not t.done():
                t.cancel()
        await asyncio.gather(starting, stopping, return_exceptions=True)


async def _first(*aws) -> None:
    """Wait until the first of ``aws`` completes; cancel the others."""
    tasks = [asyncio.ensure_future(a) for a in aws]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def apply_overrides(config: DaemonConfig, args: argparse.Namespace) -> DaemonConfig:
    srv = config.server
    changes = {k: v for k, v in (("host", args.host), ("port", args.port), ("state_dir", args.state_dir),
                                 ("dispatch", args.dispatch)) if v is not None}
    if not changes:
        return config
    return dataclasses.replace(config, server=dataclasses.replace(srv, **changes))


def run(args: argparse.Namespace) -> int:
    config = apply_overrides(load_config(args.config), args)
    os.makedirs(config.server.state_dir, exist_ok=True)

    def ready(d: Daemon) -> None:
        # printed, not logged: the default log level (WARNING) must not hide where xrloc serves
        print(serving_line(d), flush=True)
        shut = [s.stats.name for s in d.ports if s.stats.state != "open"]
        if shut:
            log.warning("%d of %d receivers open (%s not yet: retrying, see /v1/status)",
                        len(d.ports) - len(shut), len(d.ports), ", ".join(shut))
        if d.bias is None:
            log.warning("no calibration for this array: PDoA carries the raw hardware bias (run xrloc calibrate)")
        if not config.token_required:
            log.warning("no API token: any program that can reach %s may change tags and calibrations "
                        "(deploy/install.sh sets one up; see docs/daemon.md, \"The API token\")", d.url)

    return asyncio.run(run_until_signalled(Daemon(config), ready))
