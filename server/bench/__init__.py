"""``xrloc bench core|wire|e2e|soak|emulator|replay|mac|stream|hub``: speed measurements that print figures (never assertions).

Each benchmark is a module of this package with ``configure(parser)`` and ``run(args) -> int``;
one that is not part of this build is left out of the choices. ``configure`` imports every bench
module, so each imports what it measures inside its functions: ``xrloc bench wire`` does not wait
for numba to load the filter kernels (0.7 s from a warm cache, minutes from a cold one), nor for the
emulator and the WebSocket client that only ``e2e`` needs.

Nothing of the daemon's production path imports this package (a test checks ``xrloc serve``'s
modules); ``e2e`` runs the daemon as a separate ``xrloc serve`` process.
"""

from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "core": ("server.bench.core", "particle filter: update latency, numpy reference, throughput, memory"),
    "wire": ("server.bench.wire", "MIN and report decoding, blink assembly throughput"),
    "e2e": ("server.bench.e2e", "end to end on the emulator: latency, CPU by stage, 4 and 16 clients"),
    "soak": ("server.bench.soak", "the demo load for minutes: memory, latency and loop lag minute by minute"),
    "emulator": ("server.bench.emulator", "the emulator's room: CPU per simulated second, beside the numpy physics"),
    "replay": ("server.bench.replay", "xrloc replay: fixes per second, whole process and steady state, beside the filter"),
    "mac": ("server.bench.mac", "MAC simulation: blink success and onboarding, with and without the MAC"),
    "stream": ("server.bench.stream", "the stream: encode + send cost, 16-client fan-out, slow clients, clock sync"),
    "hub": ("server.bench.hub", "two modules on a broker and a hub: added latency, broker messages/s, hub CPU"),
}


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (modname, help_text) in BENCHES.items():
        try:
            module = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name is not None and modname.startswith(exc.name):
                continue  # this benchmark is not part of the build
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.configure(p)
        p.set_defaults(_bench_run=module.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
