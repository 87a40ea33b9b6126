"""``xrloc serve``: run the localization daemon until SIGINT or SIGTERM.

The command line and the main loop: load and check the configuration (``--host``, ``--port``,
``--state-dir`` and ``--dispatch`` override it), start the :class:`~server.daemon.Daemon`, print where
it serves, wait for a signal (handled here, not by uvicorn) or for the web server to end on its own,
and stop the daemon.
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

log = logging.getLogger(__name__)

SIGNALS = (signal.SIGINT, signal.SIGTERM)
WEB_CHECK_S = 0.5
"""How often the main loop looks whether the web server ended on its own."""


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
                              stop: asyncio.Event | None = None) -> None:
    """Start ``daemon``, wait for SIGINT/SIGTERM, ``stop`` (when given) or a crashed web server; stop it."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event() if stop is None else stop
    for sig in SIGNALS:
        loop.add_signal_handler(sig, stop.set)
    try:
        await daemon.start()
        if on_ready is not None:
            on_ready(daemon)
        while not stop.is_set():
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), WEB_CHECK_S)
            if daemon.web.exited:
                break
    finally:
        for sig in SIGNALS:
            loop.remove_signal_handler(sig)
        await daemon.stop()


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

    asyncio.run(run_until_signalled(Daemon(config), ready))
    return 0
