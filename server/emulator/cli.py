"""``xrloc emulate``: run the hardware emulator on pseudo-terminals until interrupted.

Prints the six receivers' and the gateway's device paths (and their stable symlinks), writes a ready
daemon config into the run directory, and serves the ground truth as JSON lines over TCP.
Faults are scheduled with ``--fault KIND[:RX]@START[+DURATION][=VALUE]`` (seconds from start):

    vanish:2@5+3        receiver 2 disappears at 5 s and returns 3 s later
    silence:1@2+4       receiver 1 stays open but reports nothing from 2 s to 6 s
    noise:0@1=2000      receiver 0 gets 2000 random bytes/s between frames from 1 s on
    flips:3@0+10=0.001  receiver 3 flips a bit in 0.1 % of its bytes for 10 s
    gateway@10+5        the gateway stops answering from 10 s to 15 s
"""

from __future__ import annotations

import argparse
import asyncio
import json
import re
import signal
from dataclasses import dataclass

from xrloc_core.errors import XrlocError
from xrloc_core.sim.scenario import Scenario, max_tags, room_config

from .emulator import Emulator, EmulatorOptions, format_paths
from .firmware import FRAMINGS

FAULT_KINDS = ("vanish", "silence", "noise", "flips", "gateway")
_FAULT_RE = re.compile(r"^(?P<kind>[a-z]+)(?::(?P<rx>\d+))?@(?P<start>[0-9.]+)(?:\+(?P<dur>[0-9.]+))?"
                       r"(?:=(?P<value>[0-9.eE+-]+))?$")


class UsageError(XrlocError):
    """A command-line option of ``xrloc emulate`` is wrong; the message starts with the option."""


@dataclass(frozen=True)
class FaultSpec:
    """A scheduled fault: ``kind`` on receiver ``rx`` at ``start_s`` for ``duration_s`` (``None``: to the
    end), with ``value`` (bytes/s for noise, probability per byte for flips)."""

    kind: str
    rx: int | None
    start_s: float
    duration_s: float | None
    value: float | None


def parse_fault(text: str) -> FaultSpec:
    """Parse one ``--fault`` argument; raises ``ValueError`` saying what is expected."""
    m = _FAULT_RE.match(text.strip())
    if m is None or m["kind"] not in FAULT_KINDS:
        raise ValueError(f"expected KIND[:RX]@START[+DURATION][=VALUE] with KIND one of "
                         f"{', '.join(FAULT_KINDS)}")
    kind = m["kind"]
    rx = int(m["rx"]) if m["rx"] is not None else None
    if (kind == "gateway") != (rx is None):
        hint = "the gateway takes no receiver" if kind == "gateway" else f"name a receiver, e.g. {kind}:2@5"
        raise ValueError(hint)
    value = float(m["value"]) if m["value"] is not None else None
    if kind in ("noise", "flips") and value is None:
        raise ValueError(f"{kind} needs =VALUE ({'bytes/s' if kind == 'noise' else 'probability'})")
    if kind in ("silence", "gateway") and m["dur"] is None:
        raise ValueError(f"{kind} needs +DURATION")
    return FaultSpec(kind, rx, float(m["start"]), float(m["dur"]) if m["dur"] is not None else None, value)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = __doc__.split("\n\n", 1)[1]
    g = parser.add_argument_group("room")
    g.add_argument("--tags", type=int, default=3, help="number of tags (default 3)")
    g.add_argument("--rate", type=float, default=100.0, help="blink rate per tag, Hz (default 100)")
    g.add_argument("--trajectory", choices=("static", "walk", "figure8"), default="walk")
    g.add_argument("--script", metavar="FILE", help="waypoints per tag (JSONL or CSV tag,t,x,y); overrides --tags")
    g.add_argument("--bias", action=argparse.BooleanOptionalAction, default=False,
                   help="hardware phase/TOA biases as on real receivers (default off: the daemon then "
                        "needs no calibration)")
    g.add_argument("--noise-scale", type=float, default=1.0, help="multiply the paper's noise (default 1)")
    g.add_argument("--nlos", type=float, default=0.0, metavar="P", help="NLOS probability per receiver and blink")
    g.add_argument("--miss", type=float, default=0.0, metavar="P", help="missed-blink probability per receiver")
    g.add_argument("--multipath", type=float, default=None, metavar="M",
                   help="reflector this far (m) below the antennas merges with the first path")
    g.add_argument("--mac", action=argparse.BooleanOptionalAction, default=True,
                   help="tags join over LoRa and follow slots (default on; without a controller they "
                        "blink unscheduled)")
    g.add_argument("--capture-db", type=float, default=None, help="capture margin for colliding blinks (default: both lost)")
    g.add_argument("--lora-loss", type=float, default=0.0, metavar="P", help="LoRa packet loss probability")
    g.add_argument("--rx-clock-start", type=float, default=0.0, metavar="S",
                   help="receivers' clock at start (17.1 to cross the 40-bit wrap after 0.1 s)")
    g.add_argument("--seed", type=int, default=0)
    o = parser.add_argument_group("output")
    o.add_argument("--reports", choices=("compact", "extended", "full"), default="compact",
                   help="compact (13 B, 8-bit tag addresses: up to 254 tags), extended (14 B, 16-bit "
                        "addresses: up to 1000 tags) or full (183 B diagnostic, one tag)")
    o.add_argument("--min-id", default="0", metavar="N[,N...]",
                   help="MIN application id of the receivers' reports, 0..63 (default 0); a comma list "
                        "gives one per receiver")
    o.add_argument("--framing", default="plain", metavar="F[,F...]",
                   help="plain MIN frames, or transport: T-MIN (ACKed, 16-frame window); a comma list "
                        "gives one per receiver (default plain)")
    o.add_argument("--dir", metavar="DIR", help="run directory for symlinks and config (default: a temp dir)")
    o.add_argument("--truth-port", type=int, default=0, help="ground-truth TCP port (0: any free, -1: none)")
    o.add_argument("--server-port", type=int, default=8000, help="daemon port written into the config")
    o.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run until ^C)")
    o.add_argument("--fault", action="append", default=[], metavar="SPEC", help="schedule a fault (see below)")
    o.add_argument("--status-every", type=float, default=0.0, metavar="S", help="print counters every S seconds")


def schedule_faults(emu, faults: list[FaultSpec]) -> None:
    """Arm ``faults`` on a started :class:`~server.emulator.Emulator` (times from now)."""
    for f in faults:
        if f.rx is not None:
            emu.check_receiver(f.rx)
    for f in faults:
        if f.kind == "vanish":
            emu.call_later(f.start_s, emu.vanish, f.rx, f.duration_s)
        elif f.kind == "silence":
            emu.call_later(f.start_s, emu.silence, f.rx, f.duration_s)
        elif f.kind == "gateway":
            emu.call_later(f.start_s, emu.mute_gateway, f.duration_s)
        else:
            setter = emu.line_noise if f.kind == "noise" else emu.bit_flips
            emu.call_later(f.start_s, setter, f.rx, f.value)
            if f.duration_s is not None:
                emu.call_later(f.start_s + f.duration_s, setter, f.rx, 0.0)


def _list_option(flag: str, text: str, kind, ok, expected: str, n: int):
    """``5`` -> 5, ``0,5,0,5,0,5`` -> (0, 5, 0, 5, 0, 5); a bad value is a :class:`UsageError` naming
    ``flag`` and what it expects."""
    try:
        parts = [kind(p.strip()) for p in str(text).split(",")]
    except ValueError:
        parts = []
    if not parts or not all(ok(p) for p in parts) or len(parts) not in (1, n):
        raise UsageError(f"{flag} {text}: expected {expected}, or {n} of them separated by commas (one per "
                         f"receiver)")
    return parts[0] if len(parts) == 1 else tuple(parts)


def run(args: argparse.Namespace) -> int:
    if not args.script:
        most = max_tags(16 if args.reports == "extended" else 8)
        if not 1 <= args.tags <= most:
            hint = " (--reports extended carries 16-bit addresses: up to 1000)" if most < 1000 else ""
            raise UsageError(f"--tags {args.tags}: must be 1..{most} with {args.reports} reports{hint}")
    faults = []
    for text in args.fault:
        try:
            faults.append(parse_fault(text))
        except ValueError as exc:
            raise UsageError(f"--fault {text}: {exc}") from None
    try:
        scenario = Scenario(n_tags=args.tags, rate_hz=args.rate,
                            trajectory="script" if args.script else args.trajectory, script_path=args.script,
                            bias=args.bias, noise_scale=args.noise_scale, nlos_prob=args.nlos, miss_prob=args.miss,
                            multipath_plane_m=args.multipath, mac=args.mac, capture_db=args.capture_db,
                            lora_loss_prob=args.lora_loss, rx_clock_start_s=args.rx_clock_start, seed=args.seed,
                            address_bits=16 if args.reports == "extended" else 8)
        # Built here, before any terminal is opened: a bad script is refused with nothing to undo.
        room = room_config(scenario)
        n = scenario.setup.array.n
        min_id = _list_option("--min-id", args.min_id, int, lambda v: 0 <= v <= 63, "a MIN id 0..63", n)
        framing = _list_option("--framing", args.framing, str, lambda v: v in FRAMINGS,
                               f"one of {', '.join(FRAMINGS)}", n)
        options = EmulatorOptions(scenario, run_dir=args.dir, reports=args.reports, min_id=min_id, framing=framing,
                                  truth_port=None if args.truth_port < 0 else args.truth_port,
                                  server_port=args.server_port)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    n = scenario.setup.array.n
    for text, f in zip(args.fault, faults):
        if f.rx is not None and not 0 <= f.rx < n:
            raise UsageError(f"--fault {text}: receivers are numbered 0..{n - 1}")

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with Emulator(options, room=room) as emu:
            schedule_faults(emu, faults)
            print(format_paths(emu), flush=True)
            print(f"\nxrloc serve --config {emu.config_path}", flush=True)
            if args.duration > 0:
                loop.call_later(args.duration, stop.set)
            if args.status_every > 0:
                async def report() -> None:
                    while True:
                        await asyncio.sleep(args.status_every)
                        print(json.dumps(emu.status(), separators=(",", ":")), flush=True)
                task = loop.create_task(report(), name="emulator-status")
            else:
                task = None
            waiter = loop.create_task(stop.wait(), name="emulator-stop")
            player = loop.create_task(emu.wait(), name="emulator-wait")
            await asyncio.wait([waiter, player], return_when=asyncio.FIRST_COMPLETED)
            waiter.cancel()
            if task is not None:
                task.cancel()
            if player.done():
                player.result()  # the play loop failed: let its exception out
            else:
                player.cancel()

    asyncio.run(main())
    return 0
