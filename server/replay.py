"""``xrloc replay``: localize recorded measurements offline.

    xrloc replay --array ARRAY.toml [--calibration CAL.toml] --input MEAS.jsonl --output FIXES.jsonl

``-`` stands for stdin / stdout. Every fix carries ``p_static``; at the end one line per tag on
stderr gives the filter's noise estimate (as multiples of the declared ``[noise]``) and re-seeds.
An output file is written to a temporary name beside it and renamed into place when the run
succeeds, so a failed run never leaves a half-written FIXES.jsonl; a FIFO or a device
(``/dev/null``) is written in place, and a symlink's target is what gets written
(:mod:`xrloc_core.files`). Each tag in the input gets its own filter, created in order of first
appearance and seeded from ``--seed`` and that order, so a replay is reproducible. A malformed line stops
the run with its line number and the reason (exit status 2) unless ``--skip-bad`` is given, in which
case bad lines are counted, reported on stderr, and skipped.

Lines are parsed and fixes written with orjson (about 4 and 1 us a line, against 14 and 12 us for
the standard library); each parsed line is checked as :func:`xrloc_core.measurement.read_measurements`
checks it.
The filter (numba) is imported inside :func:`run`, so that ``--help`` and usage errors answer at once.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import IO, Iterator

import orjson

from xrloc_core.calibration import load_calibration
from xrloc_core.errors import XrlocError
from xrloc_core.files import open_output
from xrloc_core.geometry import load_setup
from xrloc_core.measurement import MeasurementError, read_measurements


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--array", required=True, metavar="ARRAY.toml", help="array, room and noise tables")
    p.add_argument("--calibration", metavar="CAL.toml", help="hardware-bias calibration for this array")
    p.add_argument("--input", required=True, metavar="MEAS.jsonl", help="measurements, one blink per line ('-': stdin)")
    p.add_argument("--output", required=True, metavar="FIXES.jsonl", help="fixes, one per line ('-': stdout)")
    p.add_argument("--skip-bad", action="store_true", help="count and skip malformed lines instead of stopping")
    p.add_argument("--seed", type=int, default=0, help="base seed of the per-tag filters (default 0)")


@contextlib.contextmanager
def _open(path: str, mode: str) -> Iterator[IO[str]]:
    """``path`` for reading, or for writing through :func:`xrloc_core.files.open_output` (atomic for a
    regular or new file, in place for a FIFO or a device); ``-`` is stdin / stdout."""
    if path == "-" and "r" in mode:
        yield sys.stdin
        return
    try:
        cm = open(path, "r", encoding="utf-8") if "r" in mode else open_output(path)
        fh = cm.__enter__()
    except OSError as exc:
        raise XrlocError(f"cannot open {path}: {exc.strerror}") from None
    with contextlib.ExitStack() as stack:
        stack.push(cm.__exit__)
        yield fh


def tag_seed(base: int, order: int) -> int:
    """Seed of the ``order``-th tag's filter (0-based order of first appearance)."""
    return (base * 1_000_003 + order) % (1 << 63)


def run(args: argparse.Namespace) -> int:
    from xrloc_core.filter import TagFilter  # numba: loaded only to localize (see the module docstring)

    setup = load_setup(args.array)
    bias = None
    if args.calibration:
        bias = load_calibration(args.calibration, setup.array)

    filters: dict[str, TagFilter] = {}
    bad: list[MeasurementError] = []
    dumps = orjson.dumps
    with _open(args.input, "r") as src, _open(args.output, "w") as dst:
        line_flush = dst is sys.stdout or not dst.seekable()  # a pipe's reader wants each fix as it comes
        write = dst.write
        for m in read_measurements(src, setup.array.n, skip_bad=args.skip_bad, errors=bad, loads=orjson.loads):
            f = filters.get(m.tag)
            if f is None:
                f = filters[m.tag] = TagFilter(setup, bias=bias, seed=tag_seed(args.seed, len(filters)), tag=m.tag)
            fix = f.update(m)
            if fix is None:
                continue
            write(dumps(fix.to_json(), option=orjson.OPT_APPEND_NEWLINE).decode())
            if line_flush:
                dst.flush()
    if bad:
        print(f"xrloc replay: skipped {len(bad)} malformed line(s); first: {bad[0]}", file=sys.stderr)
    for tag, f in filters.items():
        st, sp = f.noise_scale
        print(f"xrloc replay: tag {tag}: state {f.state}, noise estimate {st:.2f}x TDoA, {sp:.2f}x PDoA of the "
              f"declared [noise] (from {f.noise_blinks} converged blinks), {f.reseeds} re-seed(s)", file=sys.stderr)
    return 0
