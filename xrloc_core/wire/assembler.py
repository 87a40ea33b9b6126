"""Blink assembly: the six receivers' reports of one blink become one :class:`Measurement`.

Reports are grouped by (tag address, sequence number). The 8-bit sequence is unwrapped per tag into a
monotone integer: a step of up to :data:`SEQ_BACK_WINDOW` backwards is a late or out-of-order report,
anything else is the tag moving on (possibly after blinks nobody heard). A blink is emitted

* as soon as every receiver currently alive *for that tag* has reported (the usual case), or
* at its deadline, :attr:`BlinkAssembler.timeout_s` after its first report, with the receivers
  that did report (NaN for the others), or
* when a newer blink of the same tag is emitted (per-tag output stays in sequence order).

A receiver becomes dead for a tag after it missed :attr:`BlinkAssembler.dead_after` of that tag's
blinks in a row, or for all tags at once through :meth:`BlinkAssembler.receiver_lost` (its port
closed); one report from it brings it back, even a late one. So a silent receiver costs a timeout on
a few blinks, not on every fix, and a receiver that fell behind once is waited for again. Reports for a
blink already emitted are counted as late and dropped.

The emitted measurement carries the module time base: ``toa`` (N,) seconds from the shared
:class:`StampUnwrapper`, ``t`` the earliest ``toa`` of the blink. ``extra`` holds the host side:
``arrival_s`` (arrival of the report that completed or last joined the blink, the caller's clock),
``first_arrival_s``, ``emitted_s``, ``reason`` ("complete", "alive", "timeout", "flush",
"overflow"), and, for full diagnostic reports, ``rx_power_dbm`` / ``fp_power_dbm`` / ``los`` lists
(None where unknown).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, fields
from typing import Callable, Protocol

import numpy as np

from ..constants import DW_TICK_S
from ..measurement import Measurement
from .dw1000 import FullReport, StampUnwrapper

ASSEMBLY_TIMEOUT_S = 0.005
"""Wait for stragglers: USB full-speed CDC delivers within 1-2 ms frames, plus host scheduling
jitter; 5 ms is still half the 10 ms blink period of a 100 Hz tag."""
DEAD_AFTER_MISSES = 3
"""Consecutive misses before a receiver stops being waited for (one miss is ordinary blockage)."""
SEQ_BACK_WINDOW = 16
"""Largest backwards sequence step read as a late report; the timeout spans at most a few blinks."""
MAX_PENDING = 4096
"""Open blinks kept at most (about 4 s of the full 1000 blinks/s): bounds memory on a junk stream."""

_NAN = math.nan
_new_object = object.__new__
_MEASUREMENT_DIRECT = [f.name for f in fields(Measurement)] == ["tag", "seq", "t", "toa", "phase", "point", "extra"]
"""A measurement is a frozen dataclass without checks: one is made per blink by filling its
``__dict__`` (0.3 us) instead of through ``__init__`` (1.5 us, seven ``object.__setattr__``)."""


class Report(Protocol):
    tag: int
    seq: int
    rx_stamp: int

    @property
    def phase(self) -> float: ...


@dataclass
class AssemblerStats:
    reports: int = 0
    emitted: int = 0
    complete: int = 0
    """Blinks every receiver of the array reported."""
    partial: int = 0
    """Blinks emitted with receivers missing (for any reason below)."""
    early: int = 0
    """Partial blinks emitted before their deadline because the missing receivers were dead."""
    timeouts: int = 0
    flushed: int = 0
    overflow: int = 0
    duplicates: int = 0
    late: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _Blink:
    __slots__ = ("tag", "useq", "toa", "phase", "mask", "first_s", "last_s", "deadline", "done", "full")

    def __init__(self, tag: int, useq: int, n: int, now_s: float, deadline: float) -> None:
        self.tag = tag
        self.useq = useq
        self.toa = [_NAN] * n
        self.phase = [_NAN] * n
        self.mask = 0
        self.first_s = now_s
        self.last_s = now_s
        self.deadline = deadline
        self.done = False
        self.full: dict[int, FullReport] | None = None


class _Tag:
    __slots__ = ("hi", "hi_raw", "emitted", "alive", "misses", "missed", "open")

    def __init__(self, raw: int, all_mask: int, n: int) -> None:
        self.hi = raw
        self.hi_raw = raw
        self.emitted = -1
        self.alive = all_mask
        self.misses = [0] * n
        self.missed = False
        self.open: list[int] = []


class BlinkAssembler:
    """Groups receiver reports into measurements; see the module docstring for the rules.

    ``n_receivers`` receivers numbered 0..N-1; ``unwrapper`` the module's shared
    :class:`StampUnwrapper` (a new one by default); ``tag_name`` maps an 8-bit tag address to the
    measurement's tag string. Times (``now_s``) are the caller's monotonic clock in seconds.
    """

    def __init__(self, n_receivers: int, timeout_s: float = ASSEMBLY_TIMEOUT_S, *,
                 unwrapper: StampUnwrapper | None = None, tag_name: Callable[[int], str] = str,
                 dead_after: int = DEAD_AFTER_MISSES, max_pending: int = MAX_PENDING) -> None:
        if not 1 <= n_receivers <= 64:
            raise ValueError(f"n_receivers must be 1..64, got {n_receivers}")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if dead_after < 1 or max_pending < 1:
            raise ValueError("dead_after and max_pending must be at least 1")
        self.n = n_receivers
        self.timeout_s = float(timeout_s)
        self.dead_after = dead_after
        self.max_pending = max_pending
        self.unwrapper = unwrapper if unwrapper is not None else StampUnwrapper()
        self.tag_name = tag_name
        self.stats = AssemblerStats()
        self._all = (1 << n_receivers) - 1
        self._lost = 0
        self._tags: dict[int, _Tag] = {}
        self._open: dict[tuple[int, int], _Blink] = {}
        self._heap: list[tuple[float, int, _Blink]] = []
        self._count = 0
        self._names: dict[int, str] = {}

    @property
    def pending(self) -> int:
        """Blinks waiting for reports."""
        return len(self._open)

    def receiver_lost(self, receiver: int) -> None:
        """Stop waiting for ``receiver`` (its port closed) until it reports again."""
        self._check_receiver(receiver)
        self._lost |= 1 << receiver

    def alive_mask(self, tag: int) -> int:
        """Bit i set: receiver i is waited for on blinks of ``tag``."""
        st = self._tags.get(tag)
        return (st.alive if st else self._all) & ~self._lost

    def _check_receiver(self, receiver: int) -> None:
        if not 0 <= receiver < self.n:
            raise ValueError(f"receiver index must be 0..{self.n - 1}, got {receiver}")

    def add(self, receiver: int, report: Report, now_s: float) -> list[Measurement]:
        """Take one report from ``receiver``; returns the measurements this completes, together with
        any whose deadline has passed by ``now_s``."""
        if not 0 <= receiver < self.n:
            self._check_receiver(receiver)
        out: list[Measurement] = []
        if self._heap and self._heap[0][0] <= now_s:
            out = self.expire(now_s)
        stats = self.stats
        stats.reports += 1
        tag = report.tag
        raw = report.seq & 0xFF
        st = self._tags.get(tag)
        if st is None:
            st = self._tags[tag] = _Tag(raw, self._all, self.n)
            useq = raw
        else:
            d = (raw - st.hi_raw) & 0xFF
            if d and 256 - d <= SEQ_BACK_WINDOW:
                useq = st.hi - (256 - d)
            else:
                useq = st.hi + d
                st.hi = useq
                st.hi_raw = raw
        bit = 1 << receiver
        if useq <= st.emitted:
            # Too late for its blink, but the receiver is alive (a slow one, after a stall): wait for
            # it again, or one scheduling hiccup would cost its reports for good.
            stats.late += 1
            st.alive |= bit
            st.misses[receiver] = 0
            self._lost &= ~bit
            return out
        key = (tag, useq)
        b = self._open.get(key)
        if b is None:
            if len(self._open) >= self.max_pending:
                out.extend(self._evict_oldest())
            b = _Blink(tag, useq, self.n, now_s, now_s + self.timeout_s)
            self._open[key] = b
            st.open.append(useq)
            self._count += 1
            heapq.heappush(self._heap, (b.deadline, self._count, b))
        elif b.mask & bit:
            stats.duplicates += 1
            return out
        b.mask |= bit
        b.last_s = now_s
        b.toa[receiver] = self.unwrapper.unwrap(report.rx_stamp) * DW_TICK_S
        b.phase[receiver] = report.phase
        if isinstance(report, FullReport):
            if b.full is None:
                b.full = {}
            b.full[receiver] = report
        if self._lost & bit:
            self._lost &= ~bit
        if not st.alive & bit:
            st.alive |= bit
        alive = st.alive & ~self._lost
        if b.mask & alive == alive:
            self._emit(st, b, now_s, "complete" if b.mask == self._all else "alive", out)
        return out

    def expire(self, now_s: float) -> list[Measurement]:
        """Emit every blink whose deadline is at or before ``now_s``."""
        out: list[Measurement] = []
        heap = self._heap
        while heap and heap[0][0] <= now_s:
            b = heapq.heappop(heap)[2]
            if not b.done:
                self._emit(self._tags[b.tag], b, now_s, "timeout", out)
        return out

    def flush(self, now_s: float) -> list[Measurement]:
        """Emit every open blink now (shutdown, end of a recording)."""
        out: list[Measurement] = []
        for b in sorted(self._open.values(), key=lambda b: b.deadline):
            if not b.done:
                self._emit(self._tags[b.tag], b, now_s, "timeout", out)
        self._heap.clear()
        return out

    def next_deadline(self) -> float | None:
        """Earliest deadline of an open blink (caller's clock), or None when nothing is open."""
        heap = self._heap
        while heap and heap[0][2].done:
            heapq.heappop(heap)
        return heap[0][0] if heap else None

    def _evict_oldest(self) -> list[Measurement]:
        out: list[Measurement] = []
        heap = self._heap
        while heap:
            b = heapq.heappop(heap)[2]
            if not b.done:
                self._emit(self._tags[b.tag], b, b.deadline, "overflow", out)
                break
        return out

    def _emit(self, st: _Tag, b: _Blink, now_s: float, reason: str, out: list[Measurement]) -> None:
        if len(st.open) > 1:
            older = sorted(u for u in st.open if u < b.useq)
            for u in older:
                ob = self._open[(b.tag, u)]
                self._finish(st, ob, now_s, "flush", out)
        self._finish(st, b, now_s, reason, out)

    def _finish(self, st: _Tag, b: _Blink, now_s: float, reason: str, out: list[Measurement]) -> None:
        b.done = True
        del self._open[(b.tag, b.useq)]
        st.open.remove(b.useq)
        st.emitted = b.useq
        stats = self.stats
        stats.emitted += 1
        mask = b.mask
        if mask == self._all:
            stats.complete += 1
        else:
            stats.partial += 1
            if reason == "timeout":
                stats.timeouts += 1
            elif reason == "alive":
                stats.early += 1
            elif reason == "flush":
                stats.flushed += 1
            elif reason == "overflow":
                stats.overflow += 1
        if mask == self._all:
            if st.missed:
                st.misses = [0] * self.n
                st.missed = False
            t = min(b.toa)
        else:
            misses = st.misses
            for r in range(self.n):
                if mask >> r & 1:
                    misses[r] = 0
                else:
                    misses[r] += 1
                    if misses[r] >= self.dead_after:
                        st.alive &= ~(1 << r)
            st.missed = True
            t = min(v for v in b.toa if v == v)  # NaN != NaN; at least one receiver reported
        rows = np.array((b.toa, b.phase))  # one array for both: (2, N), each row contiguous
        name = self._names.get(b.tag)
        if name is None:
            name = self._names[b.tag] = self.tag_name(b.tag)
        extra = {"arrival_s": b.last_s, "first_arrival_s": b.first_s, "emitted_s": now_s,
                 "reason": reason}
        if b.full:
            extra.update(_power_extra(b.full, self.n))
        if _MEASUREMENT_DIRECT:
            m = _new_object(Measurement)
            d = m.__dict__
            d["tag"] = name
            d["seq"] = b.useq
            d["t"] = t
            d["toa"] = rows[0]
            d["phase"] = rows[1]
            d["point"] = None
            d["extra"] = extra
        else:
            m = Measurement(name, b.useq, t, rows[0], rows[1], extra=extra)
        out.append(m)


def _power_extra(full: dict[int, FullReport], n: int) -> dict[str, list]:
    rx: list[float | None] = [None] * n
    fp: list[float | None] = [None] * n
    los: list[str | None] = [None] * n
    for r, rep in full.items():
        rx[r] = rep.rx_power_dbm()
        fp[r] = rep.fp_power_dbm()
        los[r] = rep.los()
    return {"rx_power_dbm": rx, "fp_power_dbm": fp, "los": los}
