"""``xrloc calibrate``: fit the receivers' hardware biases from blinks at surveyed points.

    xrloc calibrate --array ARRAY.toml --input CAL.jsonl --points POINTS.toml --output CAL.toml

``CAL.jsonl`` holds measurement lines as ``xrloc replay`` reads them, each with an extra
``"point": "<name>"`` naming where the tag was held; ``POINTS.toml`` is a ``[points]`` table of
``name = [x, y, z]`` in metres (array frame). The residuals and the expected accuracy go to stdout,
the calibration to ``--output`` (:mod:`xrloc_core.files`: atomically for a regular or new file, in
place for a FIFO or a device, through a symlink to its target). Unusable input stops with a message saying what
to change (exit status 2); nothing is written then.
"""

from __future__ import annotations

import argparse
import sys

from xrloc_core.calibration import (SURVEY_SIGMA_M, calibration_report, points_from_mapping, samples_from_measurements,
                                    save_calibration, solve_calibration)
from xrloc_core.errors import XrlocError
from xrloc_core.geometry import load_setup, load_toml
from xrloc_core.measurement import MeasurementError, read_measurements


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--array", required=True, metavar="ARRAY.toml", help="array, room and noise tables")
    p.add_argument("--input", required=True, metavar="CAL.jsonl",
                   help="blinks at the surveyed points, one per line with a \"point\" field ('-': stdin)")
    p.add_argument("--points", required=True, metavar="POINTS.toml", help="[points] name = [x, y, z] in metres")
    p.add_argument("--output", required=True, metavar="CAL.toml", help="calibration file to write")
    p.add_argument("--reference", type=int, default=None, metavar="I",
                   help="reference receiver (default: the one nearest the array centre)")
    p.add_argument("--survey-sigma-mm", type=float, default=None, metavar="MM",
                   help="uncertainty of the surveyed positions (default 1 mm)")
    p.add_argument("--skip-bad", action="store_true", help="count and skip malformed lines instead of stopping")


def run(args: argparse.Namespace) -> int:
    setup = load_setup(args.array)
    points = points_from_mapping(load_toml(args.points), setup.room.tag_z, args.points)
    bad: list[MeasurementError] = []
    if args.input == "-":
        meas = list(read_measurements(sys.stdin, setup.array.n, skip_bad=args.skip_bad, errors=bad))
    else:
        try:
            fh = open(args.input, "r", encoding="utf-8")
        except OSError as exc:
            raise XrlocError(f"cannot open {args.input}: {exc.strerror}") from None
        with fh:
            try:
                meas = list(read_measurements(fh, setup.array.n, skip_bad=args.skip_bad, errors=bad))
            except MeasurementError as exc:
                raise MeasurementError(f"{args.input}: {exc}") from None
    if bad:
        print(f"xrloc calibrate: skipped {len(bad)} malformed line(s); first: {bad[0]}", file=sys.stderr)
    unlabelled = sum(m.point is None for m in meas)
    if unlabelled:
        print(f"xrloc calibrate: ignored {unlabelled} blink(s) without a \"point\" field", file=sys.stderr)
    samples = samples_from_measurements(meas, points, setup.array.n)
    survey = SURVEY_SIGMA_M if args.survey_sigma_mm is None else args.survey_sigma_mm * 1e-3
    cal = solve_calibration(setup, samples, reference=args.reference, survey_sigma_m=survey)
    try:
        save_calibration(args.output, cal)
    except OSError as exc:
        raise XrlocError(f"cannot write {args.output}: {exc.strerror}") from None
    print(calibration_report(cal))
    print(f"\nwrote {args.output}")
    return 0
