"""The module's time base mapped to the host clock: when a blink was *measured*, in host time.

The receivers stamp a blink on the module's shared clock (RX_STAMP, unwrapped to seconds); the host
reads the reports some time later. For one blink, ``d = read_time - stamp_time`` is the clock
offset plus the transport delay (USB, the kernel, the event loop), which is never negative and
usually near its floor. The floor of ``d`` over time is therefore the offset (plus the smallest
delay), and it moves slowly: the module's crystal and the host's differ by some ppm.

:class:`ClockMap` keeps the lowest ``d`` of each :attr:`bucket_s` of module time over the last
:attr:`buckets` buckets and fits a straight line through those minima (offset and skew), so that
``host = stamp + offset(stamp)`` places every blink on the host clock with the jitter of reading
removed. A sample far below the line (a clock that stepped back) or far above it (the module's
counters were reset by a SYNC pulse, or the unwrapper missed a 17.2 s wrap) restarts the map.
A mapped time is never later than the read time of the same blink.
"""

from __future__ import annotations

import math
from collections import deque

BUCKET_S = 1.0
"""Module time per minimum: 1000 blinks/s give a sharp floor, 1 Hz tags still one sample a bucket."""
BUCKETS = 32
"""Buckets kept (the newest is open): 31 s of history resolves a skew of 1 ppm to about 30 us."""
JUMP_BACK_S = 0.05
"""A sample this far below the fitted floor cannot be delay: the clocks stepped. (Skew over the
window stays in the low milliseconds even at 100 ppm.)"""
JUMP_AHEAD_S = 2.0
"""A sample this far above the floor is a reset or mis-unwrapped module clock, not a late read: the
event loop never stalls that long while the daemon still serves."""
MAX_SKEW = 500e-6
"""Largest believable rate difference of two crystals (ppm-class parts); steeper fits are clamped."""


class ClockMap:
    """``observe(stamp_s, read_s) -> host_s`` for each blink; see the module docstring.

    ``stamp_s``: the blink's earliest receiver stamp (module time base, seconds); ``read_s``: when
    its first report was read (host clock, seconds). Returns the blink's measurement time on the
    host clock (seconds).
    """

    def __init__(self, *, bucket_s: float = BUCKET_S, buckets: int = BUCKETS, jump_back_s: float = JUMP_BACK_S,
                 jump_ahead_s: float = JUMP_AHEAD_S) -> None:
        if not (bucket_s > 0 and buckets >= 2 and jump_back_s > 0 and jump_ahead_s > 0):
            raise ValueError("ClockMap needs bucket_s > 0, buckets >= 2 and positive jump thresholds")
        self.bucket_s = float(bucket_s)
        self.jump_back_s = float(jump_back_s)
        self.jump_ahead_s = float(jump_ahead_s)
        self._minima: deque[list[float]] = deque(maxlen=buckets)  # [bucket index, stamp_s, min d]
        self._fit: tuple[float, float, float] | None = None  # (t0, offset at t0, skew)
        self.samples = 0
        self.resets = 0

    def reset(self) -> None:
        self._minima.clear()
        self._fit = None

    def offset(self, stamp_s: float) -> float | None:
        """The fitted offset (host minus module, seconds) at ``stamp_s``; ``None`` before any sample."""
        if self._fit is not None:
            t0, a, b = self._fit
            off = a + b * (stamp_s - t0)
            cur = self._minima[-1][2]  # the open bucket's floor so far, when it is lower
            return cur if cur < off else off
        if self._minima:
            return min(m[2] for m in self._minima)
        return None

    def observe(self, stamp_s: float, read_s: float) -> float:
        if not (math.isfinite(stamp_s) and math.isfinite(read_s)):
            return read_s
        d = read_s - stamp_s
        pred = self.offset(stamp_s)
        if pred is not None and (d < pred - self.jump_back_s or d > pred + self.jump_ahead_s):
            self.resets += 1
            self.reset()
            pred = None
        self.samples += 1
        k = math.floor(stamp_s / self.bucket_s)
        last = self._minima[-1] if self._minima else None
        if last is not None and last[0] == k:
            if d < last[2]:
                last[1], last[2] = stamp_s, d
        elif last is None or k > last[0]:
            self._minima.append([k, stamp_s, d])
            self._refit()
        # (a stamp from an older bucket, a late report's blink: it is mapped, not stored)
        off = self.offset(stamp_s)
        assert off is not None
        return stamp_s + min(off, d)

    def _refit(self) -> None:
        """Least squares line through the minima of the closed buckets (at least two: the newest
        bucket has just begun and its minimum is one sample), skew clamped."""
        pts = list(self._minima)[:-1]
        if len(pts) < 2:
            self._fit = None
            return
        n = len(pts)
        t0 = sum(p[1] for p in pts) / n
        d0 = sum(p[2] for p in pts) / n
        stt = sum((p[1] - t0) ** 2 for p in pts)
        b = sum((p[1] - t0) * (p[2] - d0) for p in pts) / stt if stt > 0 else 0.0
        b = max(-MAX_SKEW, min(MAX_SKEW, b))
        self._fit = (t0, d0, b)

    def status(self) -> dict:
        fit = self._fit
        return {"samples": self.samples, "resets": self.resets, "buckets": len(self._minima),
                "skew_ppm": None if fit is None else round(fit[2] * 1e6, 3)}
