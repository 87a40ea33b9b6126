"""The ``xrloc`` command line. Each subcommand lives in its own module exposing
``configure(parser)`` and ``run(args) -> int``, and only the chosen one is imported: ``xrloc replay``
never loads the web stack, ``xrloc serve`` never loads the emulator or the benches.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys

from xrloc_core import __version__
from xrloc_core.errors import XrlocError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "replay": ("server.replay", "localize recorded measurements (JSONL in, fixes JSONL out)"),
    "calibrate": ("server.calibrate", "fit hardware biases from blinks at surveyed points"),
    "emulate": ("server.emulator.cli", "run the hardware emulator on pseudo-terminals"),
    "serve": ("server.serve", "run the localization daemon"),
    "demo": ("server.demo", "run the whole system on the emulator, with a web viewer"),
    "hub": ("server.hub", "merge several modules from an MQTT broker into one site stream"),
    "bench": ("server.bench", "measure speed and capacity: core, wire, e2e, stream, mac, hub, ..."),
    "eval": ("server.eval", "the paper's evaluation in simulation, beside its figures and the bound"),
}


SERVICES = frozenset({"serve", "demo"})
"""Commands that run as a service: a SIGTERM before their main loop handles signals (while the web
stack and numba load) is a clean stop, exit status 0, as it is later."""


def _stopped_early(signum: int, frame: object) -> None:
    raise SystemExit(0)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; only the chosen subcommand's module is imported (start-up stays fast)."""
    argv = sys.argv[1:] if argv is None else argv
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = argparse.ArgumentParser(prog="xrloc", description="Real-time UWB localization server (XRLoc).")
    parser.add_argument("--version", action="version", version=f"xrloc {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (modname, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(modname)
            module.configure(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    chosen = next((a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")), None)
    if chosen not in SERVICES:
        return _main(argv)
    previous = signal.signal(signal.SIGTERM, _stopped_early)
    try:
        return _main(argv)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(argv: list[str] | None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except XrlocError as exc:
        print(f"xrloc {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
