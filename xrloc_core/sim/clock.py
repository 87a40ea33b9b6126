"""Crystal clocks: a constant frequency error plus a random-walk drift of that error.

A clock maps true (simulation) time ``t`` to its own reading ``local(t)``::

    local(t) = offset + integral_0^t (1 + e(tau) * 1e-6) dtau

where the frequency error ``e`` (ppm) starts at ``ppm`` and takes a Gaussian step of
``drift_ppm_per_sqrt_s * sqrt(DRIFT_STEP_S)`` every ``DRIFT_STEP_S`` of true time (a random walk, the
usual model of crystal wander with temperature). Between steps the rate is constant, so the mapping
is piecewise linear and exactly invertible. Steps are drawn lazily from the clock's own generator:
the result does not depend on the order in which times are queried.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

DRIFT_STEP_S = 1.0
"""Frequency-walk step: crystals wander over seconds to minutes, finer steps only cost memory."""

TAG_PPM_MAX = 10.0
"""Default tag crystal tolerance (+-10 ppm, a common 38.4 MHz TCXO-less tag part)."""

TAG_DRIFT_PPM_PER_SQRT_S = 0.002
"""Default frequency wander: about 0.1 ppm over an hour, a crystal in a room at steady temperature."""


class Crystal:
    """A drifting clock. ``ppm`` is the initial frequency error (positive: runs fast), ``offset_s``
    the reading at true time 0. Times are seconds (float64); true times must be >= 0."""

    def __init__(self, ppm: float = 0.0, *, drift_ppm_per_sqrt_s: float = 0.0, offset_s: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        if not math.isfinite(ppm) or abs(ppm) > 1e4:
            raise ValueError(f"clock frequency error must be a finite number of ppm, got {ppm!r}")
        if drift_ppm_per_sqrt_s < 0:
            raise ValueError("drift must be non-negative")
        if drift_ppm_per_sqrt_s > 0 and rng is None:
            raise ValueError("a drifting clock needs a random generator")
        self.ppm = float(ppm)
        self.drift_ppm_per_sqrt_s = float(drift_ppm_per_sqrt_s)
        self.offset_s = float(offset_s)
        self._rng = rng
        # Segment k covers true time [k * DRIFT_STEP_S, (k + 1) * DRIFT_STEP_S).
        self._local = [self.offset_s]       # reading at the start of each segment
        self._ppm = [self.ppm]              # frequency error during each segment

    def _extend(self, k: int) -> None:
        step_sd = self.drift_ppm_per_sqrt_s * math.sqrt(DRIFT_STEP_S)
        while len(self._ppm) <= k:
            last = len(self._ppm) - 1
            self._local.append(self._local[last] + DRIFT_STEP_S * (1.0 + self._ppm[last] * 1e-6))
            walk = self._rng.normal(0.0, step_sd) if step_sd > 0 else 0.0
            self._ppm.append(self._ppm[last] + walk)

    def ppm_at(self, t: float) -> float:
        """Frequency error (ppm) at true time ``t``."""
        k = max(0, int(t // DRIFT_STEP_S))
        self._extend(k)
        return self._ppm[k]

    def local(self, t: float) -> float:
        """The clock's reading (s) at true time ``t`` (s)."""
        if t < 0:
            raise ValueError(f"true time must be >= 0, got {t}")
        k = int(t // DRIFT_STEP_S)
        self._extend(k)
        return self._local[k] + (t - k * DRIFT_STEP_S) * (1.0 + self._ppm[k] * 1e-6)

    def true(self, reading: float) -> float:
        """Inverse of :meth:`local`: the true time (s) at which the clock reads ``reading`` (s)."""
        if reading < self.offset_s:
            raise ValueError(f"the clock reads {self.offset_s} s at true time 0, before {reading} s")
        while self._local[-1] <= reading:
            self._extend(len(self._ppm))
        k = bisect.bisect_right(self._local, reading) - 1
        return k * DRIFT_STEP_S + (reading - self._local[k]) / (1.0 + self._ppm[k] * 1e-6)


def tag_crystal(rng: np.random.Generator, *, ppm_max: float = TAG_PPM_MAX,
                drift_ppm_per_sqrt_s: float = TAG_DRIFT_PPM_PER_SQRT_S, offset_max_s: float = 10.0) -> Crystal:
    """A tag clock: error uniform in +-``ppm_max``, random power-on reading in [0, offset_max_s)."""
    ppm = float(rng.uniform(-ppm_max, ppm_max))
    offset = float(rng.uniform(0.0, offset_max_s))
    return Crystal(ppm, drift_ppm_per_sqrt_s=drift_ppm_per_sqrt_s, offset_s=offset,
                   rng=np.random.default_rng(rng.integers(1 << 63)))
