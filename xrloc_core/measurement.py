"""Measurement and fix records, and their JSON Lines form (the ``xrloc replay`` contract).

A measurement is one blink as the receivers saw it::

    {"tag": "t1", "seq": 17, "t": 12.34, "toa": [6 numbers or null], "phase": [6 numbers or null]}

``t`` in seconds (any epoch, increasing per tag), ``toa`` per receiver in seconds on the receivers'
shared time base (any common offset), ``phase`` per receiver in radians (any common offset, any wrap),
``null`` where a receiver missed the blink. Unknown extra fields are ignored (``point`` is kept for
calibration input). A fix is the filter's answer for one blink::

    {"tag": "t1", "seq": 17, "t": 12.34, "x": 1.512, "y": 2.003, "z": 0.0,
     "vx": 0.1, "vy": 0.0, "cov": [[.., ..], [.., ..]], "state": "tracking", "p_static": 0.02}

``p_static`` is the filter's probability that the tag is standing still.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator, TextIO

import numpy as np

from .errors import MeasurementError

STATES = ("converging", "tracking", "lost")

MAX_TOA_SPREAD_S = 1e-6
"""Largest TOA spread across the receivers of one blink that is accepted: 300 m of path, far beyond
any module (1 m aperture: 3.3 ns, plus nanoseconds of cable offsets). A larger spread means the
TOAs are not in seconds (nanoseconds, ticks) or the reports of different blinks were mixed."""


@dataclass(frozen=True, eq=False)
class Measurement:
    """One blink: ``toa`` and ``phase`` are float64 arrays (N,), NaN where a receiver missed it."""

    tag: str
    seq: int
    t: float
    toa: np.ndarray
    phase: np.ndarray
    point: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_toa(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.toa)))

    @property
    def n_phase(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.phase)))

    def to_json(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "tag": self.tag, "seq": self.seq, "t": self.t,
            "toa": [None if not math.isfinite(v) else float(v) for v in self.toa],
            "phase": [None if not math.isfinite(v) else float(v) for v in self.phase],
        }
        if self.point is not None:
            doc["point"] = self.point
        return doc


@dataclass(frozen=True)
class Fix:
    """A position estimate for one blink: metres, m/s, 2x2 covariance (m^2) of (x, y), and the
    probability ``p_static`` that the tag stands still (0 from a source that does not estimate it)."""

    tag: str
    seq: int
    t: float
    x: float
    y: float
    z: float
    vx: float
    vy: float
    cov: tuple[tuple[float, float], tuple[float, float]]
    state: str
    p_static: float = 0.0

    def to_json(self) -> dict[str, Any]:
        r = lambda v: round(float(v), 6)  # micrometres are below any meaningful precision
        return {
            "tag": self.tag, "seq": self.seq, "t": self.t,
            "x": r(self.x), "y": r(self.y), "z": r(self.z), "vx": r(self.vx), "vy": r(self.vy),
            "cov": [[float(f"{c:.6g}") for c in row] for row in self.cov],
            "state": self.state, "p_static": round(float(self.p_static), 4),
        }


def _channel(doc: dict[str, Any], key: str, n: int | None, line: int | None) -> tuple[np.ndarray, bool]:
    """The channel ``key`` as float64 (NaN for null) and whether every receiver has a value."""
    if key not in doc:
        raise MeasurementError(f"missing field {key!r}", line)
    raw = doc[key]
    if not isinstance(raw, list):
        raise MeasurementError(f"{key!r} must be a list of numbers or null", line)
    if n is not None and len(raw) != n:
        raise MeasurementError(f"{key!r} has {len(raw)} entries, the array has {n} receivers", line)
    # What every writer of this format emits, and the fast way in: finite floats only (JSON gives
    # no NaN here, and an overflowing literal such as 1e999 is infinite, so the check stays).
    if all(type(v) is float for v in raw) and all(map(math.isfinite, raw)):
        return np.array(raw, dtype=np.float64), True
    out = np.empty(len(raw), dtype=np.float64)
    for i, v in enumerate(raw):
        if v is None:
            out[i] = np.nan
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MeasurementError(f"{key}[{i}] must be a finite number or null, got {v!r}", line)
        else:
            out[i] = float(v)
    return out, False


def measurement_from_json(doc: Any, n_receivers: int | None = None, line: int | None = None) -> Measurement:
    """Validate one decoded JSON object; raises :class:`MeasurementError` with the reason."""
    if not isinstance(doc, dict):
        raise MeasurementError("expected a JSON object", line)
    tag = doc.get("tag")
    if isinstance(tag, bool) or not isinstance(tag, (str, int)) or tag == "":
        raise MeasurementError("'tag' must be a non-empty string", line)
    seq = doc.get("seq")
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise MeasurementError(f"'seq' must be a non-negative integer, got {seq!r}", line)
    if "t" not in doc:
        raise MeasurementError("missing field 't'", line)
    t = doc["t"]
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t):
        raise MeasurementError(f"'t' must be a finite number of seconds, got {t!r}", line)
    toa, complete = _channel(doc, "toa", n_receivers, line)
    phase, _ = _channel(doc, "phase", len(toa), line)
    raw = doc["toa"] if complete else toa[np.isfinite(toa)].tolist()
    spread = max(raw) - min(raw) if len(raw) > 1 else 0.0
    if spread > MAX_TOA_SPREAD_S:
        raise MeasurementError(
            f"'toa' values span {spread:.3g} s across receivers, more than one "
            f"blink can ({MAX_TOA_SPREAD_S:g} s): give TOAs in seconds", line)
    point = doc.get("point")
    if point is not None and not isinstance(point, str):
        raise MeasurementError("'point' must be a string", line)
    return Measurement(str(tag), seq, float(t), toa, phase, point)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
"""One decoder for every line (``json.loads`` with an option builds a new one each call)."""


def parse_measurement(text: str, n_receivers: int | None = None, line: int | None = None, *,
                      loads: Callable[[str], Any] | None = None) -> Measurement:
    """Parse one JSONL line (NaN and Infinity literals are rejected). ``loads`` replaces the standard
    library's decoder (``xrloc replay`` passes orjson's, whose errors are ``json.JSONDecodeError``s)."""
    try:
        doc = (loads or _DECODER.decode)(text)
    except json.JSONDecodeError as exc:
        raise MeasurementError(f"not valid JSON: {exc.msg} at column {exc.colno}", line) from None
    except (ValueError, RecursionError) as exc:
        raise MeasurementError(f"not valid JSON: {exc}", line) from None
    return measurement_from_json(doc, n_receivers, line)


def read_measurements(stream: Iterable[str], n_receivers: int | None = None, *,
                      skip_bad: bool = False, errors: list[MeasurementError] | None = None,
                      loads: Callable[[str], Any] | None = None) -> Iterator[Measurement]:
    """Yield measurements from JSONL text lines; blank lines are ignored.

    Without ``skip_bad`` the first malformed line raises :class:`MeasurementError` (with its
    1-based line number); with it, bad lines are appended to ``errors`` (if given) and skipped.
    ``loads``: as in :func:`parse_measurement`.
    """
    for lineno, text in enumerate(stream, start=1):
        if not text.strip():
            continue
        try:
            yield parse_measurement(text, n_receivers, lineno, loads=loads)
        except MeasurementError as exc:
            if not skip_bad:
                raise
            if errors is not None:
                errors.append(exc)


COMPACT_JSON = json.JSONEncoder(separators=(",", ":"))
"""The encoder of every JSONL line written (``json.dumps`` with an option builds a new one each call)."""


def write_jsonl(records: Iterable[Fix | Measurement], out: TextIO) -> int:
    """Write records as compact JSON lines; returns the count."""
    n = 0
    encode = COMPACT_JSON.encode
    for r in records:
        out.write(encode(r.to_json()) + "\n")
        n += 1
    return n
