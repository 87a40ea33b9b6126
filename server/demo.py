"""``xrloc demo``: the whole system on the hardware emulator, with the web viewer.

The emulator runs in a process of its own (:mod:`server.emulator.process`), so that the room
simulation and the daemon never share an interpreter: it creates the six receivers and the gateway
on pseudo-terminals and writes a daemon config for them; the daemon runs in this process on that
config exactly as ``xrloc serve`` would (MAC, ports, filters, REST, stream). The demo wiring lives
here, beside the daemon rather than inside it: the emulator's ground truth on the stream
(:func:`serve_truth`: the ``truth`` feature, ``?truth=1``, which the viewer asks for) and, with
``--realistic``, the calibration walkthrough (:mod:`server.calibration_demo`). State goes to a
temporary directory unless ``--state-dir`` is given. Ctrl-C stops both cleanly; an emulator that
ends on its own stops the demo with its last words and exit status 1.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import errno
import logging
import os
import shutil
import socket
import sys
import tempfile
from typing import Any, Callable

from xrloc_core.errors import XrlocError
from xrloc_core.sim.scenario import max_tags

from xrloc_core.errors import ConfigError
from xrloc_core.geometry import load_toml

from .calibration_demo import start_walkthrough
from .config import TOKEN_ENV, DaemonConfig, config_from_mapping
from .daemon import Daemon
from .emulator.process import EmulatorExited, EmulatorProcess, ProcessSpec
from .serve import run_until_signalled
from .stream import truth_message

log = logging.getLogger(__name__)

TRUTH_PERIOD_S = 0.02
"""Truth is sampled at 50 Hz for the viewer: smoother than the eye needs, cheap beside 1000 fixes/s."""

DEFAULT_TAGS = 4
DEFAULT_RATE_HZ = 50.0
DEFAULT_PORT = 8000


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tags", type=int, default=DEFAULT_TAGS, help=f"emulated tags (default {DEFAULT_TAGS})")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help=f"blink rate per tag, Hz (default {DEFAULT_RATE_HZ:g})")
    parser.add_argument("--host", default="127.0.0.1", help="listen address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=None,
                        help=f"HTTP port (default {DEFAULT_PORT}, or any free one if that is taken)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the emulated room (default 0)")
    parser.add_argument("--trajectory", default="walk", choices=("walk", "figure8", "static"),
                        help="how the emulated tags move (default walk)")
    parser.add_argument("--state-dir", help="keep the daemon's database here (default: a temporary folder)")
    parser.add_argument("--dispatch", choices=("inline", "pool"), help="where filter updates run")
    parser.add_argument("--realistic", action="store_true",
                        help="biased receivers and no calibration; then a calibration walkthrough through "
                             "the REST API (docs/calibration.md)")
    parser.add_argument("--reports", choices=("compact", "extended"), default="compact",
                        help="the receivers' reports: compact (13 B, up to 254 tags) or extended (14 B, "
                             "16-bit tag addresses, up to 1000 tags)")
    parser.add_argument("--min-id", type=int, default=0, metavar="N",
                        help="MIN application id of the receivers' reports, 0..63 (default 0)")
    parser.add_argument("--framing", choices=("plain", "transport"), default="plain",
                        help="the receivers' MIN framing: plain, or the T-MIN transport (ACKed)")
    parser.add_argument("--script", metavar="FILE",
                        help="tag waypoints (JSONL or CSV tag,t,x,y; docs/emulator.md); overrides --tags and --trajectory")
    parser.add_argument("--mqtt", metavar="URL", help="publish to this MQTT broker (mqtt://host:1883; docs/hub.md)")
    parser.add_argument("--module", metavar="NAME", help="this module's name on the broker (default: the host name)")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML tables added to the demo's config: [mqtt], [site], [[zones]], [stream]")


def _check(args: argparse.Namespace) -> None:
    reports = getattr(args, "reports", "compact")
    most = max_tags(16 if reports == "extended" else 8)
    if not 1 <= args.tags <= most:
        hint = " (--reports extended carries 16-bit addresses: up to 1000)" if most < 1000 else ""
        raise XrlocError(f"--tags must be 1..{most} with {reports} reports{hint}, got {args.tags}")
    if not 0 <= getattr(args, "min_id", 0) <= 63:
        raise XrlocError(f"--min-id must be 0..63 (a MIN application id), got {args.min_id}")
    if not 0 < args.rate <= 1000 or args.tags * args.rate > 1000:
        raise XrlocError(f"--tags x --rate must fit the MAC's 1000 blinks/s (got {args.tags} x {args.rate:g} Hz)")
    if args.port is not None and not 0 <= args.port <= 65535:
        raise XrlocError(f"--port must be 0..65535, got {args.port}")
    if getattr(args, "module", None) and not (getattr(args, "mqtt", None) or getattr(args, "config", None)):
        raise XrlocError("--module names this module on a broker: give --mqtt URL too")


EXTRA_TABLES = ("mqtt", "site", "zones", "stream")
"""What ``--config`` may add to the emulator's daemon config (the rest is the emulated hardware's)."""


def demo_config(config_path: str, args: argparse.Namespace) -> DaemonConfig:
    """The emulator's daemon config with ``--config``'s tables and ``--mqtt`` / ``--module`` added."""
    doc = dict(load_toml(config_path))
    path = config_path
    extra_path = getattr(args, "config", None)
    if extra_path:
        extra = load_toml(extra_path)
        for k in extra:
            if k not in EXTRA_TABLES:
                raise ConfigError(extra_path, k, f"xrloc demo takes only {', '.join(EXTRA_TABLES)} from --config "
                                                 "(the rest is the emulated hardware's)")
        doc.update(extra)
        path = extra_path
    if getattr(args, "mqtt", None):
        doc["mqtt"] = {**doc.get("mqtt", {}), "url": args.mqtt}
    if getattr(args, "module", None):
        doc["mqtt"] = {**doc.get("mqtt", {}), "module": args.module}
    return config_from_mapping(doc, path)


def _port(args: argparse.Namespace) -> int:
    """The asked port; without ``--port``, 8000 unless something already listens there."""
    if args.port is not None:
        return args.port
    with socket.socket() as s:
        try:
            s.bind((args.host, DEFAULT_PORT))
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                raise
            print(f"xrloc demo: port {DEFAULT_PORT} is taken, using a free one", flush=True)
            return 0
    return DEFAULT_PORT


TruthSource = Callable[[], list[tuple[str, tuple[float, float, float]]]]
"""``source() -> [(tag, (x, y, z)), ...]``: where each tag really is now (metres)."""


class TruthCache:
    """Latest true position per tag (EUI-64 text), fed by the emulator's ground truth (a
    ``BlinkTruth`` or a ``TruthPoint``: ``eui`` and ``position``); a TruthSource."""

    def __init__(self) -> None:
        self.latest: dict[str, tuple[float, float, float]] = {}

    def record(self, truth: Any) -> None:
        p = truth.position
        self.latest[f"{truth.eui:016x}"] = (float(p[0]), float(p[1]), float(p[2]))

    def __call__(self) -> list[tuple[str, tuple[float, float, float]]]:
        return list(self.latest.items())


def serve_truth(daemon: Daemon, source: TruthSource, period_s: float = TRUTH_PERIOD_S) -> None:
    """Offer ground truth on ``daemon``'s stream: the ``truth`` feature, and ``truth`` messages from
    ``source`` every ``period_s`` to the clients that asked for them (``?truth=1``). Call before
    :meth:`Daemon.start`; the loop is one of the daemon's (a failing step is counted, it carries on)."""
    daemon.stream.features.append("truth")

    def publish() -> None:
        if not daemon.hub.wants_truth:
            return
        t_us = daemon.pipeline.server_time_us()
        for tag, pos in source():
            daemon.hub.publish("truth", tag, truth_message(tag, t_us, pos))

    daemon.every("truth-stream", period_s, publish)


async def demo(args: argparse.Namespace, on_ready=None, stop: asyncio.Event | None = None) -> int:
    """Run the demo until SIGINT/SIGTERM (or ``stop``); ``on_ready(daemon, emulator)`` once serving.
    Returns the exit status (as ``xrloc serve``: 1 when an essential task of the daemon ended);
    raises :class:`EmulatorExited` when the emulator process ends on its own."""
    run_dir = tempfile.mkdtemp(prefix="xrloc-demo-")
    state_dir = args.state_dir or os.path.join(run_dir, "state")
    reports = getattr(args, "reports", "compact")
    script = getattr(args, "script", None)
    scenario: dict[str, Any] = {"n_tags": args.tags, "rate_hz": args.rate, "seed": args.seed,
                                "trajectory": "script" if script else args.trajectory,
                                "address_bits": 16 if reports == "extended" else 8}
    if script:
        scenario["script_path"] = os.path.abspath(script)
    spec = ProcessSpec(scenario=scenario,
                       realistic=bool(getattr(args, "realistic", False)), run_dir=run_dir, reports=reports,
                       min_id=getattr(args, "min_id", 0), framing=getattr(args, "framing", "plain"),
                       server_host=args.host, server_port=_port(args), state_dir=state_dir)
    emu = EmulatorProcess(spec)
    truth = TruthCache()
    emu.add_truth_callback(truth.record)
    stop = asyncio.Event() if stop is None else stop
    try:
        await emu.start()
        emu.exited.add_done_callback(lambda _: stop.set())  # an emulator that ends stops the demo
        config = demo_config(emu.config_path, args)  # XRLOC_API_TOKEN applies here as in serve
        if args.dispatch:
            config = dataclasses.replace(config, server=dataclasses.replace(config.server, dispatch=args.dispatch))
        daemon = Daemon(config, seed=args.seed)
        serve_truth(daemon, truth)
        print("xrloc demo: starting (a first run compiles the filter kernels: up to a minute)", flush=True)

        def ready(d: Daemon) -> None:
            token = " (writes need the XRLOC_API_TOKEN bearer token)" if os.environ.get(TOKEN_ENV) else ""
            print(f"xrloc demo: {len(emu.tags)} emulated tags at {args.rate:g} Hz (emulator: pid {emu.pid})\n"
                  f"  viewer   {d.url}\n  API docs {d.url}docs\n  stream   {d.url.replace('http', 'ws')}v1/stream"
                  f"{token}" + (f"\n  mqtt     {d.mqtt.settings.url} as {d.mqtt.settings.topic('')}"
                                if d.mqtt is not None else "") + "\nCtrl-C to stop.", flush=True)
            if spec.realistic:
                start_walkthrough(d, emu)
            if on_ready is not None:
                on_ready(d, emu)

        code = await run_until_signalled(daemon, ready, stop)
        if emu.failure is not None:
            raise EmulatorExited(emu.failure)
        return code
    finally:
        await emu.stop()
        shutil.rmtree(run_dir, ignore_errors=True)  # links and config; --state-dir lives elsewhere


def run(args: argparse.Namespace) -> int:
    _check(args)
    try:
        code = asyncio.run(demo(args))
    except (OSError, EmulatorExited) as exc:
        print(f"xrloc demo: {exc}", file=sys.stderr)
        return 1
    print("xrloc demo: stopped" if code == 0 else "xrloc demo: failed (see the log above)", flush=True)
    return code
